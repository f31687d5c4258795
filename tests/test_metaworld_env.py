"""The real Meta-World (metaworld 3.1.1) on the project's MuJoCo: the weld-reset fix."""

import mujoco
import numpy as np
import pytest

pytest.importorskip("metaworld")

from evojax.evaluation import metaworld_client as mw
from evojax.evaluation import metaworld_compat as compat

WELD_XML = """<mujoco><worldbody><body name="m" mocap="true"/>
<body name="b"><freejoint/><geom size=".1"/></body></worldbody>
<equality><weld body1="m" body2="b"/></equality></mujoco>"""


def test_reset_mocap_welds_writes_the_first_entries():
    model = mujoco.MjModel.from_xml_string(WELD_XML)
    width = compat.eq_data_width()
    assert model.eq_data.shape == (1, width)
    tail = model.eq_data[0, len(compat.WELD_RESET) :].copy()
    if width != len(compat.WELD_RESET):  # what metaworld's own reset does on this MuJoCo
        with pytest.raises(ValueError, match="broadcast"):
            model.eq_data[0] = np.asarray(compat.WELD_RESET)
    compat.reset_mocap_welds(model)
    assert model.eq_data[0, : len(compat.WELD_RESET)].tolist() == list(compat.WELD_RESET)
    assert model.eq_data[0, len(compat.WELD_RESET) :].tolist() == tail.tolist()


def test_fix_is_a_no_op_where_shapes_agree():
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    before = SawyerMocapBase.__dict__["reset_mocap_welds"]
    assert compat.fix_mocap_weld_reset(width=len(compat.WELD_RESET)) is False
    assert SawyerMocapBase.__dict__["reset_mocap_welds"] is before


def test_real_env_scripted_reach_succeeds():
    """evojax's env factory builds the real env; Meta-World's scripted policy solves it."""
    from metaworld.policies import ENV_POLICY_MAP

    envs = mw.MetaWorldTaskEnvs(seed=0, render=False)
    env = envs("reach", 0)
    weld = [i for i in range(env.model.neq) if env.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD]
    assert weld and env.model.eq_data[weld[0], :11].tolist() == list(compat.WELD_RESET)
    assert compat.fix_mocap_weld_reset() is (compat.eq_data_width() != len(compat.WELD_RESET))
    policy = ENV_POLICY_MAP[mw.full_task_name("reach")]()
    obs, success = mw._reset(env), False
    for _ in range(200):
        obs, _, done, info = mw._step(env, np.clip(policy.get_action(obs), -1, 1))
        success = info["success"] > 0
        if success or done:
            break
    assert success
    assert obs.shape == (39,)
    # episode indices 50 apart get different goal variations (MT1 draws 50 per seed)
    goal = [mw._reset(envs("reach", ep))[-3:] for ep in (0, 50, 0)]
    assert not np.allclose(goal[0], goal[1]) and np.allclose(goal[0], goal[2])
    envs.close()


QUALITY_XML = """<mujoco><visual><quality shadowsize="4096" offsamples="4"/></visual>
<worldbody><geom size=".1"/></worldbody></mujoco>"""


def test_render_settings_default_keeps_the_scene_and_options_write_it():
    import argparse

    model = mujoco.MjModel.from_xml_string(QUALITY_XML)
    mw.RenderSettings().apply(model)
    assert (model.vis.quality.shadowsize, model.vis.quality.offsamples) == (4096, 4)
    mw.RenderSettings(shadow_size=0, multisamples=1).apply(model)
    assert (model.vis.quality.shadowsize, model.vis.quality.offsamples) == (0, 1)
    with pytest.raises(ValueError, match="shadow_size"):
        mw.RenderSettings(shadow_size=-1)
    p = argparse.ArgumentParser()
    mw.add_render_args(p)
    assert mw.render_settings(p.parse_args([])) == mw.RenderSettings()
    fast = mw.render_settings(p.parse_args(["--shadow-size", "512", "--multisamples", "0"]))
    assert fast == mw.RenderSettings(512, 0) and "512" in fast.describe()


def test_task_envs_apply_render_settings_before_rendering():
    """The real env's scene keeps its own quality by default; settings reach its model."""
    env = mw.MetaWorldTaskEnvs(seed=0, render=False)("button-press", 0)
    assert (env.model.vis.quality.shadowsize, env.model.vis.quality.offsamples) == (4096, 4)
    envs = mw.MetaWorldTaskEnvs(seed=0, render=False, settings=mw.RenderSettings(256, 0))
    env = envs("button-press", 0)
    assert (env.model.vis.quality.shadowsize, env.model.vis.quality.offsamples) == (256, 0)
    envs.close()


