"""Batched rollout evaluation on the MJX task suite, everything on device in one jitted `lax.scan`.

Every `execute_steps` env steps the policy sees the rendered views and state of all B envs and
returns an action chunk; the first K actions run through the physics. Envs whose episode has ended
(success or time limit) are frozen by masking (not reset),
so each env plays exactly one episode per call.

A policy is `policy(params, obs, env_states, carry, rng) -> (actions (B, K, A), carry)` with
obs = {'images': (B, V, H, W, 3) uint8, 'state': (B, S), 'instruction': (B,) int32},
A = env.action_dim and S = env.state_dim (4, or 5 for a yaw=True env; wider actions are cut to the
first A); `params` is an argument of the compiled rollout (not a constant in it), so new weights
reuse the same executable.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from evojax.data.normalize import ACTION, STATE, normalize, select_embodiment, unnormalize
from evojax.envs import stages
from evojax.envs.warp_render import warp_renderer
from evojax.models import evo_depth as ed

Policy = Callable[[Any, dict, Any, Any, jax.Array], tuple[jax.Array, Any]]


class Rollout(NamedTuple):
    """What one rollout call returns: success (B,) bool, length (B,) int32, frames (chunks,
    video_envs, V, H, W, 3) uint8 or None, reached (B, S) bool (the task's stages,
    `env.task.stage_names`, reached in each episode)."""

    success: jax.Array
    length: jax.Array
    frames: jax.Array | None
    reached: jax.Array


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def batched_observe(
    env, num_envs: int, render_chunk: int = 64, renderer: str = "jax"
) -> Callable[[Any], dict]:
    """-> fn(states (B,)) -> obs of B envs, rendered `render_chunk` envs at a time
    (bounds ray-cast memory).

    renderer 'jax' (the pure-JAX ray caster) or 'warp' (MJX's Warp renderer, all B envs at once;
    needs warp-lang, see evojax.envs.warp_render). What the rollout calls once per chunk; not jitted
    (jit it to time rendering alone)."""
    if renderer == "warp":
        return warp_renderer(env, num_envs).observe
    if renderer != "jax":
        raise ValueError(f"renderer must be 'jax' or 'warp', got {renderer!r}")
    bs = max(1, min(render_chunk, num_envs))
    return lambda states: jax.lax.map(env.observe, states, batch_size=bs)


@struct.dataclass
class Episodes:
    """Progress of B episodes: done (B,) bool, success (B,) bool, length (B,) int32 (the step at
    which each ended; max_steps while running), reached (B, S) bool (the task's stages reached so
    far, `evojax.envs.stages`), start (what the stage flags compare against, read at reset)."""

    done: jax.Array
    success: jax.Array
    length: jax.Array
    reached: jax.Array
    start: Any

    @classmethod
    def begin(cls, env, states, max_steps: int) -> Episodes:
        """The progress of B freshly reset envs `states`."""
        b = states.t.shape[0]
        task = env.task
        start = jax.vmap(lambda d, p: task.stage_start(env, d, p))(states.data, states.params)
        return cls(
            done=jnp.zeros((b,), bool),
            success=jnp.zeros((b,), bool),
            length=jnp.full((b,), max_steps, jnp.int32),
            reached=jnp.zeros((b, len(task.stage_names)), bool),
            start=start,
        )


def execute_chunk(env, max_steps: int) -> Callable:
    """-> fn(states, episodes: Episodes, actions (B, K, >=A)) -> (states, episodes): K env steps of
    B envs, each taking the first A = env.action_dim action dims.

    Envs already done are frozen (their state is kept); `success` and the stages `reached`
    accumulate, `length` records the step at which an episode ends (success, `env.done` or
    `max_steps`). What the rollout runs after each policy call; not jitted (jit it to time physics
    alone)."""
    flags = jax.vmap(lambda d, p, st, ok: stages.episode_flags(env, d, p, st, ok))

    def one(c, a):
        states, ep = c
        new = jax.vmap(env.step)(states, a[:, : env.action_dim])
        live = ~ep.done
        states = jax.tree.map(
            lambda n, o: jnp.where(live.reshape(live.shape + (1,) * (n.ndim - 1)), n, o),
            new,
            states,
        )
        now = flags(new.data, new.params, ep.start, new.info["success"])
        fin = live & (new.done | (new.t >= max_steps))
        ep = ep.replace(
            done=ep.done | fin,
            success=ep.success | (live & new.info["success"]),
            length=jnp.where(fin, new.t, ep.length),
            reached=ep.reached | (live[:, None] & now),
        )
        return (states, ep), None

    def run(states, episodes, actions):
        return jax.lax.scan(one, (states, episodes), jnp.swapaxes(actions, 0, 1))[0]

    return run


def env_mesh(num_envs: int, devices=None) -> Mesh | None:
    """A 1-D mesh ('envs',) over `devices` (default: this process's local devices), or None with one
    device; B must divide evenly."""
    devices = list(jax.local_devices() if devices is None else devices)
    if len(devices) == 1:
        return None
    if num_envs % len(devices):
        raise ValueError(
            f"sharding {num_envs} envs over {len(devices)} local devices: the number of envs "
            f"must be a multiple of the device count"
        )
    return Mesh(np.array(devices), ("envs",))


def _split_envs(mesh, b: int, tree):
    """Constrain every leaf whose leading axis is the env batch to be split over the mesh."""
    if mesh is None:
        return tree
    split, repl = NamedSharding(mesh, PartitionSpec("envs")), NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(
        lambda x: jax.lax.with_sharding_constraint(
            x, split if (x.ndim and x.shape[0] == b) else repl
        ),
        tree,
    )


def make_rollout(
    env,
    policy: Policy,
    init_carry: Callable[[int], Any],
    *,
    num_envs: int,
    execute_steps: int,
    max_steps: int | None = None,
    video_envs: int = 0,
    render_chunk: int = 64,
    renderer: str = "jax",
    shard: bool = False,
    devices=None,
):
    """-> jitted fn(rng, params=None) -> Rollout (success, length, frames or None, stages
    reached). One episode per env. renderer: 'jax' or 'warp' (see `batched_observe`). shard: split
    the B envs (and so the policy's batch) over `devices` (default: all local devices; B must divide
    evenly; `env_mesh`); the weights are replicated. With the devices of several processes
    (`jax.devices()`) every process calls fn together with the same rng and params as global arrays
    replicated on `env_mesh(num_envs, devices)` (evojax.distributed.replicate), and the outputs are
    global arrays (evojax.distributed.fetch)."""
    max_steps = max_steps or env.max_steps
    mesh = env_mesh(num_envs, devices) if shard else None
    if mesh is not None and renderer == "warp":
        raise ValueError(
            "shard=True needs renderer='jax' (Warp renders all envs in one call on one device)"
        )
    k_exec = int(execute_steps)
    if k_exec < 1:
        raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")
    n_chunks = -(-max_steps // k_exec)
    b = num_envs
    observe = batched_observe(env, b, render_chunk, renderer)
    execute = execute_chunk(env, max_steps)

    @jax.jit
    def run(rng, params=None):
        k_reset, k_loop = jax.random.split(rng)
        states = jax.vmap(env.reset)(jax.random.split(k_reset, b))
        episodes = Episodes.begin(env, states, max_steps)
        carry = init_carry(b)

        def chunk(c, key):
            states, carry, episodes = _split_envs(mesh, b, c)
            obs = observe(states)
            actions, carry = policy(params, obs, states, carry, key)
            if (
                actions.ndim != 3
                or actions.shape[0] != b
                or actions.shape[1] < k_exec
                or actions.shape[2] < env.action_dim
            ):
                raise ValueError(
                    f"policy returned actions {actions.shape}; need (B={b}, >= {k_exec}, "
                    f">= {env.action_dim})"
                )
            states, episodes = execute(states, episodes, actions[:, :k_exec])
            frames = obs["images"][:video_envs] if video_envs else None
            return (states, carry, episodes), frames

        (_, _, ep), frames = jax.lax.scan(
            chunk, (states, carry, episodes), jax.random.split(k_loop, n_chunks)
        )
        return Rollout(ep.success, ep.length, frames, ep.reached)

    return run


def expert_policy(env) -> tuple[Policy, Callable[[int], Any]]:
    """The task's scripted expert as a 1-step-chunk policy (it is closed-loop on the true state)."""

    def policy(params, obs, states, carry, rng):
        a, carry = jax.vmap(env.expert)(states, carry)
        return a[:, None, :], carry

    return policy, lambda b: jax.vmap(lambda _: env.expert_init())(jnp.arange(b))


def expert_chunk_policy(
    env, horizon: int, action_noise: float = 0.0
) -> tuple[Policy, Callable[[int], Any]]:
    """The scripted expert as an open-loop chunk policy: a sample of what the demonstrations teach.

    At each policy call, every env's simulation is copied and the expert runs `horizon` steps ahead
    in the copy, its executed motion perturbed by N(0, action_noise^2) as `envs.generate
    --action-noise` perturbs it; the chunk is the expert's own (recorded) actions. With the
    demonstrations' noise, such a chunk is a sample of the training targets for the current
    observation: the rollout then shows what a model that fits its data perfectly achieves when its
    chunks run open loop (the K = execute_steps first actions). action_noise 0: the expert's
    noise-free plan. The expert's phase carries over from the copy."""
    horizon = int(horizon)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if not action_noise >= 0.0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    motion = jnp.arange(env.action_dim) < env.action_dim - 1

    def plan(state, carry, key):
        def step(c, k):
            s, ec = c
            a, ec = env.expert(s, ec)
            noise = jnp.where(motion, action_noise, 0.0) * jax.random.normal(k, a.shape)
            return (env.step(s, a + noise), ec), a

        (_, carry), actions = jax.lax.scan(step, (state, carry), jax.random.split(key, horizon))
        return actions, carry

    def policy(params, obs, states, carry, rng):
        b = states.t.shape[0]
        return jax.vmap(plan)(states, carry, jax.random.split(rng, b))

    return policy, lambda b: jax.vmap(lambda _: env.expert_init())(jnp.arange(b))


def temporal_ensemble(
    policy: Policy,
    init_carry: Callable[[int], Any],
    *,
    horizon: int,
    execute_steps: int,
    action_dim: int,
    decay: float = 0.0,
    binary_gripper: bool = True,
) -> tuple[Policy, Callable[[int], Any]]:
    """Temporal ensembling of overlapping chunks (ACT, Zhao et al. 2023) around a chunk policy.

    The policy is queried every K = execute_steps env steps for a chunk of `horizon` actions; the
    action executed at a step is the weighted mean of every chunk so far that covers it: the chunk
    of age e (in queries, 0 = this one) covers offset j of the next K steps at its index e·K + j
    (< horizon), weighted exp(decay · e) (decay > 0 favours older chunks, as ACT's exp(-m·i) with
    i = 0 the oldest; 0 averages them equally). The gripper (the last of `action_dim` dims) is
    re-binarized to ±1 by the sign of its mean when binary_gripper (a majority vote of the chunks).
    -> (policy returning (B, K, action_dim), init_carry)."""
    k, h = int(execute_steps), int(horizon)
    if not 1 <= k <= h:
        raise ValueError(f"temporal_ensemble: need 1 <= execute_steps ({k}) <= horizon ({h})")
    n = -(-h // k)  # chunks that can cover a step
    age = jnp.arange(n)
    index = age[:, None] * k + jnp.arange(k)[None, :]  # (n, K) index into each chunk
    covers = index < h
    weight = jnp.exp(decay * age.astype(jnp.float32))

    def init(b):
        return (
            init_carry(b),
            jnp.zeros((b, n, h, action_dim), jnp.float32),
            jnp.zeros((b,), jnp.int32),
        )

    def ensembled(params, obs, states, carry, rng):
        inner, buf, seen = carry
        chunk, inner = policy(params, obs, states, inner, rng)
        if chunk.shape[1] < h:
            raise ValueError(
                f"temporal_ensemble: the policy returned {chunk.shape[1]} < {h} actions"
            )
        chunk = chunk[:, :h, :action_dim].astype(jnp.float32)
        buf = jnp.concatenate([chunk[:, None], buf[:, :-1]], axis=1)
        seen = jnp.minimum(seen + 1, n)
        live = covers[None] & (age[None, :, None] < seen[:, None, None])  # (B, n, K)
        w = jnp.where(live, weight[None, :, None], 0.0)
        # (B, n, K, A): chunk e's action for offset j
        picked = jnp.take_along_axis(
            buf,
            jnp.broadcast_to(jnp.minimum(index, h - 1)[None, :, :, None], live.shape + (1,)),
            axis=2,
        )
        a = jnp.sum(w[..., None] * picked, axis=1) / jnp.sum(w, axis=1)[..., None]
        if binary_gripper:
            a = a.at[..., -1].set(jnp.where(a[..., -1] >= 0, 1.0, -1.0))
        return a, (inner, buf, seen)

    return ensembled, init


def random_policy(horizon: int = 1, action_dim: int = 4) -> tuple[Policy, Callable[[int], Any]]:
    """Uniform actions in [-1, 1]^action_dim (pass env.action_dim: 5 for a yaw=True env)."""

    def policy(params, obs, states, carry, rng):
        b = obs["state"].shape[0]
        return jax.random.uniform(rng, (b, horizon, action_dim), minval=-1.0, maxval=1.0), carry

    return policy, lambda b: ()


def evojax_policy(
    model,
    env,
    *,
    prompt_builder,
    norm_stats: dict | None,
    num_views: int,
    num_steps: int | None = None,
    binary_gripper: bool = True,
    embodiment: str | None = None,
) -> tuple[Policy, Callable[[int], Any]]:
    """The Evo-Depth policy (its variables come as the rollout's `params`) on env observations:
    views padded to `num_views` (black, masked), the
    instruction's prompt (tokenized once per paraphrase), state/action (un)normalized with the
    checkpoint's stats (min/max of one embodiment) and zero-padded to the model's dims; the env
    takes the first env.action_dim action dims and gives env.state_dim state dims
    (4, or 5 with yaw).

    binary_gripper: the gripper command (the last action dim) becomes +1 (close) where it is >= 0,
    else -1 (open), as the scripted experts command it (LIBERO's clients binarize the same way);
    off, the sampled value goes through as is. embodiment: the norm_stats key (None: the only one).
    `policy.model_inputs(obs)` is the model's observation dict, `policy.env_actions(chunk)` the
    env actions of a normalized chunk: the two ends of the policy, shared with tests that replay
    demonstrations through them."""
    cfg = model.cfg
    e = cfg.expert
    ds, da = env.state_dim, env.action_dim
    if e.state_dim < ds or e.per_action_dim < da:
        raise ValueError(
            f"the MJX suite needs state_dim >= {ds} and per_action_dim >= {da}; the model has "
            f"{e.state_dim} and {e.per_action_dim}"
        )
    n_cams = len(env.cameras)
    if n_cams > num_views:
        raise ValueError(f"env renders {n_cams} views, the model takes {num_views}")
    # padded views: black, masked, their image tokens hidden
    view_mask = np.arange(num_views) < n_cams
    enc = prompt_builder.encode(
        list(env.instructions), np.tile(view_mask, (len(env.instructions), 1))
    )
    ids_table, attn_table = jnp.asarray(enc["input_ids"]), jnp.asarray(enc["attention_mask"])
    if norm_stats:  # min/max, as the reference server uses them
        _, arm = select_embodiment(norm_stats, embodiment)
        s_stats, a_stats = arm[STATE], arm[ACTION]
        ns, na = (np.size(st["min"]) for st in (s_stats, a_stats))
        if ns < ds or na < da:
            raise ValueError(
                f"the checkpoint's norm stats cover state {ns} / action {na} "
                f"dims; this env needs {ds} / {da} (a yaw env needs a yaw-trained checkpoint)"
            )
    else:  # identity bounds
        s_stats, a_stats = (
            {"min": -np.ones(n, np.float32), "max": np.ones(n, np.float32)} for n in (ds, da)
        )

    def model_inputs(obs):
        """Env observations (B envs) -> the model's observation dict,
        as the training loader builds it."""
        imgs = obs["images"]
        b, v = imgs.shape[:2]
        if v != n_cams:
            raise ValueError(f"observation has {v} views, the env renders {n_cams}")
        pad = jnp.zeros((b, num_views - v) + imgs.shape[2:], jnp.uint8)
        image_mask = jnp.broadcast_to(jnp.asarray(view_mask), (b, num_views))
        st = normalize(obs["state"], s_stats, "bounds", "state", xp=jnp)
        state = jnp.zeros((b, e.state_dim)).at[:, :ds].set(st)
        action_mask = jnp.zeros((b, e.per_action_dim), bool).at[:, :da].set(True)
        return dict(
            images=jnp.concatenate([imgs, pad], 1),
            image_mask=image_mask,
            input_ids=ids_table[obs["instruction"]],
            attention_mask=attn_table[obs["instruction"]],
            state=state,
            action_mask=action_mask,
        )

    def env_actions(chunk):
        """The model's normalized chunk (B, H, >= A) -> env actions (B, H, A): un-normalized,
        clipped to [-1, 1], the gripper binarized if binary_gripper."""
        a = jnp.clip(unnormalize(chunk[..., :da], a_stats, "bounds", "action", xp=jnp), -1.0, 1.0)
        if binary_gripper:
            a = a.at[..., da - 1].set(jnp.where(a[..., da - 1] >= 0, 1.0, -1.0))
        return a

    def policy(variables, obs, states, carry, rng):
        # (B, H, D)
        chunk = ed.sample_chunk(model, variables, model_inputs(obs), rng, num_steps=num_steps)
        return env_actions(chunk), carry

    policy.model_inputs = model_inputs
    policy.env_actions = env_actions
    return policy, lambda b: ()
