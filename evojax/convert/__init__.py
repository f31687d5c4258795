"""Checkpoint conversion between PyTorch state dicts and evojax param trees."""
