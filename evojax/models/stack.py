"""Repeated transformer blocks, either unrolled (`layers_0`, `layers_1`, ...) or one `nn.scan`
(`layers`).

A block is a linen Module whose `__call__(x, per_layer, *shared)` returns `(x, None)`; `per_layer`
is a pytree whose leaves have a leading `num_layers` axis (e.g. the drop-path rate of each layer),
`shared` are broadcast to every layer. Scanned params gain a leading axis with logical name
'layers'. `stack_layer_params` / `unstack_layer_params` convert between the two param layouts.
"""

from __future__ import annotations

import re
from typing import Any, Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from evojax.models.settings import Check, setting

RematPolicy = Literal["none", "full", "dots"]
REMAT_POLICIES: tuple[str, ...] = get_args(RematPolicy)
TOWERS = ("vision", "idem", "lm", "expert")  # the towers a remat spec names
REMAT_EXPECTED = f"one of {REMAT_POLICIES} or 'tower=policy' pairs joined by '+' (towers {TOWERS})"


def remat_policies(spec: str) -> dict[str, str]:
    """A remat spec -> {tower: policy}: one policy for every tower ('full'), or 'tower=policy' pairs
    joined by '+' (e.g. 'vision=full+idem=full': recompute only the two image towers; unnamed towers
    'none')."""
    if spec in REMAT_POLICIES:
        return dict.fromkeys(TOWERS, spec)
    out = dict.fromkeys(TOWERS, "none")
    for item in str(spec).split("+"):
        tower, sep, policy = item.partition("=")
        if not sep or tower not in TOWERS or policy not in REMAT_POLICIES:
            raise ValueError(f"model.remat: expected {REMAT_EXPECTED}, got {spec!r}")
        out[tower] = policy
    return out


def _is_remat_spec(spec: Any) -> bool:
    try:
        remat_policies(spec)
    except ValueError:
        return False
    return isinstance(spec, str)


def remat_setting(tower: str) -> Any:
    """The `remat` field of `tower`'s config: set from config.model.remat, a spec for all towers."""
    return setting(
        "none",
        "recompute each layer's forward in the backward pass: 'none' | 'full' | 'dots', or per "
        "tower, e.g. 'vision=full+idem=full' (unnamed towers 'none')",
        expected=Check(_is_remat_spec, REMAT_EXPECTED),
        convert=lambda spec: remat_policies(spec)[tower],
    )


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
    if remat not in REMAT_POLICIES:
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
    """Turns every dict holding `layers_0..layers_{n-1}` into one holding `layers`
    (stacked on axis 0)."""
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