def test_demos_and_eval_command_lines_pass_the_same_render_settings(monkeypatch, tmp_path, capsys):
    from evojax.evaluation import metaworld_demos, metaworld_eval

    flags = ["--shadow-size", "0", "--multisamples", "0", "--image-size", "112"]
    seen = {}

    def generate(tasks, episodes, out, *a, settings, action_noise, state_layout):
        seen["demos"], seen["demos_layout"] = settings, state_layout
        return {}

    def evaluate_parallel(url, tasks, episodes, *a, state_layout):
        seen["eval"], seen["eval_image_size"] = a[-1], a[-2]
        seen["eval_layout"] = state_layout
        return {"rows": [], "per_difficulty": {}, "overall": 0.0, "episodes": 0}

    monkeypatch.setattr(metaworld_demos, "generate", generate)
    monkeypatch.setattr(metaworld_eval, "evaluate_parallel", evaluate_parallel)
    monkeypatch.setattr(metaworld_eval, "format_table", lambda res: "")
    metaworld_demos.main(["--tasks", "reach", "--out", str(tmp_path), *flags])
    out = str(tmp_path / "r.json")
    metaworld_eval.main(["--server", "ws://x", "--tasks", "reach", "--out", out, *flags])
    assert seen["demos"] == seen["eval"] == mw.RenderSettings(0, 0)
    assert seen["eval_image_size"] == 112
    metaworld_eval.main(["--server", "ws://x", "--tasks", "reach", "--out", out])
    assert seen["eval"] == mw.RenderSettings() and seen["eval_image_size"] == mw.IMAGE_SIZE
    assert seen["demos_layout"] == seen["eval_layout"] == "reference"  # the reference's obs[:8]
    metaworld_demos.main(["--tasks", "reach", "--out", str(tmp_path), "--state-layout", "goal"])
    metaworld_eval.main(
        [
            "--server",
            "ws://x",
            "--tasks",
            "reach",
            "--out",
            out,
            *flags[4:],
            "--state-layout",
            "goal",
        ]
    )
    assert seen["demos_layout"] == seen["eval_layout"] == "goal"
    bad = ["--tasks", "reach", "--out", out, "--state-layout", "x"]
    for main, argv in (
        (metaworld_demos.main, bad),
        (metaworld_eval.main, ["--server", "ws://x", *bad]),
    ):
        with pytest.raises(SystemExit):
            main(argv)
        assert "invalid choice: 'x'" in capsys.readouterr().err


class _FakeServer:
    """Stands for metaworld_eval's in-process server."""

    url, stats = "ws://local", {}

    class batcher:
        batches = 0

    def stop(self):
        pass


def test_in_process_server_takes_the_state_padding_switch(monkeypatch, tmp_path):
    from evojax.evaluation import metaworld_eval

    seen = []

    def local_server(checkpoint, workers, wait_ms, image_size, pad_state_before_norm):
        seen.append(pad_state_before_norm)
        return _FakeServer()

    monkeypatch.setattr(metaworld_eval, "_local_server", local_server)
    monkeypatch.setattr(
        metaworld_eval,
        "evaluate_parallel",
        lambda *a, **k: {"rows": [], "per_difficulty": {}, "overall": 0.0, "episodes": 0},
    )
    monkeypatch.setattr(metaworld_eval, "format_table", lambda res: "")
    common = ["--checkpoint", "ck", "--tasks", "reach", "--out", str(tmp_path / "r.json")]
    metaworld_eval.main(common)
    metaworld_eval.main([*common, "--no-pad-state-before-norm"])
    assert seen == [True, False]  # the reference quirk unless switched to the training convention
    from evojax.evaluation import common, libero_client

    for main in (metaworld_eval.main, libero_client.main):
        with pytest.raises(SystemExit):  # a remote server's padding is that server's own setting
            main(["--server", "ws://x", "--no-pad-state-before-norm"])
    made = []
    monkeypatch.setattr(common, "connect_policy", lambda *a, **k: made.append((a, k)))
    p = common.client_parser(None)
    common.client_policy(common.parse_client_args(p, ["--checkpoint", "ck"]))
    common.client_policy(
        common.parse_client_args(p, ["--checkpoint", "ck", "--no-pad-state-before-norm"])
    )
    common.client_policy(common.parse_client_args(p, ["--server", "ws://x"]))
    assert made == [
        ((), {"checkpoint": "ck", "pad_state_before_norm": True}),
        ((), {"checkpoint": "ck", "pad_state_before_norm": False}),
        (("ws://x",), {}),
    ]


def test_missing_metaworld_names_the_install_command(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "metaworld", None)  # `import metaworld` raises ImportError
    with pytest.raises(ImportError, match=r"--no-deps -r requirements/metaworld\.txt"):
        mw.full_task_name("reach")


