"""Fixtures that tests and benchmarks share: random-weight checkpoints (`random_weights`), built
without a compiled init. Not used by training, evaluation or serving."""
