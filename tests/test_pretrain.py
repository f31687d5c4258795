"""Tower pretraining on the simulator's truth (evojax.training.pretrain, envs.pretrain_scenes)."""

import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax.core import meta

from configs.pretrain_depth import get_config as depth_config
from configs.pretrain_vision import get_config as vision_config
from evojax import checkpoint, envs
from evojax.envs import pretrain_scenes as ps
from evojax.models.evo_depth import init_variables
from evojax.models.pretrain_heads import DepthPretrainModel
from evojax.training import pretrain
from evojax.training.model_config import build_model_config


def test_scene_classes_and_depth_follow_the_scene():
    """Each geom's class is that of its top-level body; in a rendered scene every pixel that sees
    a geom has a depth, the sky none, and the policy camera sees the task's object."""
    env = envs.make("place_orange_in_box", image_size=32)
    cls = ps.geom_classes(env)
    m = env.mj_model
    body = lambda g: m.body(int(m.geom_bodyid[g])).name
    for g in range(m.ngeom):
        name = m.geom(g).name
        if name in ("table", "floor"):
            assert cls[g] == ps.TABLE, name
        elif name in ("palm", "wrist", "finger_l", "finger_r"):
            assert cls[g] == ps.GRIPPER, name
        elif body(g) == "orange":
            assert cls[g] == ps.MANIPULATED, name
    assert (cls == ps.FIXTURES).any()  # the box
    out = ps.render_scenes(env, jax.random.PRNGKey(0), 4, extra_views=1, chunk=4)
    assert out["rgb"].shape == (4, 3, 32, 32, 3) and out["depth"].shape == (4, 3, 32, 32)
    sky = out["classes"] == ps.SKY
    assert np.all(out["depth"][sky] == 0) and np.all(out["depth"][~sky] > 0)
    assert (out["classes"][:, 0] == ps.MANIPULATED).any(axis=(1, 2)).all()  # external camera
    # random viewpoints differ from scene to scene
    assert not np.array_equal(out["rgb"][0, 2], out["rgb"][1, 2])


def test_look_at_is_a_camera_frame_facing_the_target():
    pos, target = jnp.array([0.5, 0.2, 0.4]), jnp.array([-0.1, 0.0, 0.02])
    mat = np.asarray(ps.look_at(pos, target))
    np.testing.assert_allclose(mat.T @ mat, np.eye(3), atol=1e-6)
    fwd = np.asarray(target - pos) / np.linalg.norm(target - pos)
    np.testing.assert_allclose(-mat[:, 2], fwd, atol=1e-6)
    assert mat[2, 1] > 0  # image up points up


def test_depth_metrics():
    d = np.ones((2, 1, 2, 2), np.float32)
    d[0, 0, 0, 0] = 0.0  # the sky: not counted
    out = np.log(np.full_like(d, 1.1))
    out[1, 0, 0, 0] = np.log(2.0)  # one pixel off by 2x
    rows = jnp.array([True, True])
    m = pretrain.finish_metrics("depth", pretrain.metric_sums("depth", out, {"depth": d}, rows))
    assert m["abs_rel"] == pytest.approx((6 * 0.1 + 1.0) / 7, rel=1e-5)
    assert m["delta1"] == pytest.approx(6 / 7)
    only_first = pretrain.metric_sums("depth", out, {"depth": d}, jnp.array([True, False]))
    assert int(only_first["pixels"]) == 3  # a padded row counts nothing


def test_segmentation_metrics():
    k = len(ps.SEG_CLASSES)
    labels = np.array([[[[0, 1], [1, 3]]]], np.uint8)  # (1, 1, 2, 2)
    pred = np.array([[[[0, 1], [3, 3]]]])
    logits = jax.nn.one_hot(pred, k)
    s = pretrain.metric_sums("segmentation", logits, {"classes": labels}, jnp.array([True]))
    m = pretrain.finish_metrics("segmentation", s)
    assert m["pixel_accuracy"] == pytest.approx(0.75)
    assert m["iou_sky"] == 1.0 and m["iou_table"] == 0.5 and m["iou_manipulated"] == 0.5
    assert m["miou"] == pytest.approx((1.0 + 0.5 + 0.5) / 3)