def test_metaworld_extra_is_the_requirements_file_less_metaworld():
    """`evojax[metaworld]` resolves (no metaworld and its mujoco pin); the rest equals the file."""
    import pathlib
    import tomllib

    root = pathlib.Path(__file__).resolve().parents[1]
    extra = tomllib.loads((root / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]["metaworld"]
    lines = (root / "requirements/metaworld.txt").read_text().splitlines()
    pins = [s.split("#")[0].strip() for s in lines if s.split("#")[0].strip()]
    assert "metaworld==3.1.1" in pins and not any(p.startswith("metaworld") for p in extra)
    assert sorted(extra) == sorted(p for p in pins if not p.startswith("metaworld"))


def test_state_layouts_reference_is_obs8_and_goal_appends_the_target_pos():
    """The real pick-place env: 'reference' serves obs[:8], 'goal' obs[:8] + the env's goal."""
    envs = mw.MetaWorldTaskEnvs(seed=0, render=False)
    goals = []
    for ep in (0, 1):
        env = envs("pick-place", ep)
        obs = mw._reset(env)
        target = np.asarray(env.unwrapped._target_pos)
        ref, goal = mw.served_state(obs, "reference"), mw.served_state(obs, "goal")
        np.testing.assert_array_equal(ref, np.asarray(obs, np.float64)[:8])
        np.testing.assert_array_equal(goal[:8], ref)
        np.testing.assert_allclose(goal[8:], target, atol=1e-6)
        assert goal.shape == (mw.state_width("goal"),) == (11,)
        assert mw.state_width("reference") == len(mw.STATE_NAMES["reference"]) == 8
        assert len(mw.STATE_NAMES["goal"]) == 11
        goals.append(goal[8:])
        frame = np.zeros((32, 32, 3), np.uint8)
        req = mw.build_request(frame, obs, "pick place", image_size=16, state_layout="goal")
        assert req["state"] == goal.tolist()
        assert mw.build_request(frame, obs, "pick place", image_size=16)["state"] == ref.tolist()
    assert not np.allclose(goals[0], goals[1])  # the goal varies with the goal variation
    assert mw.served_state(obs, "goal", np.float32).dtype == np.float32
    with pytest.raises(ValueError, match="unknown state layout 'full'"):
        mw.served_state(obs, "full")
    with pytest.raises(ValueError, match="reads obs\\[38\\]"):
        mw.served_state(obs[:8], "goal")
    envs.close()


def _norm_stats_checkpoint(path, width):
    """A directory with only norm_stats.json, its state `width` wide (all the check reads)."""
    import json

    path.mkdir()
    arm = {
        "observation.state": {"min": [-1.0] * width, "max": [1.0] * width},
        "action": {"min": [-1.0] * 4, "max": [1.0] * 4},
    }
    (path / "norm_stats.json").write_text(json.dumps({"metaworld": arm}))
    return str(path)


def test_eval_with_a_mismatching_state_layout_fails_naming_both(monkeypatch, tmp_path, capsys):
    from evojax.evaluation import metaworld_eval

    ck8 = _norm_stats_checkpoint(tmp_path / "ck8", 8)
    ck11 = _norm_stats_checkpoint(tmp_path / "ck11", 11)
    assert mw.checkpoint_state_width(ck8) == 8 and mw.checkpoint_state_width(ck11) == 11
    mw.check_state_width(ck8, "reference")
    mw.check_state_width(ck11, "goal")
    assert mw.checkpoint_state_width(str(tmp_path)) is None  # no norm stats: nothing to check
    mw.check_state_width(str(tmp_path), "goal")
    with pytest.raises(ValueError) as e:
        mw.check_state_width(ck8, "goal")
    msg = str(e.value)
    assert (
        "normalizes 8 state values" in msg
        and "--state-layout goal serves 11 (obs[:8] + obs[36:39])" in msg
    )
    assert "pass --state-layout reference" in msg and ck8 in msg

    seen = []

    def local_server(checkpoint, *a):
        seen.append(("server", checkpoint))
        return _FakeServer()

    def evaluate_parallel(url, tasks, episodes, *a, state_layout):
        seen.append(("eval", state_layout))
        return {"rows": [], "per_difficulty": {}, "overall": 0.0, "episodes": 0}

    monkeypatch.setattr(metaworld_eval, "_local_server", local_server)
    monkeypatch.setattr(metaworld_eval, "evaluate_parallel", evaluate_parallel)
    monkeypatch.setattr(metaworld_eval, "format_table", lambda res: "")
    out = ["--tasks", "pick-place", "--out", str(tmp_path / "r.json")]
    for ck, layout in ((ck8, "goal"), (ck11, "reference")):
        with pytest.raises(SystemExit):
            metaworld_eval.main(["--checkpoint", ck, "--state-layout", layout, *out])
        err = capsys.readouterr().err
        assert "state layout mismatch" in err and f"--state-layout {layout} serves" in err
        other = "reference" if layout == "goal" else "goal"
        assert f"pass --state-layout {other}" in err
    assert seen == []  # refused before the server was built
    metaworld_eval.main(["--checkpoint", ck11, "--state-layout", "goal", *out])
    metaworld_eval.main(["--checkpoint", ck8, *out])
    metaworld_eval.main(["--server", "ws://x", "--state-layout", "goal", *out])
    assert seen == [
        ("server", ck11),
        ("eval", "goal"),
        ("server", ck8),
        ("eval", "reference"),
        ("eval", "goal"),
    ]
