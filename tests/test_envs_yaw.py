"""The optional yaw action (`envs.make(name, yaw=True)`): action (5,) = [dx, dy, dz, dyaw, grip],
state (5,) = [hand xyz, hand yaw, opening]; the hand turns about world z, fingers and xyz control
work as without yaw, the commanded yaw is clipped, experts still succeed, datasets get 5-dim
features. The default stays 4-dim."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evojax import envs
from evojax.envs.control import ACTION_SCALE, YAW_LIMIT, YAW_SCALE
from evojax.envs.core import quat_yaw, yaw_quat

TASK = "press_button"


@pytest.fixture(scope="module")
def yenv():
    env = envs.make(TASK, image_size=16, yaw=True)
    return env, jax.jit(env.reset), jax.jit(env.step), jax.jit(env.state_vector)


def _run(step, s, a, n):
    a = jnp.asarray(a, jnp.float32)
    for _ in range(n):
        s = step(s, a)
    return s


def _hand_mat(env, s):
    return np.asarray(s.data.xmat[env.hand_body]).reshape(3, 3)


def test_dims_default_and_yaw(yenv):
    env, reset, _, sv = yenv
    assert (env.action_dim, env.state_dim, env.yaw) == (5, 5, True)
    d = envs.make(TASK, image_size=16)
    assert (d.action_dim, d.state_dim, d.yaw) == (4, 4, False)
    s = reset(jax.random.PRNGKey(0))
    v = np.asarray(sv(s.data))
    assert v.shape == (5,)
    np.testing.assert_allclose(v[:3], np.asarray(s.data.mocap_pos[0]), atol=0.01)
    assert v[3] == 0.0 and abs(v[4] - 1.0) < 0.01  # yaw 0 and open at reset
    np.testing.assert_array_equal(np.asarray(s.data.mocap_quat[0]), [1, 0, 0, 0])
    assert jax.jit(d.state_vector)(d.reset(jax.random.PRNGKey(0)).data).shape == (4,)


def test_yaw_rotates_the_hand_about_z_and_xyz_still_works(yenv):
    env, reset, step, sv = yenv
    s0 = reset(jax.random.PRNGKey(1))
    p0 = np.asarray(env.hand_pos(s0.data))
    s = _run(step, s0, [0, 0, 0, 1, -1], 10)  # +10 * YAW_SCALE
    s = _run(step, s, [0, 0, 0, 0, -1], 5)  # the weld catches up
    want = 10 * YAW_SCALE
    assert abs(float(env.mocap_yaw(s.data)) - want) < 1e-5
    m = _hand_mat(env, s)
    assert (
        abs(np.arctan2(m[1, 0], m[0, 0]) - want) < 0.01
    )  # hand x axis turned by the yaw in the xy plane
    assert m[2, 2] > 0.999  # about world z: the hand stays level
    v = np.asarray(sv(s.data))
    assert abs(v[3] - want) < 0.01 and abs(v[3] - float(env.hand_yaw(s.data))) < 1e-6
    np.testing.assert_allclose(v[:3], p0, atol=0.002)  # turning in place does not move the hand
    # negative yaw back through zero
    s2 = _run(step, s, [0, 0, 0, -1, -1], 16)
    assert abs(float(env.mocap_yaw(s2.data)) - (want - 16 * YAW_SCALE)) < 1e-5
    # xyz control with a turned hand moves it in the world frame, exactly ACTION_SCALE per step
    m0 = np.asarray(s.data.mocap_pos[0])
    s3 = _run(step, s, [1, 0, -0.5, 0, -1], 5)
    np.testing.assert_allclose(
        np.asarray(s3.data.mocap_pos[0]) - m0, [5 * ACTION_SCALE, 0, -2.5 * ACTION_SCALE], atol=1e-6
    )
    s3 = _run(step, s3, [0, 0, 0, 0, -1], 5)
    np.testing.assert_allclose(
        np.asarray(env.hand_pos(s3.data)) - np.asarray(env.hand_pos(s.data)),
        [5 * ACTION_SCALE, 0, -2.5 * ACTION_SCALE],
        atol=0.003,
    )
    assert abs(float(env.hand_yaw(s3.data)) - want) < 0.01  # translation keeps the yaw


@pytest.mark.default_xla
def test_dyaw_zero_is_the_default_env_bit_for_bit(yenv):
    """Same key, same xyz/grip actions: the yaw env with dyaw = 0 follows the 4-dim env exactly."""
    env, reset, step, sv = yenv
    d = envs.make(TASK, image_size=16)
    dstep, dsv = jax.jit(d.step), jax.jit(d.state_vector)
    key = jax.random.PRNGKey(2)
    s, sd = reset(key), jax.jit(d.reset)(key)
    acts = np.array([[1, -0.5, -1, 1], [-0.3, 1, 0.2, -1], [0, 0, -1, 0.5]], np.float32)
    for a in np.repeat(acts, 3, axis=0):
        s = step(s, jnp.asarray(np.insert(a, 3, 0.0)))
        sd = dstep(sd, jnp.asarray(a))
    for k in ("qpos", "qvel", "mocap_pos", "mocap_quat", "xpos"):
        np.testing.assert_array_equal(
            np.asarray(getattr(s.data, k)), np.asarray(getattr(sd.data, k)), err_msg=k
        )
    v, vd = np.asarray(sv(s.data)), np.asarray(dsv(sd.data))
    np.testing.assert_array_equal(v[[0, 1, 2, 4]], vd)


def test_fingers_close_and_open_with_a_turned_hand(yenv):
    env, reset, step, _ = yenv
    s = _run(step, reset(jax.random.PRNGKey(3)), [0, 0, 0, -1, -1], 16)  # yaw -0.8 rad
    s = _run(step, s, [0, 0, 0, 0, 1], 15)
    assert float(env.gripper_opening(s.data)) < 0.1
    s = _run(step, s, [0, 0, 0, 0, -1], 15)
    assert float(env.gripper_opening(s.data)) > 0.9
    m = env.mj_model
    gl, gr = m.geom("finger_l").id, m.geom("finger_r").id
    sep = np.asarray(s.data.geom_xpos[gl] - s.data.geom_xpos[gr])
    yaw = float(env.hand_yaw(s.data))
    assert abs(yaw + 16 * YAW_SCALE) < 0.01
    # fingers open along the turned hand's y axis
    np.testing.assert_allclose(
        sep[:2] / np.linalg.norm(sep[:2]), [-np.sin(yaw), np.cos(yaw)], atol=0.01
    )


def test_yaw_is_clipped_to_the_limit(yenv):
    env, reset, step, _ = yenv
    s = reset(jax.random.PRNGKey(4))
    for sign in (1.0, -1.0):
        near = s.replace(
            data=s.data.replace(
                mocap_quat=s.data.mocap_quat.at[0].set(yaw_quat(sign * (YAW_LIMIT - 0.01)))
            )
        )
        t = _run(step, near, [0, 0, 0, sign * 5.0, -1], 3)  # |dyaw| > 1 is clipped to 1 too
        assert abs(float(env.mocap_yaw(t.data)) - sign * YAW_LIMIT) < 1e-5
    # from yaw 0, 40 steps at full rate would be 2 rad: stops at the limit, and the hand follows
    t = _run(step, s, [0, 0, 0, 1, -1], 40)
    assert abs(float(env.mocap_yaw(t.data)) - YAW_LIMIT) < 1e-5
    assert abs(float(env.hand_yaw(t.data)) - YAW_LIMIT) < 0.01
    assert abs(float(quat_yaw(yaw_quat(jnp.float32(-0.7)))) + 0.7) < 1e-6


def test_expert_with_yaw_succeeds_and_holds_yaw_zero(yenv):
    env, reset, _, _ = yenv
    final, ok, first, traj = envs.rollout_expert(env, jax.random.PRNGKey(5), 2, record=True)
    assert bool(np.all(np.asarray(ok))) and np.all(np.asarray(first) > 0)
    act, st = np.asarray(traj["action"]), np.asarray(traj["state"])
    assert act.shape == (env.max_steps, 2, 5) and st.shape == (env.max_steps, 2, 5)
    assert np.all(act[..., 3] == 0) and np.abs(st[..., 3]).max() < 0.02
    # started turned, the expert steers the commanded yaw back to 0
    s = reset(jax.random.PRNGKey(6))
    s = s.replace(
        data=s.data.replace(mocap_quat=s.data.mocap_quat.at[0].set(yaw_quat(jnp.float32(0.3))))
    )
    a, _ = jax.jit(env.expert)(s, env.expert_init())
    assert a.shape == (5,) and float(a[3]) == -1.0


def test_execute_chunk_takes_the_first_action_dim_dims(yenv):
    from evojax.evaluation.mjx_rollout import Episodes, execute_chunk, random_policy

    env, reset, _, _ = yenv
    s = jax.vmap(reset)(jax.random.split(jax.random.PRNGKey(7), 1))
    a = (
        jnp.zeros((1, 3, 24)).at[:, :, 3].set(1.0).at[:, :, 4].set(-1.0).at[:, :, 5:].set(0.7)
    )  # padded model dims
    ep = Episodes.begin(env, s, env.max_steps)
    s, _ = jax.jit(execute_chunk(env, env.max_steps))(s, ep, a)
    assert abs(float(env.mocap_yaw(jax.tree.map(lambda x: x[0], s.data))) - 3 * YAW_SCALE) < 1e-5
    pol, _ = random_policy(2, env.action_dim)
    acts, _ = pol(None, {"state": jnp.zeros((3, env.state_dim))}, None, (), jax.random.PRNGKey(0))
    assert acts.shape == (3, 2, 5)


def test_generate_with_yaw_writes_5_dim_features(tmp_path):
    from evojax.data.lerobot import LeRobotDataset
    from evojax.envs import generate

    generate.main(
        [
            "--tasks",
            TASK,
            "--episodes",
            "1",
            "--batch",
            "2",
            "--image-size",
            "16",
            "--seed",
            "3",
            "--image-storage",
            "parquet",
            "--yaw",
            "--out",
            str(tmp_path),
        ]
    )
    info = json.loads((tmp_path / TASK / "meta" / "info.json").read_text())
    assert info["features"]["action"]["shape"] == [5] and info["features"]["observation.state"][
        "shape"
    ] == [5]
    ds = LeRobotDataset(tmp_path / TASK)
    cols = ds.read_episode_columns(ds.episodes[0], ["observation.state", "action"])
    n = len(cols["action"])
    assert cols["action"].shape == (n, 5) and cols["observation.state"].shape == (n, 5)
    assert (
        np.all(cols["action"][:, 3] == 0) and np.abs(cols["observation.state"][:, 3]).max() < 0.02
    )
