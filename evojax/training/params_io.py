"""Weights-only hand-off between stages and from converted checkpoints.

An evojax checkpoint directory (`evojax.convert.checkpoint`: `DIR/params` holds {'params', 'buffers'})
is written at the end of every run as `WORKDIR/final`; `load_variables` restores one into the layout
(shapes, dtypes, shardings) of the new run's model, checking every path first.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from evojax.training.freeze import path_str


def _shapes(tree) -> dict[str, tuple]:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {path_str(p): tuple(np.shape(x)) for p, x in flat}


def resolve(path: str) -> str:
    """A run's workdir resolves to its `final/`; a directory holding `params/` is used as is."""
    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, "params")):
        return path
    if os.path.isdir(os.path.join(path, "final", "params")):
        return os.path.join(path, "final")
    raise FileNotFoundError(
        f"init_from {path!r}: neither {path}/params nor {path}/final/params exists"
    )


def load_variables(path: str, target: Any) -> dict:
    """Restores variables from `path` shaped like `target` (arrays or ShapeDtypeStructs with shardings)."""
    directory = resolve(path)
    with ocp.StandardCheckpointer() as ckpt:
        meta = ckpt.metadata(os.path.join(directory, "params"))
        stored = _shapes(meta.item_metadata if hasattr(meta, "item_metadata") else meta)
        wanted = _shapes(target)
        missing = sorted(set(wanted) - set(stored))
        extra = sorted(set(stored) - set(wanted))
        wrong = sorted(k for k in set(wanted) & set(stored) if wanted[k] != stored[k])
        if missing or extra or wrong:
            lines = [f"init_from {directory}: params do not match the model"]
            lines += [f"  missing: {k} {wanted[k]}" for k in missing[:20]]
            lines += [f"  unexpected: {k} {stored[k]}" for k in extra[:20]]
            lines += [
                f"  shape: {k} checkpoint {stored[k]} vs model {wanted[k]}" for k in wrong[:20]
            ]
            raise ValueError("\n".join(lines))
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target)
        return ckpt.restore(os.path.join(directory, "params"), abstract)
