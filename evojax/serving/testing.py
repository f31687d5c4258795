"""Random-weight checkpoints for serving tests and benchmarks (fast: no compiled init)."""

from __future__ import annotations

import dataclasses

import numpy as np


def serving_tiny_config(horizon: int = 50, action_dim: int = 24, state_dim: int = 24):
    """The tiny preset with the reference's served shapes (H=50, D=24, state 24) by default."""
    from evojax.models.evo_depth import EvoDepthConfig
    cfg = EvoDepthConfig.tiny()
    return dataclasses.replace(cfg, expert=dataclasses.replace(cfg.expert, horizon=horizon, per_action_dim=action_dim,
                                                               state_dim=state_dim))


def random_variables(cfg, seed: int = 0, std: float = 0.02) -> dict:
    """{'params', 'buffers'} of `cfg`'s shapes filled from numpy (N(0, std); norm scales 1 + N)."""
    import jax
    from flax.core import meta

    from evojax.models import evo_depth as ed
    abstract = jax.eval_shape(lambda k: meta.unbox(ed.init_variables(cfg, k, 1)), jax.random.key(0))
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        x = rng.standard_normal(leaf.shape).astype(np.float32) * std
        if name == "scale":
            x += 1.0
        return x.astype(leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, abstract)


def example_norm_stats(state_dim: int = 8, action_dim: int = 4, seed: int = 0, key: str = "metaworld") -> dict:
    """One-embodiment norm stats at native length (min < max)."""
    rng = np.random.default_rng(seed)
    lo_s, lo_a = -rng.uniform(0.5, 1.5, state_dim), -rng.uniform(0.5, 1.5, action_dim)
    return {key: {"observation.state": {"min": lo_s.tolist(), "max": (lo_s + rng.uniform(1, 3, state_dim)).tolist()},
                  "action": {"min": lo_a.tolist(), "max": (lo_a + rng.uniform(1, 3, action_dim)).tolist()}}}


def write_random_checkpoint(path: str, cfg=None, seed: int = 0, norm_stats: dict | None = None) -> str:
    """An evojax checkpoint dir of random weights (tokenizer: the offline-built default)."""
    from evojax.convert.checkpoint import save_checkpoint
    cfg = cfg or serving_tiny_config()
    stats = norm_stats if norm_stats is not None else example_norm_stats()
    return save_checkpoint(path, cfg, random_variables(cfg, seed), norm_stats=stats, overwrite=True)
