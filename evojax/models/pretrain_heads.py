"""The towers with light dense heads, for pretraining them on the simulator's truth.

`DepthPretrainModel`: uint8 views (B, V, S, S, 3) -> IDEM (its DA3 preprocessing and backbone, the
policy's `idem` params) -> a per-token linear head -> log-depth (B, V, S, S), S = idem.image_size.
`VisionPretrainModel`: uint8 views (B, V, S, S, 3) -> InternViT + pixel shuffle + mlp1 (the
policy's `vlm/vision` params: exactly the tokens the LLM reads) -> a per-token linear head ->
class logits (B, V, S, S, K), S = vision.image_size. Each head predicts the q×q pixels its token
covers (q = S / tokens per side).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from evojax.models.evo_depth import EvoDepthConfig, vit_pixels
from evojax.models.idem import IDEM
from evojax.models.intern_vit import VisionTower
from evojax.models.layers import Dense, LayerNorm
from evojax.models.preprocess import preprocess_da3


def unpatchify(x: jax.Array, side: int, q: int, channels: int) -> jax.Array:
    """(N, side², q·q·channels) per-token predictions -> (N, side·q, side·q, channels)."""
    n = x.shape[0]
    x = x.reshape(n, side, side, q, q, channels).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(n, side * q, side * q, channels)


class DenseHead(nn.Module):
    """tokens (N, side², C) -> (N, side·q, side·q, channels) in fp32."""

    side: int
    q: int
    channels: int

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        x = LayerNorm(1e-6, name="norm")(tokens.astype(jnp.float32))
        x = Dense(self.q * self.q * self.channels, ("embed", "mlp"), name="proj")(x)
        return unpatchify(x, self.side, self.q, self.channels)


class _VLM(nn.Module):
    """Holds the vision tower under the policy's param path `vlm/vision`."""

    cfg: EvoDepthConfig

    def setup(self):
        self.vision = VisionTower(self.cfg.backbone.vision)

    def __call__(self, pixels, deterministic):
        return self.vision(pixels, deterministic)


class DepthPretrainModel(nn.Module):
    cfg: EvoDepthConfig

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        icfg = self.cfg.idem
        b, v = images.shape[:2]
        px = preprocess_da3(
            images, process_res=icfg.image_size, patch_size=icfg.patch_size, dtype=icfg.dtype
        )
        z = IDEM(icfg, name="idem")(px)  # (B, V, g², 2·dim)
        g = icfg.grid
        out = DenseHead(g, icfg.patch_size, 1, name="head")(z.reshape(b * v, g * g, -1))
        return out.reshape(b, v, g * icfg.patch_size, g * icfg.patch_size)


class VisionPretrainModel(nn.Module):
    cfg: EvoDepthConfig
    num_classes: int

    @nn.compact
    def __call__(self, images: jax.Array, deterministic: bool = True) -> jax.Array:
        vis = self.cfg.backbone.vision
        b, v = images.shape[:2]
        pixels = vit_pixels(images, vis.image_size, vis.dtype, self.cfg.vit_pixels_bf16)
        # (B·V, (g·r)², out_dim)
        tokens = _VLM(self.cfg, name="vlm")(pixels.reshape(b * v, *pixels.shape[2:]), deterministic)
        side = int(round(vis.tokens_per_image**0.5))
        q = vis.image_size // side
        out = DenseHead(side, q, self.num_classes, name="head")(tokens)
        return out.reshape(b, v, side * q, side * q, self.num_classes)
