"""The logical-axis rules shard a tiny backbone over 8 simulated CPU devices without changing its
output."""

import jax
import numpy as np
import pytest
from flax.core import meta
from jax.sharding import NamedSharding, PartitionSpec

from evojax.models.backbone import BackboneConfig, VLBackbone
from evojax.models.intern_vit import VisionConfig
from evojax.models.qwen2 import LMConfig
from evojax.models.sharding import make_mesh, param_shardings


def test_mesh_shapes():
    assert dict(make_mesh((-1, 1, 1)).shape) == {"data": 8, "fsdp": 1, "tensor": 1}
    assert dict(make_mesh((2, -1, 2)).shape) == {"data": 2, "fsdp": 2, "tensor": 2}
    assert dict(make_mesh((1, 1, 1)).shape) == {"data": 1, "fsdp": 1, "tensor": 1}
    with pytest.raises(ValueError, match="needs 16 devices"):
        make_mesh((4, 4, 1))
    with pytest.raises(ValueError, match="does not divide"):
        make_mesh((3, -1, 1))
    with pytest.raises(ValueError, match="entries"):
        make_mesh((8,))


def test_sharded_backbone_matches_single_device():
    cfg = BackboneConfig(
        vision=VisionConfig.tiny(width=64, num_heads=4, mlp_dim=128, out_dim=64, scan_layers=True),
        lm=LMConfig.tiny(hidden=64, num_heads=4, num_kv_heads=2, mlp_dim=128, scan_layers=True),
    )
    model = VLBackbone(cfg)
    b, v, length = 4, 2, 24
    rng = np.random.default_rng(0)
    pixels = rng.normal(size=(b, v, 56, 56, 3)).astype(np.float32)
    ids = rng.integers(0, 200, (b, length)).astype(np.int32)
    ids[:, 2:10] = cfg.img_context_id  # 2 views x 4 tokens
    attn = np.ones((b, length), bool)
    attn[:, -3:] = False
    image_mask = np.array([[1, 1], [1, 0], [0, 1], [1, 1]], bool)
    args = (pixels, ids, attn, image_mask)
    boxed = model.init(jax.random.key(0), *args)["params"]
    params = meta.unbox(boxed)
    ref = model.apply({"params": params}, *args)

    mesh = make_mesh((2, 2, 2))
    shardings = param_shardings(boxed, mesh)
    qk = shardings["language_model"]["layers"]["self_attn"]["q_proj"]["kernel"]
    assert qk.spec == PartitionSpec(None, "fsdp", "tensor", None)
    sharded = jax.device_put(params, shardings)
    data_sh = NamedSharding(mesh, PartitionSpec(("data", "fsdp")))
    sharded_args = jax.device_put(args, data_sh)
    out = jax.jit(lambda p, *a: model.apply({"params": p}, *a), out_shardings=data_sh)(
        sharded, *sharded_args
    )
    assert len(out.sharding.device_set) == 8
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=2e-5, atol=2e-5)


def test_every_logical_axis_of_the_policy_has_a_rule():
    from evojax.models import evo_depth as ed
    from evojax.models.sharding import LOGICAL_AXIS_RULES

    cfg = ed.EvoDepthConfig.full()
    boxed = jax.eval_shape(lambda: ed.init_variables(cfg, jax.random.key(0), 1, 3, seq_len=1024))[
        "params"
    ]
    leaves = jax.tree_util.tree_leaves(boxed, is_leaf=lambda x: isinstance(x, meta.Partitioned))
    assert all(isinstance(leaf, meta.Partitioned) for leaf in leaves)
    names = {n for leaf in leaves for n in leaf.names if n is not None}
    assert names <= {k for k, _ in LOGICAL_AXIS_RULES}, names - {k for k, _ in LOGICAL_AXIS_RULES}
    shardings = param_shardings(boxed, make_mesh((1, 8, 1)))
    big = shardings["action_head"]["seq_pool_proj"]["kernel"]
    assert big.spec == PartitionSpec("fsdp", None)
