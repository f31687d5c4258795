"""Host-side data preparation: the InternVL3 tokenizer and the Evo-Depth prompt."""
