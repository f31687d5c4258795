"""SEM: the depth-feature FiLM generator of Evo-Depth
(reference `dpt_linear_film`, class DPTLinearFilM).

DA3 features z (B, V, T, 1536) + view mask (B, V) -> FiLM (gamma, beta), each (B, 896):
  y = LayerNorm(ReLU(proj(z)))                          (B, V, T, 896)
  c = mean of y over the tokens of each sample's valid views (all views if it has none)
  gamma, beta = split(proj_c(c))                        first / second half of (B, 1792)
`apply_film(h, gamma, beta, mode)` modulates VLM tokens h (B, L, 896):
  'reference': h·gamma + beta (the checkpoint's semantics; proj_c has PyTorch default init),
  'one_plus' : h·(1 + gamma) + beta with zero-initialised proj_c (identity at init; for new
               training).

The reference pools with `reshape(1, -1, 896)`, i.e. it assumes batch 1; here the pooling is per
sample. Under the reference's bf16 autocast LayerNorm and the mean run in fp32; here the pooling is
fp32 whatever `dtype` is.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp

from evojax.models.layers import Dense, LayerNorm
from evojax.models.settings import one_of, setting

FilmMode = Literal["reference", "one_plus"]
FILM_MODES: tuple[str, ...] = get_args(FilmMode)


@dataclasses.dataclass(frozen=True)
class SEMConfig:
    in_dim: int = 1536
    embed_dim: int = 896
    norm_eps: float = 1e-5
    film_mode: FilmMode = setting(
        "reference",
        "FiLM: 'reference' (h·γ+β) | 'one_plus' (h·(1+γ)+β, zero-init)",
        expected=one_of(FILM_MODES),
    )
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @classmethod
    def full(cls, **kw) -> SEMConfig:
        return cls(**kw)

    @classmethod
    def tiny(cls, **kw) -> SEMConfig:
        return cls(**{**dict(in_dim=24, embed_dim=16), **kw})


def apply_film(
    h: jax.Array, gamma: jax.Array, beta: jax.Array, mode: FilmMode = "reference"
) -> jax.Array:
    """h (B, L, E) with gamma, beta (B, E) -> (B, L, E) in h's dtype (promoted with gamma's)."""
    if mode not in FILM_MODES:
        raise ValueError(f"mode must be 'reference' or 'one_plus', got {mode!r}")
    if h.ndim != 3:
        raise ValueError(f"h: expected shape (B, L, E), got {h.shape}")
    b, _, e = h.shape
    for name, arr in (("gamma", gamma), ("beta", beta)):
        if arr.shape != (b, e):
            raise ValueError(f"{name}: expected shape {(b, e)}, got {arr.shape}")
    g, bt = gamma[:, None, :], beta[:, None, :]
    return h * (1 + g if mode == "one_plus" else g) + bt


class SEM(nn.Module):
    """z (B, V, T, in_dim), view_mask (B, V) bool -> (gamma, beta),
    each (B, embed_dim) in `dtype`."""

    config: SEMConfig

    @nn.compact
    def __call__(self, z: jax.Array, view_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        cfg = self.config
        if cfg.film_mode not in FILM_MODES:
            raise ValueError(f"film_mode must be 'reference' or 'one_plus', got {cfg.film_mode!r}")
        if z.ndim != 4 or z.shape[-1] != cfg.in_dim:
            raise ValueError(f"z: expected shape (B, V, T, {cfg.in_dim}), got {z.shape}")
        b, v, t, _ = z.shape
        if view_mask.shape != (b, v):
            raise ValueError(f"view_mask: expected shape {(b, v)}, got {view_mask.shape}")
        kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        y = Dense(cfg.embed_dim, ("da3_embed", "embed"), init="torch", name="proj", **kw)(z)
        y = LayerNorm(cfg.norm_eps, dtype=jnp.float32, param_dtype=cfg.param_dtype, name="norm")(
            jax.nn.relu(y)
        )
        valid = view_mask.astype(bool)
        valid = jnp.where(jnp.any(valid, axis=1, keepdims=True), valid, True).astype(jnp.float32)
        pooled = jnp.einsum("bvte,bv->be", y, valid) / (t * jnp.sum(valid, axis=1, keepdims=True))
        init = "zeros" if cfg.film_mode == "one_plus" else "torch"
        c = Dense(2 * cfg.embed_dim, ("embed", "film"), init=init, name="proj_c", **kw)(pooled)
        return c[:, : cfg.embed_dim], c[:, cfg.embed_dim :]

    def film(self, h: jax.Array, gamma: jax.Array, beta: jax.Array) -> jax.Array:
        """`apply_film` with this config's mode."""
        return apply_film(h, gamma, beta, self.config.film_mode)
