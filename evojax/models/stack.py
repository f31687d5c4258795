"""Repeated transformer blocks, either unrolled (`layers_0`, `layers_1`, ...) or one `nn.scan` (`layers`).

A block is a linen Module whose `__call__(x, per_layer, *shared)` returns `(x, None)`; `per_layer` is
a pytree whose leaves have a leading `num_layers` axis (e.g. the drop-path rate of each layer),
`shared` are broadcast to every layer. Scanned params gain a leading axis with logical name 'layers'.
`stack_layer_params` / `unstack_layer_params` convert between the two param layouts.
"""

from __future__ import annotations

import re
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

RematPolicy = Literal["none", "full", "dots"]

_POLICIES = {
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


def run_layers(
    block_cls: type[nn.Module],
    x: jax.Array,
    per_layer: Any,
    *shared: Any,
    num_layers: int,
    scan: bool,
    remat: RematPolicy = "none",
    **block_kwargs: Any,
) -> jax.Array:
    """Applies `num_layers` blocks of `block_cls(**block_kwargs)`; call inside a compact method."""
    if remat not in ("none", "full", "dots"):
        raise ValueError(f"remat must be 'none', 'full' or 'dots', got {remat!r}")
    cls = block_cls
    if remat != "none":
        cls = nn.remat(cls, policy=_POLICIES[remat], prevent_cse=not scan)
    if scan:
        stack = nn.scan(
            cls,
            variable_axes={"params": 0},
            split_rngs={"params": True, "dropout": True},
            in_axes=(0,) + (nn.broadcast,) * len(shared),
            length=num_layers,
            metadata_params={nn.PARTITION_NAME: "layers"},
        )
        x, _ = stack(name="layers", **block_kwargs)(x, per_layer, *shared)
        return x
    for i in range(num_layers):
        layer_in = jax.tree_util.tree_map(lambda a, i=i: a[i], per_layer)
        x, _ = cls(name=f"layers_{i}", **block_kwargs)(x, layer_in, *shared)
    return x


_LAYER_KEY = re.compile(r"^layers_(\d+)$")


def stack_layer_params(tree: dict) -> dict:
    """Turns every dict holding `layers_0..layers_{n-1}` into one holding `layers` (stacked on axis 0)."""
    if not isinstance(tree, dict):
        return tree
    out = {k: stack_layer_params(v) for k, v in tree.items() if not _LAYER_KEY.match(k)}
    idx = sorted(int(m.group(1)) for k in tree if (m := _LAYER_KEY.match(k)))
    if idx:
        if idx != list(range(len(idx))):
            raise ValueError(f"layer keys are not contiguous from 0: {idx}")
        layers = [stack_layer_params(tree[f"layers_{i}"]) for i in idx]
        xp = lambda *a: jnp.stack(a) if isinstance(a[0], jax.Array) else np.stack(a)
        out["layers"] = jax.tree_util.tree_map(xp, *layers)
    return out


def unstack_layer_params(tree: dict) -> dict:
    """Inverse of `stack_layer_params`."""
    if not isinstance(tree, dict):
        return tree
    out = {}
    for k, v in tree.items():
        if k == "layers":
            n = jax.tree_util.tree_leaves(v)[0].shape[0]
            for i in range(n):
                out[f"layers_{i}"] = jax.tree_util.tree_map(lambda a, i=i: a[i], v)
        else:
            out[k] = unstack_layer_params(v)
    return out
