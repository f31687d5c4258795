"""PyTorch ports of Evo-Depth modules, written from the spec,
with the reference checkpoint's names (test oracles)."""
