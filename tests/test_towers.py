"""config.init_towers: separately pretrained towers (any evojax checkpoint holding the tower at the
policy's param path) replace their subtree after the init and init_from, bit for bit, with the
target's dtypes and shardings; a tower of other shapes is an error naming the checkpoint, the tower
and the mismatching keys."""

import jax
import numpy as np
import pytest
from test_training import tiny_config

from evojax.checkpoint import save_checkpoint
from evojax.testing.random_weights import random_variables
from evojax.training import towers
from evojax.training.freeze import path_str
from evojax.training.model_config import build_model_config
from evojax.training.trainer import Trainer

# stage 3 trains everything: every param is held in float32 by the train state (no frozen_dtype)
KW = dict(stage="stage3", frozen_dtype="")


def flat(params) -> dict[str, np.ndarray]:
    return {path_str(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(params)[0]}


def in_tower(key: str, name: str) -> bool:
    return key.startswith(towers.TOWERS[name].prefix + "/")


def save_source(path, seed: int, **model) -> tuple[str, dict]:
    """An evojax checkpoint of tiny_config's model (with `model` overrides), random N(0, 0.02)
    weights of `seed` (numpy: unlike any init of the trainer)."""
    c = tiny_config(path, **{f"model.{k}": v for k, v in model.items()})
    cfg = build_model_config(c.model)
    variables = random_variables(cfg, seed=seed, views=c.data.num_views, seq_len=c.data.seq_len)
    return save_checkpoint(str(path), cfg, variables), flat(variables["params"])


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """The params of a run without init_towers (the same seed as every run here)."""
    tr = Trainer(tiny_config(tmp_path_factory.mktemp("base"), **KW))
    return flat(jax.device_get(tr.state.variables()["params"])), tr


def test_init_towers_replace_the_towers_bit_for_bit_after_init_and_init_from(
    base, tmp_path, capsys
):
    base_params, base_tr = base
    src_a, a = save_source(tmp_path / "pretrain_a" / "final", seed=7)  # a run's workdir: final/
    src_b, b = save_source(tmp_path / "pretrain_b", seed=8)  # a checkpoint directory
    tr = Trainer(
        tiny_config(
            tmp_path / "run",
            **KW,
            **{"init_towers.vision": str(tmp_path / "pretrain_a"), "init_towers.idem": src_b},
        )
    )
    out = capsys.readouterr().out
    assert f"init_towers: vision (vlm/vision/) from {src_a}" in out
    assert f"init_towers: idem (idem/) from {src_b}" in out
    got = flat(jax.device_get(tr.state.variables()["params"]))
    assert got.keys() == base_params.keys()
    n = {"vision": 0, "idem": 0, "rest": 0}
    for k, v in got.items():
        tower = next((t for t in towers.TOWERS if in_tower(k, t)), None)
        want = {"vision": a, "idem": b}[tower][k] if tower else base_params[k]
        assert v.dtype == base_params[k].dtype == np.float32, k
        np.testing.assert_array_equal(v, want, err_msg=k)
        n[tower or "rest"] += 1
    assert min(n.values()) > 5, n
    # placed as the run's own params: the same shardings, leaf for leaf
    for x, y in zip(
        jax.tree_util.tree_leaves(tr.state.trainable),
        jax.tree_util.tree_leaves(base_tr.state.trainable),
    ):
        assert x.sharding == y.sharding
    # after init_from: the towers named replace the init_from weights, the rest stay init_from's
    tr = Trainer(
        tiny_config(tmp_path / "run2", **KW, init_from=src_a, **{"init_towers.idem": src_b})
    )
    got = flat(jax.device_get(tr.state.variables()["params"]))
    for k, v in got.items():
        np.testing.assert_array_equal(v, b[k] if in_tower(k, "idem") else a[k], err_msg=k)


def test_a_tower_of_other_shapes_is_refused_naming_the_checkpoint_tower_and_keys(tmp_path):
    src, _ = save_source(tmp_path / "at84", seed=1, image_size=84)
    with pytest.raises(ValueError) as err:
        Trainer(tiny_config(tmp_path / "run", **KW, **{"init_towers.vision": src}))
    msg = str(err.value)
    assert msg.startswith(f"config.init_towers.vision = {src!r}: cannot load the vision tower"), msg
    assert f"{src}/params: its vlm/vision/ params do not match this run's" in msg, msg
    assert (
        "shape: vlm/vision/vision_model/position_embedding checkpoint (1, 37, 32) vs "
        "model (1, 17, 32)" in msg
    ), msg
    assert "its vision config differs (checkpoint vs run): image_size 84 vs 56" in msg, msg
    # a checkpoint without the tower at all (no depth model), and a path that is no checkpoint
    no_depth, _ = save_source(tmp_path / "rgb", seed=1, use_depth=False)
    with pytest.raises(ValueError) as err:
        Trainer(
            tiny_config(
                tmp_path / "run2",
                **KW,
                **{"init_towers.idem": no_depth, "init_towers.vision": str(tmp_path / "nothing")},
            )
        )
    msg = str(err.value)
    assert f"config.init_towers.vision = {str(tmp_path / 'nothing')!r}: " in msg, msg
    assert "not an evojax checkpoint" in msg, msg
    assert f"config.init_towers.idem = {no_depth!r}: cannot load the idem tower (idem/)" in msg
    assert f"{no_depth}/params holds no idem/ params" in msg, msg


def test_the_tower_table_names_subtrees_of_the_policy():
    import jax.numpy as jnp
    from flax.core import meta

    from evojax.models import evo_depth as ed

    cfg = ed.EvoDepthConfig.tiny()
    params = jax.eval_shape(
        lambda k: meta.unbox(ed.init_variables(cfg, k, 1, 3, seq_len=16)), jax.random.key(0)
    )["params"]
    for name, tower in towers.TOWERS.items():
        sub = params
        for k in tower.path:
            sub = sub[k]
        assert jax.tree_util.tree_leaves(sub), name
        conf = cfg
        for attr in tower.config:
            conf = getattr(conf, attr)
        assert conf.dtype == jnp.float32
    assert towers.requested({"vision": "", "idem": "x"}) == {"idem": "x"}
    with pytest.raises(ValueError, match=r"unknown tower\(s\) \['llm'\] \(towers: vision, idem\)"):
        towers.requested({"llm": "x"})