def _tiny(config, tmp_path, name):
    c = config
    c.model.preset, c.model.dtype = "tiny", "float32"
    c.pretrain.tasks, c.pretrain.variants = "place_orange_in_box", "default"
    c.pretrain.scenes_per_env, c.pretrain.heldout_per_env, c.pretrain.pictures = 8, 4, 2
    c.num_steps, c.batch_size, c.log_every, c.eval.every = 12, 4, 4, 0
    c.warmup_steps, c.lr = 2, 2e-3
    c.workdir = str(tmp_path / name)
    return c


def test_depth_pretraining_learns_and_saves_the_tower(tmp_path, capsys):
    """A few steps lower the depth loss; WORKDIR/final is a policy checkpoint whose IDEM is the
    trained tower (with head.npz it reproduces the recorded held-out metrics exactly) and whose
    other params are the policy's fresh init; pictures per view."""
    c = _tiny(depth_config(), tmp_path, "depth")
    summary = pretrain.run(c)
    losses = [
        float(line.split("loss ")[1].split(",")[0])
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("step ") and "loss" in line
    ]
    assert len(losses) == 3 and losses[-1] < losses[0]
    final = tmp_path / "depth" / "final"
    cfg, variables, _ = checkpoint.load_checkpoint(str(final))
    record = json.loads((final / "training.json").read_text())
    assert record["pretrain"] == "depth" and record["tower"] == "idem"
    assert record["metrics"] == summary["metrics"]
    key = jax.random.fold_in(jax.random.PRNGKey(c.seed), 4)
    fresh = meta.unbox(jax.device_get(init_variables(cfg, key)))["params"]
    for k in fresh:
        same = jax.tree.all(jax.tree.map(np.array_equal, variables["params"][k], fresh[k]))
        assert same == (k != "idem"), k
    # the saved tower + head give the recorded held-out metrics
    head = dict(np.load(tmp_path / "depth" / "head.npz"))
    params = {"idem": variables["params"]["idem"], "head": {"norm": {}, "proj": {}}}
    for k, v in head.items():
        _, mod, leaf = k.split("/")
        params["head"][mod][leaf] = v
    env_list = pretrain.scene_envs(c.pretrain, cfg.idem.image_size)
    held = ps.scene_pool(env_list, jax.random.fold_in(jax.random.PRNGKey(c.seed), 2), 4, 1)
    out = DepthPretrainModel(cfg).apply({"params": params}, held["rgb"])
    m = pretrain.finish_metrics(
        "depth", pretrain.metric_sums("depth", out, held, jnp.ones(4, bool))
    )
    for k, v in summary["metrics"].items():
        if k != "step":
            assert m[k] == pytest.approx(v, rel=1e-4), k
    pics = sorted(p.name for p in (tmp_path / "depth" / "pictures").iterdir())
    assert pics == ["external_cam.png", "random_view_0.png", "wrist_cam.png"]
    with pytest.raises(FileExistsError, match="exists"):
        pretrain.run(c)


def test_pretraining_configs_are_checked():
    assert pretrain.pretrain_problems(depth_config()) == []
    assert pretrain.pretrain_problems(vision_config()) == []
    c = depth_config()
    c.pretrain.target = "normals"
    c.num_steps = 0
    c.lr = -1.0
    assert pretrain.pretrain_problems(c) == [
        "config.pretrain.target: expected one of ('depth', 'segmentation'), got 'normals'",
        "config.num_steps: expected an int >= 1, got 0",
        "config.lr: expected a finite learning rate > 0, got -1.0",
    ]
    assert build_model_config(vision_config().model).backbone.vision.image_size == 112
    assert isinstance(depth_config().pretrain, ml_collections.ConfigDict)
