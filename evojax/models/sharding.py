"""The one table mapping logical parameter axes to mesh axes, and helpers to shard param trees.

Mesh axes: 'data' (pure data parallel), 'fsdp' (params and optimizer state sharded, batch too),
'tensor' (heads / MLP hidden split). Models only name logical axes; this table is the only place
that says which mesh axis carries which logical axis. A logical axis whose size does not divide the
mesh axis stays replicated for that leaf.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from flax.core import meta
from jax.sharding import Mesh, NamedSharding, PartitionSpec

MESH_AXES = ("data", "fsdp", "tensor")

# logical axis -> mesh axis (None = replicated). First match wins.
LOGICAL_AXIS_RULES: tuple[tuple[str, str | None], ...] = (
    ("batch", ("data", "fsdp")),
    ("embed", "fsdp"),
    ("action_seq", "fsdp"),
    ("da3_embed", "fsdp"),
    ("vocab", "tensor"),
    ("mlp", "tensor"),
    ("hidden", "tensor"),
    ("film", "tensor"),
    ("heads", "tensor"),
    ("kv_heads", "tensor"),
    ("head_dim", None),
    ("embed_out", None),
    ("layers", None),
    ("norm", None),
    ("tokens", None),
    ("patch", None),
    ("channels", None),
    ("state", None),
    ("action", None),
    ("action_out", None),
    ("category", None),
)


def make_mesh(shape: Sequence[int] = (-1, 1, 1), devices=None) -> Mesh:
    """Mesh over `devices` (default: all) with axes MESH_AXES; one entry of `shape` may be -1
    (the rest). A shape without -1 that needs fewer devices than given takes the first ones."""
    devices = list(jax.devices() if devices is None else devices)
    shape = list(shape)
    if len(shape) != len(MESH_AXES):
        raise ValueError(
            f"mesh shape {shape} must have {len(MESH_AXES)} entries for axes {MESH_AXES}"
        )
    if shape.count(-1) > 1:
        raise ValueError(f"mesh shape {shape}: at most one -1")
    known = int(np.prod([s for s in shape if s != -1]))
    if -1 in shape:
        if len(devices) % known:
            raise ValueError(f"mesh shape {shape} does not divide {len(devices)} devices")
        shape[shape.index(-1)] = len(devices) // known
    if -1 not in shape and int(np.prod(shape)) < len(devices):
        devices = devices[
            : int(np.prod(shape))
        ]  # a fully specified smaller mesh uses the first devices
    if int(np.prod(shape)) != len(devices):
        raise ValueError(
            f"mesh shape {shape} needs {int(np.prod(shape))} devices, have {len(devices)}"
        )
    return Mesh(np.asarray(devices).reshape(shape), MESH_AXES)


def _spec_for(
    names: Sequence[str | None], shape: Sequence[int], mesh: Mesh, rules
) -> PartitionSpec:
    table = dict(rules)
    used: set[str] = set()
    out = []
    for name, dim in zip(names, shape):
        axis = table.get(name) if name is not None else None
        axes = (axis,) if isinstance(axis, str) else tuple(axis or ())
        size = int(np.prod([mesh.shape[a] for a in axes])) if axes else 1
        if axes and size > 1 and dim % size == 0 and not used & set(axes):
            used |= set(axes)
            out.append(axes[0] if len(axes) == 1 else axes)
        else:
            out.append(None)
    return PartitionSpec(*out)


def param_shardings(boxed_params, mesh: Mesh, rules=LOGICAL_AXIS_RULES):
    """NamedShardings for a tree of `nn.LogicallyPartitioned`
    (e.g. from `jax.eval_shape(model.init)`), as a plain (unboxed) tree."""

    def one(leaf):
        if isinstance(leaf, meta.Partitioned):
            return NamedSharding(mesh, _spec_for(leaf.names, leaf.value.shape, mesh, rules))
        return NamedSharding(mesh, PartitionSpec())

    return jax.tree_util.tree_map(
        one, boxed_params, is_leaf=lambda x: isinstance(x, meta.Partitioned)
    )
