"""Env API: reset/step/observe, BatchEnv auto-reset and episode statistics,
dataset generation round trip."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from evojax import envs

B = 4


@pytest.fixture(scope="module")
def benv():
    return envs.BatchEnv(envs.make("press_button", image_size=16))


def test_observe_shapes(benv):
    bs = benv.reset(jax.random.PRNGKey(0), B)
    obs = benv.observe(bs.env)
    assert obs["images"].shape == (B, 2, 16, 16, 3) and obs["images"].dtype == jnp.uint8
    assert obs["state"].shape == (B, 4)
    np.testing.assert_allclose(
        np.asarray(obs["state"][:, :3]), np.asarray(bs.env.data.mocap_pos[:, 0]), atol=0.01
    )
    assert obs["instruction"].shape == (B,)
    assert all(
        isinstance(benv.env.instruction_text(i), str) for i in np.asarray(obs["instruction"])
    )


def test_batch_auto_reset_and_stats(benv):
    env = benv.env
    bs = benv.reset(jax.random.PRNGKey(1), B)
    c = jax.vmap(lambda _: env.expert_init())(jnp.arange(B))
    first_layout = np.asarray(bs.env.data.mocap_pos[:, 1])
    reset_c = jax.jit(
        lambda c, done: jax.tree.map(
            lambda x, y: jnp.where(done, x, y),
            jax.vmap(lambda _: env.expert_init())(jnp.arange(B)),
            c,
        )
    )
    dones = 0
    for _ in range(60):
        a, c = benv.expert(bs.env, c)
        bs = benv.step(bs, a)
        c = reset_c(c, bs.env.done)
        dones += int(bs.env.done.sum())
        assert np.all(
            np.asarray(bs.env.t)[np.asarray(bs.env.done)] == 0
        )  # finished envs restarted at t=0
    assert np.all(np.asarray(bs.episodes) >= 1) and dones == int(bs.episodes.sum())
    assert np.all(np.asarray(bs.last_success)) and np.all(np.asarray(bs.last_return) >= 1)
    assert np.all((np.asarray(bs.last_length) > 5) & (np.asarray(bs.last_length) < 60))
    assert not np.allclose(
        first_layout, np.asarray(bs.env.data.mocap_pos[:, 1])
    )  # a new layout after reset


def test_time_limit_done(benv):
    bs = benv.reset(jax.random.PRNGKey(5), B)
    t = jnp.array([benv.env.max_steps - 1, 0, 0, 3], jnp.int32)
    bs = bs.replace(env=bs.env.replace(t=t))
    bs = benv.step(bs, jnp.zeros((B, 4)))
    np.testing.assert_array_equal(np.asarray(bs.env.done), [True, False, False, False])
    np.testing.assert_array_equal(np.asarray(bs.env.t), [0, 1, 1, 4])  # the timed-out env was reset
    assert not bool(bs.last_success[0]) and int(bs.episodes[0]) == 1 and int(bs.last_length[0]) == 1


def test_generate_roundtrip(tmp_path):
    from evojax.data.dataset_config import load_config
    from evojax.data.lerobot import LeRobotDataset
    from evojax.envs import generate

    stats = generate.generate(
        ["press_button"], 2, tmp_path, seed=3, batch=2, image_size=16, progress=False
    )
    assert stats["press_button"][0] == 2
    cfg = load_config(tmp_path / "dataset.yaml")
    raw = yaml.safe_load((tmp_path / "dataset.yaml").read_text())
    assert (raw["max_action_dim"], raw["max_state_dim"], raw["max_views"]) == (24, 24, 3)
    spec = cfg.datasets[0]
    ds = LeRobotDataset(spec.path)
    assert ds.version == "v3.0" and len(ds.episodes) == 2
    assert (
        set(spec.views)
        == set(ds.video_keys)
        == {"observation.images.external", "observation.images.wrist"}
    )
    assert all(t in envs.TASKS["press_button"].instructions for t in ds.tasks.values())
    assert ds.fps == envs.control.CONTROL_HZ
    from evojax.data.lerobot import FrameDecoder

    ep = ds.episodes[0]
    cols = ds.read_episode_columns(ep, ["observation.state", "action"])
    assert cols["observation.state"].shape[1] == 4 and cols["action"].shape == (
        len(cols["observation.state"]),
        4,
    )
    assert np.abs(cols["action"]).max() <= 1.0
    img = ds.frame(ep, "observation.images.external", 0, 0.0, FrameDecoder())
    assert img.shape == (16, 16, 3) and img.std() > 5
    # the per-frame stage column, its feature naming the task's stages
    assert ds.features["stage"] == {"dtype": "int64", "shape": [1], "names": ["reach", "press"]}
    stage = ds.read_episode_columns(ep, ["stage"])["stage"]
    assert stage.dtype == np.int64 and stage.shape == (ep.length,) and stage[-1] == 1


def test_generate_parquet_images_match_the_videos(tmp_path):
    from evojax.data.lerobot import FrameDecoder, LeRobotDataset
    from evojax.envs import generate

    kw = dict(seed=3, batch=2, image_size=16, progress=False)
    generate.generate(["press_button"], 1, tmp_path / "mp4", **kw)
    generate.generate(["press_button"], 1, tmp_path / "png", image_storage="parquet", **kw)
    mp4, png = (LeRobotDataset(tmp_path / d / "press_button") for d in ("mp4", "png"))
    assert png.video_keys == [] and set(png.image_keys) == set(mp4.video_keys)
    key = "observation.images.external"
    a = png.frame(png.episodes[0], key, 3, 0.0, FrameDecoder())  # parquet images: by row
    ts = mp4.read_episode_columns(mp4.episodes[0], ["timestamp"])["timestamp"]
    b = mp4.frame(mp4.episodes[0], key, 3, float(ts[3]), FrameDecoder())
    assert a.shape == b.shape == (16, 16, 3) and a.std() > 5
    assert np.abs(a.astype(float) - b).mean() < 8  # the same render; mp4 is lossy, PNG is not
    with pytest.raises(ValueError, match="image_storage"):
        generate.generate(["press_button"], 1, tmp_path / "x", image_storage="jpeg", **kw)


def test_parquet_image_datasets_need_no_pyav(tmp_path):
    """With PyAV absent (as on the GPU image) the readers import;
    mp4 access names the missing package."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['av'] = None\n"
        "from evojax.data import lerobot, write_lerobot\n"
        "from evojax.data.video import encode_video\n"
        "import numpy as np, pathlib\n"
        "try:\n"
        "    encode_video(pathlib.Path(sys.argv[1]), np.zeros((2, 16, 16, 3), np.uint8), 10)\n"
        "except ImportError as e:\n    print('ERR', e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "v.mp4")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "ERR PyAV is needed for mp4 video features: pip install av" in out.stdout


