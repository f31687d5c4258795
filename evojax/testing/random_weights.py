"""Random-weight checkpoints for serving tests and benchmarks (fast: no compiled init)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from evojax.checkpoint import Checkpoint
from evojax.models import evo_depth as ed
from evojax.models.evo_depth import EvoDepthConfig


def serving_tiny_config(horizon: int = 50, action_dim: int = 24, state_dim: int = 24):
    """The tiny preset with the reference's served shapes (H=50, D=24, state 24) by default."""
    cfg = EvoDepthConfig.tiny()
    return dataclasses.replace(
        cfg,
        expert=dataclasses.replace(
            cfg.expert, horizon=horizon, per_action_dim=action_dim, state_dim=state_dim
        ),
    )


def random_variables(
    cfg,
    seed: int = 0,
    std: float = 0.02,
    views: int = 1,
    seq_len: int | None = None,
    on_device: bool = False,
) -> dict:
    """{'params', 'buffers'} of `cfg`'s shapes, N(0, std) with norm scales 1 + N;
    no compile of the init.

    Drawn by numpy (the same values on every machine: test checkpoints), or with `on_device` by
    small jitted programs on the default device (benchmarks: the full 0.9B preset in seconds)."""
    import jax
    import jax.numpy as jnp
    from flax.core import meta

    abstract = jax.eval_shape(
        lambda k: meta.unbox(ed.init_variables(cfg, k, 1, views, seq_len=seq_len)),
        jax.random.key(0),
    )
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    offsets = [
        1.0 if str(getattr(p[-1], "key", p[-1])) == "scale" else 0.0 for p, _ in paths_leaves
    ]
    leaves = [leaf for _, leaf in paths_leaves]
    if not on_device:
        rng = np.random.default_rng(seed)
        return jax.tree_util.tree_unflatten(
            treedef,
            [
                (rng.standard_normal(x.shape).astype(np.float32) * std + off).astype(x.dtype)
                for x, off in zip(leaves, offsets)
            ],
        )

    # One small program per distinct (shape, dtype): 51 for the full preset.
    # (One draw sliced into all ~1 000 leaves compiles in seconds on CPU but for minutes on GPU,
    # where XLA fuses the RNG into each slice.)
    @functools.partial(jax.jit, static_argnums=(2, 3))
    def draw(key, off, shape, dtype):
        return (std * jax.random.normal(key, shape, jnp.float32) + off).astype(dtype)

    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return jax.tree_util.tree_unflatten(
        treedef,
        [
            draw(k, np.float32(off), tuple(x.shape), np.dtype(x.dtype))
            for k, x, off in zip(keys, leaves, offsets)
        ],
    )


def example_norm_stats(
    state_dim: int = 8, action_dim: int = 4, seed: int = 0, key: str = "metaworld"
) -> dict:
    """One-embodiment norm stats at native length (min < max)."""
    rng = np.random.default_rng(seed)
    lo_s, lo_a = -rng.uniform(0.5, 1.5, state_dim), -rng.uniform(0.5, 1.5, action_dim)
    return {
        key: {
            "observation.state": {
                "min": lo_s.tolist(),
                "max": (lo_s + rng.uniform(1, 3, state_dim)).tolist(),
            },
            "action": {
                "min": lo_a.tolist(),
                "max": (lo_a + rng.uniform(1, 3, action_dim)).tolist(),
            },
        }
    }


def write_random_checkpoint(path: str, cfg=None, seed: int = 0, **fields) -> str:
    """An evojax checkpoint dir of random weights: `fields` as `evojax.checkpoint.Checkpoint`'s
    (norm_stats default: `example_norm_stats()`; tokenizer: the offline-built default)."""
    cfg = cfg or serving_tiny_config()
    fields.setdefault("norm_stats", example_norm_stats())
    return Checkpoint(cfg, random_variables(cfg, seed), **fields).save(path, overwrite=True)
