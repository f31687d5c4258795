"""Hand-written PyTorch state dict -> evojax param mappings, independent of the rule tables of
`evojax.convert.rules` (test oracles: the tests check that the two agree)."""
