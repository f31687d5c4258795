"""Meta-World scripted demos (the real env, two worker processes) read by the training loader."""

import json
import os
import subprocess
import sys
import types

import numpy as np
import pytest

pytest.importorskip("metaworld")


def test_two_scripted_demos_through_the_training_loader(tmp_path):
    import ml_collections

    from evojax.data.lerobot import LeRobotDataset
    from evojax.data.loader import make_training_loader
    from evojax.evaluation import metaworld_demos as demos

    out = tmp_path / "mw"
    env = dict(
        os.environ,
        MUJOCO_GL="egl",
        PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""),
    )
    cmd = [
        sys.executable,
        "-m",
        "evojax.evaluation.metaworld_demos",
        "--tasks",
        "handle-press",
        "--episodes",
        "2",
        "--workers",
        "2",
        "--render-size",
        "32",
        "--image-size",
        "32",
        "--out",
        str(out),
        "--no-progress",
    ]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "EGLError" not in p.stderr  # renderers freed before MuJoCo's EGL teardown at exit
    assert (
        "handle-press: kept 2 episodes; scripted policy succeeded in 2 of 2" in p.stdout
    )  # 27, 28 steps

    ds = LeRobotDataset(out / "handle-press")
    info = json.loads((out / "handle-press/meta/info.json").read_text())
    assert info["fps"] == 80 and info["codebase_version"] == "v3.0" and len(ds.episodes) == 2
    assert info["features"]["observation.state"]["shape"] == [8] and info["features"]["action"][
        "shape"
    ] == [4]
    assert info["features"][demos.IMAGE_KEY]["shape"] == [32, 32, 3]
    ep = ds.episodes[0]
    cols = ds.read_episode_columns(ep, ["observation.state", "action"])
    state, action = (
        cols["observation.state"].reshape(ep.length, -1),
        cols["action"].reshape(ep.length, -1),
    )
    assert 10 < ep.length < 400 and np.all(np.abs(action) <= 1)
    assert state[0, 3] == pytest.approx(1.0, abs=1e-3)  # obs[3]: the gripper starts open
    stats = json.loads((out / "norm_stats.json").read_text())["metaworld"]
    assert np.allclose(stats["action"]["min"], np.minimum(action.min(0), stats["action"]["min"]))

    c = ml_collections.ConfigDict(
        {
            "batch_size": 4,
            "seed": 0,
            "workdir": "",
            "data": {
                "source": "lerobot",
                "config_path": str(out / "dataset.yaml"),
                "num_views": 3,
                "seq_len": 48,
                "num_workers": 0,
                "norm_stats_path": str(out / "norm_stats.json"),
            },
        }
    )
    ns = types.SimpleNamespace
    model_cfg = ns(backbone=ns(vision=ns(image_size=16, tokens_per_image=4)), expert=ns(horizon=4))
    b = next(make_training_loader(c, model_cfg))
    assert (
        b["images"].shape == (4, 3, 16, 16, 3)
        and b["image_mask"][:, :1].all()
        and not b["image_mask"][:, 1:].any()
    )
    assert (
        b["images"][:, 0].max() > 0
        and b["action_mask"][:, :, :4].all()
        and not b["action_mask"][:, :, 4:].any()
    )
    assert b["state_mask"][:, :8].all() and not b["state_mask"][:, 8:].any()
    assert np.all(np.abs(b["state"]) <= 1 + 1e-6)
