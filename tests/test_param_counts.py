"""Full-size presets: parameter counts from `jax.eval_shape` equal the reference model's."""

import math

import jax
import jax.numpy as jnp
from flax.core import meta

from evojax.models.backbone import BackboneConfig, VLBackbone
from evojax.models.intern_vit import InternViT, Projector, VisionConfig


def count(tree) -> int:
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(meta.unbox(tree)))


def test_full_backbone_param_counts():
    cfg = BackboneConfig.full()
    b, v, length = 1, 3, 1024
    s = cfg.vision.image_size
    args = (
        jnp.zeros((b, v, s, s, 3)),
        jnp.zeros((b, length), jnp.int32),
        jnp.ones((b, length), bool),
        jnp.ones((b, v), bool),
    )
    shapes = jax.eval_shape(lambda: VLBackbone(cfg).init(jax.random.key(0), *args))["params"]
    assert count(shapes["vision"]["vision_model"]) == 304_012_288
    assert count(shapes["vision"]["mlp1"]) == 4_482_816
    assert count(shapes["embed_tokens"]) + count(shapes["language_model"]) == 344_674_176
    out = jax.eval_shape(lambda p: VLBackbone(cfg).apply({"params": p}, *args), shapes)
    assert out.shape == (b, length, 896) and out.dtype == jnp.float32


def test_params_carry_logical_axes_and_scan_stacks_them():
    cfg = VisionConfig.full(scan_layers=True, depth=4)
    x = jnp.zeros((1, 448, 448, 3))
    boxed = jax.eval_shape(lambda: InternViT(cfg).init(jax.random.key(0), x))["params"]
    leaves = jax.tree_util.tree_leaves(boxed, is_leaf=lambda x: isinstance(x, meta.Partitioned))
    assert leaves and all(isinstance(leaf, meta.Partitioned) for leaf in leaves)
    qk = boxed["layers"]["attn"]["q"]["kernel"]
    assert qk.names == ("layers", "embed", "heads", "head_dim") and qk.value.shape == (
        4,
        1024,
        16,
        64,
    )
    proj = jax.eval_shape(lambda: Projector(cfg).init(jax.random.key(0), jnp.zeros((1, 256, 4096))))
    assert count(proj) == 4_482_816
