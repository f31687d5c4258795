"""Fixtures that tests and benchmarks share: random-weight checkpoints built without a compiled
init (`random_weights`) and video frames that encode integers (`frames`). No product path imports
this package."""
