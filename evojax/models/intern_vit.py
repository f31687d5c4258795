"""InternViT-300M-448px-V2.5 (the vision tower of InternVL3-1B),
pixel shuffle and the `mlp1` projector.

Images (N, 448, 448, 3) normalized NHWC -> last-layer tokens (N, 1025, 1024) -> CLS dropped ->
pixel shuffle (N, 256, 4096) -> mlp1 -> (N, 256, 896).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from evojax.models.layers import (
    Dense,
    LayerNorm,
    attention,
    drop_path,
    gelu_exact,
    pad_axis,
    pad_length,
    pad_multiple,
)
from evojax.models.settings import PROBABILITY, Check, is_int, one_of, setting
from evojax.models.stack import RematPolicy, remat_setting, run_layers

IMAGE_SIZE_MULTIPLE = 28  # patch 14, pixel shuffle 2


def image_size_setting(default: int) -> Any:
    """The `image_size` field of an image tower: config.model.image_size sets InternViT's and IDEM's
    together; its 0 keeps the preset's."""
    return setting(
        default,
        "> 0: InternViT and IDEM input size (a multiple of 28); 0 = the preset's",
        expected=Check(
            lambda v: is_int(v) and v >= 0 and v % IMAGE_SIZE_MULTIPLE == 0,
            "0 (the preset's) or a positive multiple of 28",
        ),
        section=0,
        keep=0,
    )


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    image_size: int = image_size_setting(448)
    patch_size: int = 14
    width: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_dim: int = 4096
    ln_eps: float = 1e-6
    drop_path_rate: float = setting(
        0.1, "InternViT stochastic depth (training only)", expected=PROBABILITY
    )
    downsample_ratio: float = setting(
        0.5,
        "pixel shuffle ratio r: each view gives (grid·r)² LLM tokens (0.5: the reference's; "
        "1.0: one token per 14-px patch, 4x the tokens)",
        expected=one_of((0.25, 0.5, 1.0)),
    )
    projector_ln_eps: float = 1e-5
    out_dim: int = 896
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    scan_layers: bool = setting(False, "nn.scan over the InternViT and Qwen2 layers")
    remat: RematPolicy = remat_setting("vision")
    attention_impl: str | None = None
    seq_pad_to: int | None = (
        None  # token-count multiple inside the layers; None = what attention_impl needs
    )

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def tokens_per_image(self) -> int:
        return int(self.grid * self.downsample_ratio) ** 2

    @property
    def pad_to(self) -> int:
        """Multiple the 1 + G² tokens are padded to once, before the layers (cuDNN: 8); 0 = none."""
        return pad_multiple(self.attention_impl) if self.seq_pad_to is None else self.seq_pad_to

    @classmethod
    def full(cls, **kw) -> VisionConfig:
        return cls(**kw)

    @classmethod
    def tiny(cls, **kw) -> VisionConfig:
        base = dict(image_size=56, width=32, depth=2, num_heads=4, mlp_dim=64, out_dim=32)
        return cls(**{**base, **kw})


