"""Qwen2 decoder (Qwen2.5-0.5B architecture), truncated to the first `num_layers`,
final norm kept, no lm_head.

inputs_embeds (B, L, 896) + attention mask (B, L) bool -> last hidden states (B, L, 896) after the
final RMSNorm. RoPE over positions 0..L-1 regardless of the mask (as the reference).
`mask_mode` picks what masked *query* positions compute:
  'flash': attention output 0 there (flash-attention-2 varlen semantics; the reference default),
  'eager': they attend causally to the valid keys (HF eager/sdpa semantics).
Valid positions are identical in both modes.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp

from evojax.models.embedding import embedding_lookup
from evojax.models.layers import Dense, RMSNorm, attention
from evojax.models.settings import one_of, setting
from evojax.models.stack import RematPolicy, remat_setting, run_layers

MaskMode = Literal["flash", "eager"]
MASK_MODES: tuple[str, ...] = get_args(MaskMode)


@dataclasses.dataclass(frozen=True)
class LMConfig:
    vocab_size: int = 151674
    hidden: int = 896
    num_layers: int = 14
    num_heads: int = 14
    num_kv_heads: int = 2
    mlp_dim: int = 4864
    rope_theta: float = 1e6
    rms_eps: float = 1e-6
    mask_mode: MaskMode = setting(
        "flash",
        "what masked LLM queries compute: 'flash' (0, the reference) | 'eager'",
        expected=one_of(MASK_MODES),
    )
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    scan_layers: bool = setting(False, "nn.scan over the InternViT and Qwen2 layers")
    remat: RematPolicy = remat_setting("lm")
    attention_impl: str | None = None

    @property
    def head_dim(self) -> int:
        return self.hidden // self.num_heads

    @classmethod
    def full(cls, **kw) -> LMConfig:
        return cls(**kw)

    @classmethod
    def tiny(cls, **kw) -> LMConfig:
        base = dict(
            vocab_size=151674, hidden=32, num_layers=2, num_heads=4, num_kv_heads=2, mlp_dim=48
        )
        return cls(**{**base, **kw})


def rope_tables(length: int, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos, sin (L, head_dim) in fp32 for positions 0..L-1,
    rotate-half layout (freqs duplicated)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    ang = jnp.arange(length, dtype=jnp.float32)[:, None] * inv_freq[None, :]
    ang = jnp.concatenate([ang, ang], axis=-1)
    return jnp.cos(ang), jnp.sin(ang)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x (B, L, N, H); cos/sin (L, H). x·cos + rotate_half(x)·sin, in x's dtype."""
    half = x.shape[-1] // 2
    rot = jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)
    cos, sin = cos[None, :, None, :].astype(x.dtype), sin[None, :, None, :].astype(x.dtype)
    return x * cos + rot * sin


class Qwen2Attention(nn.Module):
    cfg: LMConfig

    @nn.compact
    def __call__(
        self, x: jax.Array, rope: tuple[jax.Array, jax.Array], mask: jax.Array
    ) -> jax.Array:
        cfg = self.cfg
        kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        hd = cfg.head_dim
        q = Dense((cfg.num_heads, hd), ("embed", "heads", "head_dim"), name="q_proj", **kw)(x)
        k = Dense((cfg.num_kv_heads, hd), ("embed", "kv_heads", "head_dim"), name="k_proj", **kw)(x)
        v = Dense((cfg.num_kv_heads, hd), ("embed", "kv_heads", "head_dim"), name="v_proj", **kw)(x)
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        key_mask = mask[:, None, None, :]  # (B, 1, 1, L)
        y = attention(
            q,
            k,
            v,
            scale=hd**-0.5,
            mask=key_mask,
            is_causal=True,
            implementation=cfg.attention_impl,
        )
        if cfg.mask_mode == "flash":
            y = jnp.where(mask[:, :, None, None], y, jnp.zeros_like(y))
        return Dense(
            cfg.hidden,
            ("heads", "head_dim", "embed"),
            in_dims=2,
            use_bias=False,
            name="o_proj",
            **kw,
        )(y)


class Qwen2MLP(nn.Module):
    cfg: LMConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, use_bias=False)
        gate = Dense(cfg.mlp_dim, ("embed", "mlp"), name="gate_proj", **kw)(x)
        up = Dense(cfg.mlp_dim, ("embed", "mlp"), name="up_proj", **kw)(x)
        return Dense(cfg.hidden, ("mlp", "embed"), name="down_proj", **kw)(jax.nn.silu(gate) * up)


class Qwen2Layer(nn.Module):
    cfg: LMConfig

    @nn.compact
    def __call__(
        self, x: jax.Array, _unused: Any, rope: tuple[jax.Array, jax.Array], mask: jax.Array
    ):
        cfg = self.cfg
        norm = lambda name: RMSNorm(
            cfg.rms_eps, dtype=cfg.dtype, param_dtype=cfg.param_dtype, name=name
        )
        x = x + Qwen2Attention(cfg, name="self_attn")(norm("input_layernorm")(x), rope, mask)
        x = x + Qwen2MLP(cfg, name="mlp")(norm("post_attention_layernorm")(x))
        return x, None


class Qwen2Embed(nn.Module):
    """Token embedding table (vocab, hidden): ids (B, L) -> (B, L, hidden)."""

    cfg: LMConfig

    @nn.compact
    def __call__(self, ids: jax.Array) -> jax.Array:
        table = self.param(
            "embedding",
            nn.with_logical_partitioning(nn.initializers.normal(0.02), ("vocab", "embed")),
            (self.cfg.vocab_size, self.cfg.hidden),
            self.cfg.param_dtype,
        )
        # sorted-sum gradient (embedding.py)
        return embedding_lookup(jnp.asarray(table), ids, self.cfg.dtype)


class Qwen2Decoder(nn.Module):
    """inputs_embeds (B, L, hidden), mask (B, L) bool
    -> final-normed hidden states (B, L, hidden)."""

    cfg: LMConfig

    @nn.compact
    def __call__(self, inputs_embeds: jax.Array, mask: jax.Array) -> jax.Array:
        cfg = self.cfg
        if cfg.mask_mode not in MASK_MODES:
            raise ValueError(f"mask_mode must be one of {MASK_MODES}, got {cfg.mask_mode!r}")
        b, length, _ = inputs_embeds.shape
        if mask.shape != (b, length):
            raise ValueError(f"attention mask: expected shape {(b, length)}, got {mask.shape}")
        rope = rope_tables(length, cfg.head_dim, cfg.rope_theta)
        x = inputs_embeds.astype(cfg.dtype)
        x = run_layers(
            Qwen2Layer,
            x,
            jnp.zeros((cfg.num_layers,)),
            rope,
            mask.astype(bool),
            num_layers=cfg.num_layers,
            scan=cfg.scan_layers,
            remat=cfg.remat,
            cfg=cfg,
        )
        return RMSNorm(cfg.rms_eps, dtype=cfg.dtype, param_dtype=cfg.param_dtype, name="norm")(x)
