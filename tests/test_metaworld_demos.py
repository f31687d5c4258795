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
    names = info["features"]["observation.state"]["names"]
    assert (
        names == ["hand_x", "hand_y", "hand_z", "gripper_opening"] + names[4:] and len(names) == 8
    )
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


def test_action_noise_perturbs_the_executed_motion_and_records_the_policys_action(monkeypatch):
    """DART-style demos: the env executes action + noise on xyz (never the gripper), the dataset
    records the scripted policy's clean action, and one (seed, task, episode) replays exactly."""
    from evojax.evaluation import metaworld_client as mw
    from evojax.evaluation import metaworld_demos as demos

    envs = mw.MetaWorldTaskEnvs(seed=demos.DEFAULT_SEED, render=False)
    returned, executed = [], []

    class Recording:
        def __init__(self):
            self.policy = demos.scripted_policy("button-press")

        def get_action(self, obs):
            returned.append(np.asarray(self.policy.get_action(obs), np.float32))
            return returned[-1]

    real_step = mw._step

    def step(env, action):
        executed.append(np.array(action))
        return real_step(env, action)

    monkeypatch.setattr(mw, "_step", step)

    def run(noise, seed=demos.DEFAULT_SEED):
        returned.clear(), executed.clear()
        rng = demos.noise_rng(seed, "button-press", 0)
        out = demos._run(envs("button-press", 0), Recording(), 60, action_noise=noise, rng=rng)
        return out, np.stack(returned), np.stack(executed)

    (_, n0, states0, actions0, _), _, exec0 = run(0.0)
    (_, n, states, actions, _), ret, execd = run(0.3)
    np.testing.assert_array_equal(actions, np.clip(ret, -1, 1))  # recorded: the policy's own
    np.testing.assert_array_equal(exec0, actions0)  # no noise: executed == recorded
    motion = execd[:, :3] - actions[:, :3]
    assert np.abs(motion).max() > 0.05 and np.all(np.abs(execd) <= 1)
    np.testing.assert_array_equal(execd[:, 3], actions[:, 3])  # the gripper dim is untouched
    assert not np.allclose(states[1:10], states0[1:10])  # the noise moved the arm off its path
    (_, n2, states2, actions2, _), _, _ = run(0.3)
    assert n2 == n
    np.testing.assert_array_equal(states2, states)
    np.testing.assert_array_equal(actions2, actions)
    (_, _, states3, _, _), _, _ = run(0.3, seed=demos.DEFAULT_SEED + 1)
    assert not np.allclose(states3[1:10], states[1:10])  # the noise depends on the seed
    envs.close()
    with pytest.raises(ValueError, match="action_noise must be >= 0"):
        demos.record_episode("button-press", 0, action_noise=-0.1)


def test_goal_layout_demos_record_the_goal_name_it_and_pass_the_eval_check(tmp_path):
    """--state-layout goal: every recorded state is obs[:8] + the env's goal, info.json names the
    11 values, norm_stats.json covers 11, and the eval check accepts only the goal layout."""
    from evojax.evaluation import metaworld_client as mw
    from evojax.evaluation import metaworld_demos as demos

    envs = mw.MetaWorldTaskEnvs(seed=demos.DEFAULT_SEED, render=False)
    env = envs("pick-place", 0)
    _, n, states, _, _ = demos._run(
        env, demos.scripted_policy("pick-place"), 30, state_layout="goal"
    )
    target = np.asarray(env.unwrapped._target_pos, np.float32)
    assert states.shape == (n, 11) and states.dtype == np.float32
    np.testing.assert_allclose(states[:, 8:], np.broadcast_to(target, (n, 3)), atol=1e-6)
    env = envs("pick-place", 0)
    _, _, ref, _, _ = demos._run(env, demos.scripted_policy("pick-place"), 30)
    np.testing.assert_array_equal(ref, states[:, :8])  # the reference layout: the same obs[:8]
    envs.close()

    out = tmp_path / "mw"
    demos.generate(
        ["reach"],
        1,
        out,
        workers=1,
        render_size=32,
        image_size=32,
        image_storage="parquet",
        progress=False,
        state_layout="goal",
    )
    info = json.loads((out / "reach/meta/info.json").read_text())
    feat = info["features"]["observation.state"]
    assert feat["shape"] == [11] and feat["names"] == list(mw.STATE_NAMES["goal"])
    stats = json.loads((out / "norm_stats.json").read_text())["metaworld"]["observation.state"]
    assert len(stats["min"]) == len(stats["max"]) == 11
    goal = mw.MetaWorldTaskEnvs(seed=demos.DEFAULT_SEED, render=False)
    target = mw._reset(goal("reach", 0))[36:39]  # episode 0's goal, recorded as a constant
    assert np.allclose(stats["min"][8:], target, atol=1e-5)
    assert np.allclose(stats["max"][8:], target, atol=1e-5)
    goal.close()
    mw.check_state_width(str(out), "goal")  # the dir holds norm_stats.json, as a checkpoint does
    with pytest.raises(ValueError, match="normalizes 11 state values.*pass --state-layout goal"):
        mw.check_state_width(str(out), "reference")
