"""Demonstrations replayed through eval's action path reproduce their successes.

Noise-free scripted-expert demonstrations are written as a LeRobot dataset
(`envs.generate`), read back as training samples (`SampleSource`: normalized state and action
chunks), and their chunks executed K actions at a time through the pieces `make_rollout` runs:
`batched_observe`, the policy's `model_inputs` / `env_actions` (un-normalisation, gripper
binarization) and `execute_chunk` at the env's control rate. Every episode must succeed at the step
its demonstration did, and at every chunk the observation eval builds must equal the training
sample of that step (state, views): a mismatch in normalisation, chunk alignment, frame timing or
gripper convention fails here.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evojax import envs
from evojax.data.dataset_config import load_config
from evojax.data.prompt import PromptBuilder
from evojax.data.samples import SampleSource
from evojax.data.stats import compute_norm_stats
from evojax.envs import generate
from evojax.evaluation.mjx_rollout import Episodes, batched_observe, evojax_policy, execute_chunk
from evojax.models import evo_depth as ed

TASK, SEED, B, K, SIZE = "place_orange_in_box", 5, 2, 8, 8


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    """(privileged-state env, its evojax_policy (a model config only: no weights are used), the
    SampleSource of B noise-free demonstrations)."""
    out = tmp_path_factory.mktemp("replay")
    kept = generate.generate(
        [TASK],
        B,
        out,
        seed=SEED,
        batch=B,
        image_size=SIZE,
        image_storage="parquet",
        privileged_state=True,
        progress=False,
    )
    assert kept[TASK] == (B, B, B)  # the expert solved every env of the first batch
    cfg = load_config(out / "dataset.yaml")
    stats = compute_norm_stats(cfg, progress=False)
    src = SampleSource(cfg, stats, horizon=K, image_size=SIZE)
    env = envs.make(TASK, image_size=SIZE, privileged_state=True)
    mcfg = ed.EvoDepthConfig.tiny()
    mcfg = dataclasses.replace(
        mcfg, expert=dataclasses.replace(mcfg.expert, per_action_dim=24, state_dim=24)
    )
    policy, _ = evojax_policy(
        ed.EvoDepth(mcfg),
        env,
        prompt_builder=PromptBuilder.for_model(mcfg, 64, num_views=3),
        norm_stats=stats,
        num_views=3,
    )
    return env, policy, src


def _demonstrated_envs(env, src):
    """(episode lengths, their first sample index, the B envs reset to the demonstrations' layouts,
    their Episodes): generate's first batch is rollout_expert(fold_in(PRNGKey(seed), 0)), which
    resets split(k0, B) envs, as make_rollout resets from split(its rng)[0]."""
    lengths = [len(e.timestamp) for e in src.episodes]
    starts = np.concatenate([[0], np.cumsum(np.asarray(lengths) + 1)])
    k_reset, _ = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(SEED), 0))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, B))
    return lengths, starts, states, Episodes.begin(env, states, env.max_steps)


def test_demonstrations_replayed_through_eval_reproduce_their_success(replay):
    env, policy, src = replay
    assert env.state_dim == 4 + envs.control.PRIVILEGED_DIMS
    lengths, starts, states, episodes = _demonstrated_envs(env, src)
    observe = jax.jit(batched_observe(env, B))
    inputs = jax.jit(policy.model_inputs)
    to_env = jax.jit(policy.env_actions)
    execute = jax.jit(execute_chunk(env, env.max_steps))
    for c in range(-(-env.max_steps // K)):
        t = c * K
        samples = [src[int(starts[j]) + min(t, lengths[j])] for j in range(B)]
        obs = observe(states)
        got = jax.device_get(inputs(obs))
        for j, s in enumerate(samples):
            if t < lengths[j]:  # the frame and state the demonstration recorded before step t
                np.testing.assert_allclose(got["state"][j], s["state"], atol=1e-5, err_msg=f"t={t}")
                np.testing.assert_allclose(
                    got["images"][j, :2].astype(int), s["images"][:2].astype(int), atol=2
                )
        chunk = jnp.asarray(np.stack([s["actions"] for s in samples]))
        states, episodes = execute(states, episodes, to_env(chunk))
    success, length, reached = jax.device_get((episodes.success, episodes.length, episodes.reached))
    assert success.all(), (success, length)
    np.testing.assert_array_equal(length, lengths)  # each ends at its demonstration's last step
    assert reached.all()  # reach, grasp, lift, carry, place: every stage seen


def test_the_gripper_convention_matters(replay):
    """The same replay with the gripper command inverted fails at the grasp: the check above can
    fail."""
    env, policy, src = replay
    lengths, starts, states, episodes = _demonstrated_envs(env, src)
    execute = jax.jit(execute_chunk(env, env.max_steps))
    to_env = jax.jit(policy.env_actions)
    for c in range(-(-env.max_steps // K)):
        samples = [src.lowdim(int(starts[j]) + min(c * K, lengths[j])) for j in range(B)]
        chunk = np.stack([s["actions"] for s in samples])
        chunk[..., 3] *= -1
        states, episodes = execute(states, episodes, to_env(jnp.asarray(chunk)))
    assert not np.asarray(episodes.success).any()
    assert not np.asarray(episodes.reached)[:, 2:].any()  # never lifted


def test_the_privileged_state_is_the_simulators_truth(replay):
    env, _, _ = replay
    s = jax.jit(env.reset)(jax.random.key(0))
    vec = np.asarray(jax.jit(env.state_vector)(s.data, s.params))
    assert vec.shape == (env.state_dim,) == (9,)
    np.testing.assert_array_equal(vec[4:7], np.asarray(env.obj_pos(s.data, "orange")))
    np.testing.assert_array_equal(vec[7:9], np.asarray(env.fix_pos(s.data, "box"))[:2])
    with pytest.raises(ValueError, match="needs the episode's params"):
        env.state_vector(s.data)
