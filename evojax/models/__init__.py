"""Flax linen modules of the Evo-Depth policy."""