def pixel_shuffle(x: jax.Array, ratio: float = 0.5) -> jax.Array:
    """InternVL pixel shuffle v2: (N, G, G, C) -> (N, (G·r)², C/r²).

    With r = 0.5: out[n, i·G/2 + j, di·2C + dj·C + c] = x[n, 2i+di, 2j+dj, c].
    """
    n, g, g2, c = x.shape
    if g != g2:
        raise ValueError(f"pixel_shuffle expects a square grid, got {x.shape}")
    s = int(round(1 / ratio))
    if g % s:
        raise ValueError(f"grid {g} is not divisible by 1/ratio = {s}")
    x = x.reshape(n, g // s, s, g // s, s, c)  # n, i, di, j, dj, c
    x = x.transpose(0, 1, 3, 2, 4, 5)  # n, i, j, di, dj, c
    return x.reshape(n, (g // s) ** 2, s * s * c)


class VisionAttention(nn.Module):
    """x (N, T, width) -> (N, T, width);
    only the first `num_valid` tokens are attended (None: all)."""

    cfg: VisionConfig
    num_valid: int | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        hd = cfg.width // cfg.num_heads
        kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        qkv = [
            Dense((cfg.num_heads, hd), ("embed", "heads", "head_dim"), name=n, **kw)(x)
            for n in "qkv"
        ]
        y = attention(
            *qkv, scale=hd**-0.5, implementation=cfg.attention_impl, key_lengths=self.num_valid
        )
        return Dense(cfg.width, ("heads", "head_dim", "embed"), in_dims=2, name="proj", **kw)(y)


class VisionMLP(nn.Module):
    cfg: VisionConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.cfg.dtype, param_dtype=self.cfg.param_dtype)
        x = gelu_exact(Dense(self.cfg.mlp_dim, ("embed", "mlp"), name="fc1", **kw)(x))
        return Dense(self.cfg.width, ("mlp", "embed"), name="fc2", **kw)(x)


class VisionLayer(nn.Module):
    """Pre-LN block with layer scale and drop path:
    x += dp(attn(n1 x)·ls1); x += dp(mlp(n2 x)·ls2)."""

    cfg: VisionConfig
    deterministic: bool = True
    num_valid: int | None = None  # tokens beyond are padding: never attended

    @nn.compact
    def __call__(self, x: jax.Array, drop_rate: jax.Array):
        cfg = self.cfg
        norm = lambda name: LayerNorm(
            cfg.ln_eps, dtype=cfg.dtype, param_dtype=cfg.param_dtype, name=name
        )
        scale = lambda name: self.param(
            name,
            nn.with_logical_partitioning(nn.initializers.ones_init(), ("norm",)),
            (cfg.width,),
            cfg.param_dtype,
        )
        rng = None if self.deterministic else self.make_rng("dropout")
        rngs = (None, None) if rng is None else tuple(jax.random.split(rng))
        y = VisionAttention(cfg, self.num_valid, name="attn")(norm("norm1")(x)) * jnp.asarray(
            scale("ls1"), cfg.dtype
        )
        x = x + drop_path(y, drop_rate, rngs[0], self.deterministic)
        y = VisionMLP(cfg, name="mlp")(norm("norm2")(x)) * jnp.asarray(scale("ls2"), cfg.dtype)
        x = x + drop_path(y, drop_rate, rngs[1], self.deterministic)
        return x, None


class InternViT(nn.Module):
    """Images (N, H, W, 3) normalized -> last hidden states (N, 1 + G², width), CLS first."""

    cfg: VisionConfig

    @nn.compact
    def __call__(self, images: jax.Array, deterministic: bool = True) -> jax.Array:
        cfg = self.cfg
        n, h, w, c = images.shape
        if (h, w, c) != (cfg.image_size, cfg.image_size, 3):
            raise ValueError(
                f"images: expected (N, {cfg.image_size}, {cfg.image_size}, 3), got {images.shape}"
            )
        p, g = cfg.patch_size, cfg.grid
        patches = images.reshape(n, g, p, g, p, 3).transpose(0, 1, 3, 2, 4, 5)
        x = Dense(
            cfg.width,
            ("patch", "patch", "channels", "embed"),
            in_dims=3,
            name="patch_embedding",
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
        )(patches).reshape(n, g * g, cfg.width)
        cls = self.param(
            "class_embedding",
            nn.with_logical_partitioning(nn.initializers.normal(0.02), (None, None, "embed")),
            (1, 1, cfg.width),
            cfg.param_dtype,
        )
        pos = self.param(
            "position_embedding",
            nn.with_logical_partitioning(nn.initializers.normal(0.02), (None, "tokens", "embed")),
            (1, g * g + 1, cfg.width),
            cfg.param_dtype,
        )
        x = jnp.concatenate(
            [jnp.broadcast_to(jnp.asarray(cls, cfg.dtype), (n, 1, cfg.width)), x], axis=1
        )
        x = x + jnp.asarray(pos, cfg.dtype)
        t = x.shape[1]
        extra = pad_length(t, cfg.pad_to)
        # once here, not in every layer's attention; the padded tokens are never attended
        x = pad_axis(x, 1, extra)
        rates = jnp.asarray(np.linspace(0.0, cfg.drop_path_rate, cfg.depth), jnp.float32)
        x = run_layers(
            VisionLayer,
            x,
            rates,
            num_layers=cfg.depth,
            scan=cfg.scan_layers,
            remat=cfg.remat,
            cfg=cfg,
            deterministic=deterministic,
            num_valid=t if extra else None,
        )
        return x[:, :t]


class Projector(nn.Module):
    """`mlp1`: LayerNorm(4096, eps 1e-5) -> Linear -> GELU -> Linear -> (N, T, out_dim)."""

    cfg: VisionConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        x = LayerNorm(cfg.projector_ln_eps, name="norm", **kw)(x)
        x = gelu_exact(Dense(cfg.out_dim, ("mlp", "embed"), name="fc1", **kw)(x))
        return Dense(cfg.out_dim, ("embed", "embed_out"), name="fc2", **kw)(x)


class VisionTower(nn.Module):
    """InternViT + pixel shuffle + mlp1: images (N, H, W, 3) -> image tokens
    (N, tokens_per_image, out_dim)."""

    cfg: VisionConfig

    @nn.compact
    def __call__(self, images: jax.Array, deterministic: bool = True) -> jax.Array:
        x = InternViT(self.cfg, name="vision_model")(images, deterministic)[:, 1:]
        n, t, c = x.shape
        g = int(round(t**0.5))
        x = pixel_shuffle(x.reshape(n, g, g, c), self.cfg.downsample_ratio)
        return Projector(self.cfg, name="mlp1")(x)