@pytest.fixture(scope="module")
def collected():
    """collect() on a tiny case: 5 episodes of batch 3 (2 rollouts), chunks of 4 frames."""
    from evojax.envs import generate

    env = envs.make("press_button", image_size=32)
    eps, stats = generate.collect(env, 5, seed=7, batch=3, render_batch=4, progress=False)
    return env, eps, stats


def test_collect_frames_match_per_episode_rendering(collected):
    """Chunked, padded rendering gives exactly the frames of rendering each episode on its own."""
    from evojax.envs.core import rollout_expert
    from evojax.envs.generate import VIEW_KEYS

    env, eps, (succ, attempts) = collected
    render = jax.jit(
        jax.vmap(lambda gp, gm, cp, cm: env.renderer.render(gp, gm, cp, cm, env.cam_ids))
    )
    want, key, rnd = [], jax.random.PRNGKey(7), 0
    while len(want) < 5:
        final, ok, first, traj = rollout_expert(env, jax.random.fold_in(key, rnd), 3, record=True)
        rnd += 1
        for b in np.nonzero(np.asarray(ok))[0][: 5 - len(want)]:
            n = int(first[b])
            frames = np.asarray(
                render(
                    *(traj[k][:n, b] for k in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat"))
                )
            )
            want.append(
                {
                    "task": env.instructions[int(final.params["instruction"][b])],
                    "observation.state": np.asarray(traj["state"][:n, b], np.float32),
                    "action": np.asarray(traj["action"][:n, b], np.float32),
                    "stage": np.asarray(traj["stage"][:n, b], np.int64),
                    **{VIEW_KEYS[cam]: frames[:, v] for v, cam in enumerate(env.cameras)},
                }
            )
    assert attempts == 3 * rnd and len(eps) == 5
    assert len({len(e["action"]) for e in eps}) > 1  # episodes of different lengths
    for got, ref in zip(eps, want):
        assert list(got) == list(ref) and got["task"] == ref["task"]
        for k in list(ref)[1:]:
            assert got[k].dtype == ref[k].dtype and got[k].shape == ref[k].shape, k
            np.testing.assert_array_equal(got[k], ref[k], err_msg=k)


def test_collected_stage_labels_follow_the_episode(collected):
    """The stage column of an expert episode: the stage being worked on (the one after the last
    reached), non-decreasing, from the first stage at the start to the last (success, pressing
    the button) at the end."""
    env, eps, _ = collected
    last = len(env.task.stage_names) - 1
    for ep in eps:
        s = ep["stage"]
        assert s.dtype == np.int64 and s.shape == (len(ep["action"]),)
        assert s[0] == 0 and s[-1] == last and np.all(np.diff(s) >= 0), s.tolist()
        assert set(s.tolist()) == set(range(last + 1))


def test_collect_compiles_the_renderer_once(collected):
    """One renderer compile for all episodes and lengths; a padded last chunk is dropped again."""
    from evojax.envs import generate
    from evojax.envs.core import rollout_expert

    env, eps, _ = collected
    assert len({len(e["action"]) for e in eps}) > 1
    assert generate._frame_renderer(env)._cache_size() == 1
    _, _, _, traj = rollout_expert(
        env, jax.random.PRNGKey(1), 3, record=True
    )  # same shapes as collect's
    t, b = (
        np.array([0, 5, 1, 2, 9, 3, 4]),
        np.array([2, 0, 1, 1, 2, 0, 0]),
    )  # 7 frames: 2 chunks of 4
    got = generate.render_frames(env, traj, t, b, render_batch=4)
    assert generate._frame_renderer(env)._cache_size() == 1
    one = jax.jit(jax.vmap(lambda gp, gm, cp, cm: env.renderer.render(gp, gm, cp, cm, env.cam_ids)))
    want = one(*(traj[k][t, b] for k in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")))
    assert got.shape == (7, len(env.cameras), 32, 32, 3) and got.dtype == np.uint8
    np.testing.assert_array_equal(got, np.asarray(want))


def test_action_noise_perturbs_the_executed_motion_and_records_the_clean_action():
    """Noise injection: a policy that commands 'stay, gripper closed' is recorded as exactly that,
    but with action_noise the hand wanders (the executed action was perturbed);
    without noise it stays put."""
    from evojax.envs.core import rollout_expert

    env = envs.make("press_button", image_size=8)
    hold = np.zeros(env.action_dim, np.float32)
    hold[-1] = 1.0

    def stay(state, carry, key):
        return jnp.asarray(hold), carry

    runs = {
        sigma: rollout_expert(
            env, jax.random.PRNGKey(3), 2, steps=6, policy=stay, record=True, action_noise=sigma
        )[3]
        for sigma in (0.0, 0.5)
    }
    for traj in runs.values():
        np.testing.assert_array_equal(
            np.asarray(traj["action"]), np.broadcast_to(hold, (6, 2, env.action_dim))
        )
    drift = {
        s: np.abs(np.asarray(t["state"][-1, :, :3]) - np.asarray(t["state"][0, :, :3])).max()
        for s, t in runs.items()
    }
    assert drift[0.0] < 1e-3, drift
    assert drift[0.5] > 3e-3, drift  # 5 noisy steps of ~5 mm each
    with pytest.raises(ValueError, match="action_noise"):
        rollout_expert(env, jax.random.PRNGKey(3), 2, steps=6, policy=stay, action_noise=-0.1)
