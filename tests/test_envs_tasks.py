"""Scripted experts solve every task on a fixed seed set; random actions do not (one compile per task)."""

import os

if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from evojax import envs  # noqa: E402

N_EXPERT, N_RANDOM = 12, 4
# Each task costs one MJX compile (10-40 s on 2 CPU cores), so by default: the tight-tolerance cup stack
# and the two-step task (orange-in-box pick-place + button press machines). EVOJAX_ALL_EXPERTS=1 checks
# every task; benchmarks/envs.py --sweep N sweeps all tasks and variants.
TASKS = ["stack_cups", "orange_box_then_button"]
if os.environ.get("EVOJAX_ALL_EXPERTS"):
    TASKS = list(envs.TASKS)


@pytest.fixture(scope="module", params=TASKS)
def rollout(request):
    env = envs.make(request.param, image_size=8)
    mask = jnp.arange(N_EXPERT + N_RANDOM) >= N_EXPERT
    s, ok, first, _ = envs.rollout_expert(env, jax.random.PRNGKey(2026), N_EXPERT + N_RANDOM, random_mask=mask)
    return env, s, np.asarray(ok), np.asarray(first)


def test_expert_success_rate(rollout):
    env, s, ok, first = rollout
    rate = ok[:N_EXPERT].mean()
    assert rate >= 0.95, (env.task.name, ok[:N_EXPERT], first[:N_EXPERT])
    assert np.all(first[:N_EXPERT][ok[:N_EXPERT]] > 5)  # not solved at reset
    assert np.isfinite(np.asarray(s.data.qpos)).all()


def test_random_actions_fail(rollout):
    env, s, ok, first = rollout
    assert ok[N_EXPERT:].sum() == 0, env.task.name


def test_layouts_are_randomised(rollout):
    env, s, ok, first = rollout
    d = s.data
    poses = np.concatenate([np.asarray(d.mocap_pos[:, 1:]).reshape(len(ok), -1),
                            np.asarray(d.qpos[:, 7:]).reshape(len(ok), -1)], 1)
    assert np.unique(np.round(poses, 4), axis=0).shape[0] == len(ok)
    instr = np.asarray(s.params["instruction"])
    assert len(np.unique(instr)) >= 2 and instr.max() < len(env.instructions)


def test_success_predicate_is_state_based():
    """Orange in box: the predicate flips when the orange is teleported into the box with the gripper open."""
    from mujoco import mjx

    env = envs.make("place_orange_in_box", image_size=8)
    data = mjx.put_data(env.mj_model, env.reset_mj(jax.random.PRNGKey(0)))
    latch = jnp.zeros((2,), bool)
    succ = jax.jit(lambda d: env.task.success(env, d, {}, latch)[0])
    assert not bool(succ(data))
    b = env.fix_pos(data, "box")
    a = env.obj_qadr["orange"]
    assert bool(succ(data.replace(qpos=data.qpos.at[a:a + 3].set(b + jnp.array([0.0, 0.0, 0.036])))))
    assert not bool(succ(data.replace(qpos=data.qpos.at[a:a + 3].set(b + jnp.array([0.0, 0.0, 0.15])))))  # above
    closed = data.qpos.at[a:a + 3].set(b + jnp.array([0.0, 0.0, 0.036])).at[env.finger_qadr].set(0.0)
    assert not bool(succ(data.replace(qpos=closed)))  # still held: not placed
