"""Scripted experts solve every task on a fixed seed set;
random actions do not (one compile per task)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evojax import envs

N_EXPERT, N_RANDOM = 12, 4
# Each task costs one MJX compile (10-40 s on 2 CPU cores), so by default: the tight-tolerance cup
# stack and the two-step task (orange-in-box pick-place + button press machines).
# EVOJAX_ALL_EXPERTS=1 checks every task;
# benchmarks/envs.py --sweep N sweeps all tasks and variants.
TASKS = ["stack_cups", "orange_box_then_button"]
if os.environ.get("EVOJAX_ALL_EXPERTS"):
    TASKS = list(envs.TASKS)


@pytest.fixture(scope="module", params=TASKS)
def rollout(request):
    env = envs.make(request.param, image_size=8)
    mask = jnp.arange(N_EXPERT + N_RANDOM) >= N_EXPERT
    s, ok, first, _ = envs.rollout_expert(
        env, jax.random.PRNGKey(2026), N_EXPERT + N_RANDOM, random_mask=mask
    )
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
    poses = np.concatenate(
        [
            np.asarray(d.mocap_pos[:, 1:]).reshape(len(ok), -1),
            np.asarray(d.qpos[:, 7:]).reshape(len(ok), -1),
        ],
        1,
    )
    assert np.unique(np.round(poses, 4), axis=0).shape[0] == len(ok)
    instr = np.asarray(s.params["instruction"])
    assert len(np.unique(instr)) >= 2 and instr.max() < len(env.instructions)


def test_each_task_module_registers_its_task_in_import_order():
    from evojax.envs import tasks

    assert list(tasks.TASKS) == [
        "place_orange_in_box",
        "ball_in_bucket",
        "stack_cups",
        "press_button",
        "block_on_plate",
        "red_left_of_blue",
        "push_block_to_zone",
        "orange_box_then_button",
    ]
    for name, cls in tasks.TASKS.items():
        assert cls.__module__ == f"evojax.envs.tasks.{name}" and cls.name == name
    with pytest.raises(ValueError, match="'press_button' is registered twice"):
        tasks.register(type("Again", (tasks.Task,), {"name": "press_button"}))
    assert tasks.TASKS["press_button"] is tasks.PressButton


def test_success_predicate_is_state_based():
    """Orange in box: the predicate flips when the orange is teleported into the box with the
    gripper open."""
    from mujoco import mjx

    env = envs.make("place_orange_in_box", image_size=8)
    data = mjx.put_data(env.mj_model, env.reset_mj(jax.random.PRNGKey(0)))
    latch = jnp.zeros((2,), bool)
    succ = jax.jit(lambda d: env.task.success(env, d, {}, latch)[0])
    assert not bool(succ(data))
    b = env.fix_pos(data, "box")
    a = env.obj_qadr["orange"]
    assert bool(
        succ(data.replace(qpos=data.qpos.at[a : a + 3].set(b + jnp.array([0.0, 0.0, 0.036]))))
    )
    assert not bool(
        succ(data.replace(qpos=data.qpos.at[a : a + 3].set(b + jnp.array([0.0, 0.0, 0.15]))))
    )  # above
    closed = (
        data.qpos.at[a : a + 3].set(b + jnp.array([0.0, 0.0, 0.036])).at[env.finger_qadr].set(0.0)
    )
    assert not bool(succ(data.replace(qpos=closed)))  # still held: not placed


# ----------------------------------------------------------------- CPU LAPACK deadlock (regression)
# jaxlib's CPU Cholesky / triangular solve split a batch over XLA's intra-op pool once
# batch * cost >= 2e5 FLOP and block a pool thread until the pieces finish; MJX's step has several
# independent Choleskys, so on a 2-core box vmap(step) over 20+ envs of an nv = 32 scene deadlocked
# (block_on_plate/distractors at B = 32 hung with every thread idle). vmap(env.step) now runs the
# physics in chunks below that size.
def _eqns(jaxpr):
    for e in jaxpr.eqns:
        yield e
        for v in e.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                if hasattr(sub, "eqns"):
                    yield from _eqns(sub)
                elif hasattr(getattr(sub, "jaxpr", None), "eqns"):
                    yield from _eqns(sub.jaxpr)


def test_vmapped_step_lapack_calls_stay_single_threaded():
    from evojax.envs import core

    env = envs.make("block_on_plate/distractors", image_size=8)
    assert env.mj_model.nv == 32 and env.physics_chunk < 32
    b = 32
    s = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), b))
    jaxpr = jax.make_jaxpr(jax.vmap(env.step))(s, jnp.zeros((b, 4))).jaxpr
    costs = []
    for e in _eqns(jaxpr):
        if e.primitive.name == "cholesky":
            shape = e.invars[0].aval.shape
            costs.append((shape, int(np.prod(shape[:-2])) * (shape[-1] ** 3 // 3)))
        elif e.primitive.name == "triangular_solve":
            shape, rhs = e.invars[0].aval.shape, e.invars[1].aval.shape
            costs.append((shape, int(np.prod(shape[:-2])) * rhs[-2] * rhs[-1] * shape[-1]))
    assert (
        len(costs) >= 4
    )  # mass matrix, Newton solver, implicitfast: the calls are still there ...
    assert all(c < core.LAPACK_MIN_PARALLEL_WORK for _, c in costs), (
        costs
    )  # ... each below jaxlib's split


def test_vmapped_step_traces_the_physics_once(monkeypatch):
    """vmap(env.step) traces mjx.step once per env, whatever the batch (plain or chunked vmap):
    the chunked vmap's rule batches the jaxpr of that trace (MJX's Python trace is most of a
    rollout's tracing time)."""
    from mujoco import mjx

    step, calls = mjx.step, []
    monkeypatch.setattr(mjx, "step", lambda *a, **k: calls.append(1) or step(*a, **k))
    env = envs.make("block_on_plate/distractors", image_size=8)
    for b in (4, 32):  # one vmapped call; ceil(32 / physics_chunk) chunks in a lax.map
        s = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), b))
        jax.make_jaxpr(jax.vmap(env.step))(s, jnp.zeros((b, 4)))
    assert len(calls) == 1
    assert 4 <= env.physics_chunk < 32


