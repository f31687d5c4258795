"""The InternVL3 vision-language backbone: InternViT + mlp1 + truncated Qwen2,
batched over samples and views.

pixel_values (B, V, H, W, 3) normalized, input_ids (B, L), attention_mask (B, L), image_mask (B, V)
-> last hidden states (B, L, hidden) in fp32. The k-th run of `tokens_per_image` IMG_CONTEXT tokens
of a sample is replaced, in order, by view k's projected tokens; the attention mask is zeroed over
the context tokens of views whose `image_mask` is False (their `<img>`, `</img>` and text stay).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from evojax.models.intern_vit import VisionConfig, VisionTower
from evojax.models.qwen2 import LMConfig, Qwen2Decoder, Qwen2Embed

IMG_CONTEXT_ID = 151667


@dataclasses.dataclass(frozen=True)
class BackboneConfig:
    vision: VisionConfig = VisionConfig()
    lm: LMConfig = LMConfig()
    max_views: int = 3
    img_context_id: int = IMG_CONTEXT_ID

    def __post_init__(self):
        if self.vision.out_dim != self.lm.hidden:
            raise ValueError(f"vision.out_dim {self.vision.out_dim} != lm.hidden {self.lm.hidden}")

    @classmethod
    def full(cls, **kw) -> BackboneConfig:
        return cls(**kw)

    @classmethod
    def tiny(cls, **kw) -> BackboneConfig:
        return cls(vision=VisionConfig.tiny(), lm=LMConfig.tiny(), **kw)


def fuse_image_tokens(
    embeds: jax.Array, input_ids: jax.Array, image_tokens: jax.Array, context_id: int
) -> jax.Array:
    """Overwrites, per sample and in order, the rows of `embeds` (B, L, D) whose id is `context_id`
    with the rows of `image_tokens` (B, V·T, D). Extra context tokens beyond V·T keep row V·T-1."""
    is_ctx = input_ids == context_id
    idx = jnp.clip(jnp.cumsum(is_ctx, axis=1) - 1, 0, image_tokens.shape[1] - 1)
    gathered = jnp.take_along_axis(image_tokens, idx[..., None], axis=1).astype(embeds.dtype)
    return jnp.where(is_ctx[..., None], gathered, embeds)


def view_attention_mask(
    attention_mask: jax.Array,
    input_ids: jax.Array,
    image_mask: jax.Array,
    context_id: int,
    tokens_per_image: int,
) -> jax.Array:
    """attention_mask (B, L) with the context tokens of masked-out views (image_mask (B, V) False)
    zeroed."""
    is_ctx = input_ids == context_id
    view = jnp.clip(
        (jnp.cumsum(is_ctx, axis=1) - 1) // tokens_per_image, 0, image_mask.shape[1] - 1
    )
    view_ok = jnp.take_along_axis(image_mask.astype(bool), view, axis=1)
    return attention_mask.astype(bool) & ~(is_ctx & ~view_ok)


class VLBackbone(nn.Module):
    """InternVL3 backbone; params `vision_model`, `mlp1`, `embed_tokens`, `language_model`."""

    cfg: BackboneConfig

    def _check(self, pixel_values, input_ids, attention_mask, image_mask):
        cfg = self.cfg
        s = cfg.vision.image_size
        if pixel_values.ndim != 5 or pixel_values.shape[2:] != (s, s, 3):
            raise ValueError(
                f"pixel_values: expected (B, V, {s}, {s}, 3), got {pixel_values.shape}"
            )
        b, v = pixel_values.shape[:2]
        if v > cfg.max_views:
            raise ValueError(f"pixel_values has {v} views, more than max_views={cfg.max_views}")
        if input_ids.ndim != 2 or input_ids.shape[0] != b:
            raise ValueError(f"input_ids: expected (B={b}, L), got {input_ids.shape}")
        if attention_mask.shape != input_ids.shape:
            raise ValueError(
                f"attention_mask: expected {input_ids.shape}, got {attention_mask.shape}"
            )
        if image_mask.shape != (b, v):
            raise ValueError(f"image_mask: expected (B, V) = {(b, v)}, got {image_mask.shape}")

    @nn.compact
    def __call__(
        self, pixel_values, input_ids, attention_mask, image_mask, deterministic: bool = True
    ):
        cfg = self.cfg
        self._check(pixel_values, input_ids, attention_mask, image_mask)
        b, v = pixel_values.shape[:2]
        flat = pixel_values.reshape((b * v,) + pixel_values.shape[2:])
        img = VisionTower(cfg.vision, name="vision")(flat, deterministic)  # (B·V, T, D)
        img = img.reshape(b, v * img.shape[1], img.shape[2])
        embeds = Qwen2Embed(cfg.lm, name="embed_tokens")(input_ids)
        embeds = fuse_image_tokens(embeds, input_ids, img, cfg.img_context_id)
        mask = view_attention_mask(
            attention_mask, input_ids, image_mask, cfg.img_context_id, cfg.vision.tokens_per_image
        )
        h = Qwen2Decoder(cfg.lm, name="language_model")(embeds, mask)
        return h.astype(jnp.float32)
