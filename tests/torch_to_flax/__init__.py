"""Hand-written PyTorch state dict -> evojax param mappings, independent of `evojax.convert.formats`' rule
tables (test oracles: the tests check the two agree)."""