_HANG_SCRIPT = """
import jax, numpy as np
from evojax import envs
env = envs.make("block_on_plate/distractors", image_size=8)
b = 21  # two chunks of 11 envs (0-10, 11-20 + one padding env)
s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), b))
a = jax.random.uniform(jax.random.PRNGKey(4), (2, b, 4), minval=-1, maxval=1)
src = np.array([20, 11]), np.array([0, 1])  # copies across chunks: env 20 <- env 0, env 11 <- env 1
s = jax.tree.map(lambda x: x.at[src[0]].set(x[src[1]]), s)
a = a.at[:, src[0]].set(a[:, src[1]])
step = jax.jit(jax.vmap(env.step))
for t in range(2):
    s = step(s, a[t])
q = np.asarray(s.data.qpos)
# chunking keeps each env's physics and its slot
np.testing.assert_array_equal(q[src[0]], q[src[1]])
assert np.isfinite(q).all() and np.abs(q[0] - q[2]).max() > 0
print("ok")
"""


def test_batched_step_does_not_deadlock():
    """B = 21 > 18 envs of the nv = 32 scene: hung forever before the fix (B >= 20);
    now two chunks."""
    import subprocess
    import sys

    try:
        r = subprocess.run(
            [sys.executable, "-c", _HANG_SCRIPT],
            capture_output=True,
            text=True,
            timeout=400,
            env=dict(os.environ),
        )
    except subprocess.TimeoutExpired:
        pytest.fail(
            "vmap(env.step) over 21 envs of block_on_plate/distractors hung (CPU LAPACK deadlock)"
        )
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]
