"""eval.py's machinery: chunked execution and episode masking against a Python loop, the expert's
success through the evaluator, and a tiny Evo-Depth policy in the loop end to end."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evojax import envs
from evojax.envs import stages
from evojax.evaluation.mjx_rollout import (
    evojax_policy,
    expert_chunk_policy,
    expert_policy,
    make_rollout,
    random_policy,
    temporal_ensemble,
    wilson_interval,
)


@pytest.fixture(scope="module")
def env():
    return envs.make("place_orange_in_box", image_size=16)


def test_chunked_execution_and_masking_match_a_python_loop(env):
    b, k, max_steps = 2, 4, 10  # 3 chunks of 4; episodes end at step 10, mid-chunk

    def policy(params, obs, states, carry, rng):  # deterministic, depends on the observed state
        base = jnp.tanh(obs["state"][:, :4])
        steps = jnp.arange(k, dtype=jnp.float32)[None, :, None] * 0.1
        return jnp.clip(base[:, None, :] * 0.5 + steps, -1, 1), carry + 1

    fn = make_rollout(
        env, policy, lambda n: jnp.zeros(()), num_envs=b, execute_steps=k, max_steps=max_steps
    )
    ok, length, _, _ = fn(jax.random.key(3))

    # reference: the same resets, one env at a time, a plain Python loop
    k_reset, _ = jax.random.split(jax.random.key(3))
    reset, step, state_vec = (jax.jit(f) for f in (env.reset, env.step, env.state_vector))
    for i, key in enumerate(jax.random.split(k_reset, b)):
        s = reset(key)
        succ_any, t = False, 0
        while t < max_steps:
            base = np.tanh(np.asarray(state_vec(s.data))[:4])
            chunk = np.clip(base[None] * 0.5 + np.arange(k)[:, None] * 0.1, -1, 1)
            for a in chunk:
                if t >= max_steps or bool(s.done):
                    break
                s = step(s, jnp.asarray(a, jnp.float32))
                t += 1
                succ_any |= bool(s.info["success"])
        assert int(length[i]) == t == max_steps
        assert bool(ok[i]) == succ_any


def test_expert_through_the_evaluator_succeeds_and_random_fails(env):
    pol, init = expert_policy(env)
    ok, length, frames, reached = make_rollout(
        env, pol, init, num_envs=4, execute_steps=1, video_envs=1
    )(jax.random.key(0))
    assert bool(np.all(ok)) and np.all(np.asarray(length) < env.max_steps)
    assert frames.shape[1:] == (1, 2, 16, 16, 3) and frames.dtype == np.uint8
    assert env.task.stage_names == ("reach", "grasp", "lift", "carry", "place")
    assert reached.shape == (4, 5) and bool(np.all(reached))  # the expert goes through every stage
    pol, init = random_policy(8)
    ok, _, _, reached = make_rollout(env, pol, init, num_envs=4, execute_steps=8)(jax.random.key(1))
    assert not bool(np.any(ok)) and not bool(np.any(np.asarray(reached)[:, 2:]))  # nothing lifted
    summary = stages.summarize(env.task.stage_names, reached, ok)
    assert sum(summary["failed_at"].values()) == 4 and "place" not in summary["failed_at"]


def test_stage_summary_names_where_each_failure_stopped():
    names = ("reach", "grasp", "lift", "carry", "place")
    reached = np.array(
        [
            [1, 1, 1, 1, 1],  # a success
            [1, 1, 0, 0, 0],  # grasped, never lifted
            [0, 0, 0, 0, 0],  # never reached
            [0, 1, 1, 0, 0],  # lifted after a grasp the reach test missed: failed at carry
            [1, 1, 0, 0, 0],
        ],
        bool,
    )
    success = np.array([True, False, False, False, False])
    s = stages.summarize(names, reached, success)
    assert s["reached"] == [3, 4, 2, 1, 1]
    assert s["failed_at"] == {"reach": 1, "lift": 2, "carry": 1}
    assert list(s["failed_at"]) == ["reach", "lift", "carry"]  # in stage order
    assert stages.describe(s) == "failed at: reach 1 · lift 2 · carry 1"
    assert stages.describe(stages.summarize(names, reached[:1], success[:1])) == "no failures"
    with pytest.raises(ValueError, match="does not match 4 episodes x 5 stages"):
        stages.summarize(names, reached, success[:4])


def test_expert_chunks_are_the_experts_own_plan(env, reset_obs):
    """Noise-free, the chunk is what the closed-loop expert does over the next K steps; with the
    demonstrations' noise its first action is still the expert's and the rest are corrections of
    perturbations that never happen in the env."""
    states, obs = reset_obs
    k = 3
    c0 = jax.vmap(lambda _: env.expert_init())(jnp.arange(3))

    def closed_loop(s, c):
        def step(x, _):
            s, c = x
            a, c = jax.vmap(env.expert)(s, c)
            return (jax.vmap(env.step)(s, a), c), a

        return jnp.swapaxes(jax.lax.scan(step, (s, c), None, length=k)[1], 0, 1)

    def plans(s, c, rng):
        clean = expert_chunk_policy(env, k)[0](None, obs, s, c, rng)[0]
        noisy = expert_chunk_policy(env, k, 0.5)[0](None, obs, s, c, rng)[0]
        return clean, noisy, closed_loop(s, c)

    clean, noisy, ref = jax.jit(plans)(states, c0, jax.random.key(2))
    assert clean.shape == noisy.shape == (3, k, 4)
    np.testing.assert_array_equal(clean, ref)
    np.testing.assert_array_equal(noisy[:, 0], ref[:, 0])
    assert np.abs(noisy[:, 1:] - ref[:, 1:]).max() > 0.1
    with pytest.raises(ValueError, match="action_noise must be >= 0"):
        expert_chunk_policy(env, k, -1.0)


@pytest.fixture(scope="module")
def tiny():
    """A tiny Evo-Depth (4-dim actions, 6-dim state) with random variables and its prompt builder,
    made once for the module: (model, variables, prompt builder)."""
    import dataclasses

    from evojax.data.prompt import PromptBuilder
    from evojax.models import evo_depth as ed
    from evojax.testing.random_weights import random_variables

    cfg = ed.EvoDepthConfig.tiny()
    cfg = dataclasses.replace(
        cfg, expert=dataclasses.replace(cfg.expert, per_action_dim=4, state_dim=6)
    )
    builder = PromptBuilder.for_model(cfg, 64, num_views=3)
    return ed.EvoDepth(cfg), random_variables(cfg, views=3), builder


def _tiny_policy(env, tiny, **kw):
    """The tiny Evo-Depth as a rollout policy: (policy, init, variables)."""
    model, variables, builder = tiny
    kw.setdefault("norm_stats", None)
    pol, init = evojax_policy(model, env, prompt_builder=builder, num_views=3, num_steps=2, **kw)
    return pol, init, variables


@pytest.fixture(scope="module")
def reset_obs(env):
    """(states, obs) of 3 freshly reset envs (one compile, shared by the policy-call tests)."""
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(4), 3))
    return states, jax.jit(jax.vmap(env.observe))(states)


TINY_LOOP = dict(execute_steps=3, max_steps=6, video_envs=1)  # the model-in-the-loop rollouts


@pytest.fixture(scope="module")
def tiny_rollout(env, tiny):
    """The tiny policy in the loop on one device, one env per simulated device: (policy, init,
    variables, (success, length, frames)), compiled and run once for the module."""
    pol, init, variables = _tiny_policy(env, tiny)
    n = jax.local_device_count()
    out = make_rollout(env, pol, init, num_envs=n, **TINY_LOOP)(jax.random.key(4), variables)
    return pol, init, variables, out


def test_tiny_evojax_policy_in_the_loop(env, tiny_rollout):
    from evojax.models import evo_depth as ed

    with pytest.raises(ValueError, match="per_action_dim >= 4"):
        evojax_policy(
            ed.EvoDepth(ed.EvoDepthConfig.tiny()),
            env,
            prompt_builder=None,
            norm_stats=None,
            num_views=3,
        )
    ok, length, _, _ = tiny_rollout[3]
    assert ok.shape == (jax.local_device_count(),)
    assert np.all(np.asarray(length) == TINY_LOOP["max_steps"])


def test_evojax_policy_binarizes_the_gripper_command(env, tiny, reset_obs):
    """By default the gripper dim (last) leaves the policy as exactly +-1 (>= 0 closes), the other
    dims untouched; binary_gripper=False passes the sampled value through."""
    pol_b, _, variables = _tiny_policy(env, tiny)
    pol_c, _, _ = _tiny_policy(env, tiny, binary_gripper=False)
    states, obs = reset_obs

    @jax.jit
    def both(variables, obs, states, key):  # one compile for the two policies
        return tuple(p(variables, obs, states, (), key)[0] for p in (pol_b, pol_c))

    a_b, a_c = (np.asarray(a) for a in both(variables, obs, states, jax.random.key(5)))
    assert a_b.shape == a_c.shape and a_b.shape[::2] == (3, 4)
    np.testing.assert_array_equal(a_b[..., :3], a_c[..., :3])
    np.testing.assert_array_equal(a_b[..., 3], np.where(a_c[..., 3] >= 0, 1.0, -1.0))
    assert not np.isin(a_c[..., 3], [-1.0, 1.0]).all()  # random weights sample a continuous command


def test_rollout_sharded_over_local_devices_equals_one_device(env, tiny_rollout):
    """The env batch (and the policy's batch) split over the 8 simulated CPU devices (conftest)
    gives the same episodes as the unsharded rollout; the weights stay replicated."""
    from evojax.evaluation.mjx_rollout import env_mesh

    n = jax.local_device_count()
    assert n == 8
    pol, init, variables, one = tiny_rollout
    split = make_rollout(env, pol, init, num_envs=n, shard=True, **TINY_LOOP)(
        jax.random.key(4), variables
    )
    for a, b in zip(one, split):
        np.testing.assert_allclose(
            np.asarray(a), np.asarray(b), atol=2
        )  # frames: uint8, ±1 from fusion
    np.testing.assert_array_equal(np.asarray(one[1]), np.asarray(split[1]))
    assert len(split[0].sharding.device_set) == n
    with pytest.raises(ValueError, match="multiple of the device count"):
        env_mesh(n + 2)
    with pytest.raises(ValueError, match="needs renderer='jax'"):
        make_rollout(env, pol, init, num_envs=n, execute_steps=1, renderer="warp", shard=True)


def test_wilson_interval():
    lo, hi = wilson_interval(8, 10)
    assert 0.49 < lo < 0.5 and 0.94 < hi < 0.95
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_evojax_policy_uses_the_named_embodiments_stats(env, tiny, reset_obs):
    """With several embodiments in norm_stats the policy needs one named; its bounds
    normalize the state."""

    def arm(scale):
        return {
            "observation.state": {"min": [-scale] * 4, "max": [scale] * 4},
            "action": {"min": [-scale] * 4, "max": [scale] * 4},
        }

    stats = {"big": arm(4.0), "unit": arm(1.0)}
    with pytest.raises(ValueError, match=r"2 embodiments \['big', 'unit'\]; pick one"):
        _tiny_policy(env, tiny, norm_stats=stats)
    with pytest.raises(ValueError, match="'nope' not in norm_stats"):
        _tiny_policy(env, tiny, norm_stats=stats, embodiment="nope")
    obs = reset_obs[1]
    big, _, _ = _tiny_policy(env, tiny, norm_stats=stats, embodiment="big")
    unit, _, _ = _tiny_policy(env, tiny, norm_stats=stats, embodiment="unit")
    np.testing.assert_allclose(
        np.asarray(big.model_inputs(obs)["state"])[:, :4],
        np.asarray(obs["state"]) / 4.0,
        rtol=1e-5,
        atol=1e-6,
    )
    np.testing.assert_allclose(
        np.asarray(unit.model_inputs(obs)["state"])[:, :4],
        np.asarray(obs["state"]),
        rtol=1e-5,
        atol=1e-6,
    )


def test_temporal_ensemble_averages_the_chunks_covering_each_step():
    """Query q returns 100·q + index (gripper +1 on even queries, -1 on odd ones); K = 2, H = 4:
    the second query's actions average its own first two with the first chunk's last two."""

    def counting(params, obs, states, q, rng):
        base = 100.0 * q[:, None] + jnp.arange(4.0)[None]  # (B, H)
        grip = jnp.where(q % 2 == 0, 1.0, -1.0)[:, None] * jnp.ones((1, 4))
        return jnp.stack([base, grip], -1), q + 1  # (B, H, 2)

    def run(decay, binary=True):
        pol, init = temporal_ensemble(
            counting,
            lambda b: jnp.zeros((b,), jnp.int32),
            horizon=4,
            execute_steps=2,
            action_dim=2,
            decay=decay,
            binary_gripper=binary,
        )
        c, out = init(1), []
        for _ in range(3):
            a, c = pol(None, {}, None, c, None)
            out.append(np.asarray(a[0]))
        return out

    first, second, third = run(0.0)
    np.testing.assert_allclose(first, [[0, 1], [1, 1]])
    np.testing.assert_allclose(second[:, 0], [51, 52])  # (2 + 100) / 2, (3 + 101) / 2
    np.testing.assert_allclose(third[:, 0], [151, 152])  # chunk 0 covers no step of query 2
    np.testing.assert_array_equal(second[:, 1], [1, 1])  # a tie (+1, -1) binarizes to +1
    old = run(50.0)[1]
    np.testing.assert_allclose(old[:, 0], [2, 3], atol=1e-6)  # decay > 0: the older chunk wins
    assert run(0.0, binary=False)[1][0, 1] == 0.0
    with pytest.raises(ValueError, match="execute_steps"):
        temporal_ensemble(counting, None, horizon=4, execute_steps=5, action_dim=2)
