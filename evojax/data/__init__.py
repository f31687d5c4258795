"""Data: the offline InternVL3 tokenizer and prompt, LeRobot v2.1/v3.0 datasets (reader, writer, the
reference's dataset YAML, sample windows), norm stats,
on-device augmentation and the grain loader."""
