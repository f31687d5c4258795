"""Pure-functional tabletop env on MJX: `reset(rng) -> State`,
`step(state, action) -> State`, `observe(state)`.

Control follows Meta-World: action (4,) in [-1, 1]; `mocap_pos += a[:3] * ACTION_SCALE`
(clipped to the workspace), the hand follows through a weld; a[3] = +1 closes, -1 opens the two
position-actuated fingers.

With `yaw=True` (`envs.make(name, yaw=True)`) the action is (5,) = [dx, dy, dz, dyaw, grip]: the
hand mocap's yaw (rotation about world z) changes by a[3] * YAW_SCALE rad per env step, clipped to
[-YAW_LIMIT, YAW_LIMIT], and the state vector is (5,) = [hand xyz, hand yaw, gripper opening].
`env.action_dim` / `env.state_dim` give 4 or 5.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from evojax.envs import render as rd
from evojax.envs import scene as sc
from evojax.envs import stages
from evojax.envs.control import (
    ACTION_SCALE,
    N_LATCH,
    N_SUBSTEPS,
    PRIVILEGED_DIMS,
    YAW_LIMIT,
    YAW_SCALE,
)
from evojax.envs.randomize import sample_table_rgb

TABLE_KEY = 11  # fold_in of the layout key that draws the table colour (randomize_table)

# jaxlib's CPU LAPACK kernels (0.10.x) split a batched call over XLA's intra-op thread pool once
# batch * cost_per_matrix >= 2e5 FLOP (Cholesky: n^3 / 3) and then block a pool thread until the
# pieces finish. MJX's step has several independent Choleskys (mass matrix, Newton solver,
# implicitfast); when as many of them as the pool has threads run at once, every pool thread waits
# on work queued behind it: a deadlock (all threads idle in futex waits). vmap(step) therefore runs
# the physics in chunks small enough that no LAPACK call takes the parallel path (see
# `lapack_safe_chunk`).
LAPACK_MIN_PARALLEL_WORK = 200_000


def lapack_safe_chunk(nv: int) -> int:
    """Most envs one vmapped MJX call may batch on CPU without jaxlib splitting a LAPACK call over
    threads.

    The largest per-env LAPACK calls of mjx.step are the (nv, nv) Cholesky factorisations
    (n^3 / 3 FLOP in jaxlib's estimate) and the (nv, 1) triangular solves (n^2)."""
    cost = max(nv**3 // 3, nv**2, 1)
    return max(1, (LAPACK_MIN_PARALLEL_WORK - 1) // cost)


def _chunked_vmap(fn: Callable, chunk: int) -> Callable:
    """fn on one env, with a vmap rule that runs at most `chunk` envs per vmapped call on the CPU
    backend.

    B > chunk envs run as ceil(B / chunk) equal chunks (the last env repeated as padding) in a
    lax.map; on other backends, or when B <= chunk, vmap(fn) is plain vmap
    (same program as without the wrapper)."""
    fn = jax.jit(fn)  # traced once: the vmap rule batches its jaxpr instead of tracing fn again
    f = jax.custom_batching.custom_vmap(fn)

    @f.def_vmap
    def rule(axis_size, in_batched, x):
        x = jax.tree.map(
            lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)),
            x,
            in_batched[0],
        )
        n = -(-axis_size // chunk)
        if n <= 1 or jax.default_backend() != "cpu":
            out = jax.vmap(fn)(x)
        else:
            size = -(-axis_size // n)
            pad = n * size - axis_size

            def split(a):
                if pad:
                    a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)])
                return a.reshape((n, size) + a.shape[1:])

            out = jax.lax.map(jax.vmap(fn), jax.tree.map(split, x))
            out = jax.tree.map(lambda a: a.reshape((n * size,) + a.shape[2:])[:axis_size], out)
        return out, jax.tree.map(lambda _: True, out)

    return f


def quat_yaw(q: jax.Array) -> jax.Array:
    """() rotation about world z (rad, in (-pi, pi]) of a unit quaternion (w, x, y, z):
    the heading of its x axis."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """(4,) quaternion (w, x, y, z) of a rotation by `yaw` rad about world z."""
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)])


@struct.dataclass
class State:
    """One environment. data: mjx.Data; params: per-episode task parameters (dict of arrays)."""

    data: Any
    params: dict
    t: jax.Array  # () int32, env steps since reset
    rng: jax.Array
    reward: jax.Array  # () float32, 1 when the success predicate holds
    done: jax.Array  # () bool, success or time limit
    info: dict  # 'success' () bool, 'latch' (N_LATCH,) bool events seen this episode


class TabletopEnv:
    """A task in a scene. `task` (evojax.envs.tasks.Task) provides layout, success and expert.

    yaw: False (default) -> action (4,) = [dx, dy, dz, grip], state (4,) = [hand xyz, opening];
    True -> action (5,) = [dx, dy, dz, dyaw, grip],
    state (5,) = [hand xyz, hand yaw, opening] (see the module doc).
    privileged_state: the state also carries the simulator's truth, PRIVILEGED_DIMS more dims
    (`Task.privileged`: the manipulated object's centre xyz and its goal's xy), for experiments
    that take perception out of the policy's task.
    randomize_table: every episode's table gets its own colour (`randomize.sample_table_rgb`,
    kept in params['table_rgb'] and used by `render`), for demonstrations that teach a policy to
    ignore the table's colour; the other layout draws stay those of the same key without it."""

    def __init__(
        self,
        task,
        variant: str = "default",
        image_size: int = 64,
        cameras=("external_cam", "wrist_cam"),
        shadows: bool = True,
        yaw: bool = False,
        privileged_state: bool = False,
        randomize_table: bool = False,
    ):
        self.task = task
        self.variant = variant
        self.yaw = bool(yaw)
        self.privileged_state = bool(privileged_state)
        self.randomize_table = bool(randomize_table)
        self.action_dim = 5 if self.yaw else 4
        self.state_dim = (5 if self.yaw else 4) + (PRIVILEGED_DIMS if self.privileged_state else 0)
        spec = task.scene(variant)
        self.objects, self.fixtures = spec["objects"], spec["fixtures"]
        if self.randomize_table and spec.get("table_checker") is not None:
            raise ValueError(
                f"randomize_table: variant {variant!r} has a textured table, whose colour is "
                "its texture's; randomize a plain table"
            )
        self.xml = sc.build_xml(
            self.objects,
            self.fixtures,
            table_rgba=spec.get("table_rgba", (0.55, 0.42, 0.30, 1)),
            table_checker=spec.get("table_checker"),
        )
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        # this process's first device: MJX's default, jax.devices()[0], is process 0's in a
        # multi-process group, where other processes cannot read it
        device = jax.local_devices()[0]
        # impl explicit: MJX_GPU_DEFAULT_WARP could switch it
        self.model = mjx.put_model(self.mj_model, device=device, impl="jax")
        m = self.mj_model
        self.max_steps = task.max_steps
        self.instructions = list(task.instructions)
        self.hand_body = m.body("hand").id
        self.hand_qadr = m.joint("hand_jnt").qposadr[0]
        self.finger_qadr = np.array(
            [m.joint("finger_l_jnt").qposadr[0], m.joint("finger_r_jnt").qposadr[0]]
        )
        self.obj_qadr = {o.name: int(m.joint(o.name + "_jnt").qposadr[0]) for o in self.objects}
        self.obj_vadr = {o.name: int(m.joint(o.name + "_jnt").dofadr[0]) for o in self.objects}
        self.obj = {o.name: o for o in self.objects}
        self.fix = {f.name: f for f in self.fixtures}
        self.fix_mocap = {
            f.name: int(m.body_mocapid[m.body(f.name + "_mocap").id]) for f in self.fixtures
        }
        self.button_qadr = {
            f.name: int(m.joint(f.name + "_jnt").qposadr[0])
            for f in self.fixtures
            if f.kind == "button"
        }
        self.button_xy_qadr = {
            f.name: np.array([m.joint(f.name + "_x").qposadr[0], m.joint(f.name + "_y").qposadr[0]])
            for f in self.fixtures
            if f.kind == "button"
        }
        assert m.body_mocapid[m.body("hand_mocap").id] == 0
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        self._data0 = mjx.put_data(m, d, device=device, impl="jax")
        self.physics_chunk = lapack_safe_chunk(m.nv)
        self._physics = _chunked_vmap(
            lambda x: jax.lax.fori_loop(0, N_SUBSTEPS, lambda _, y: mjx.step(self.model, y), x),
            self.physics_chunk,
        )
        self.cameras = tuple(cameras)
        self.cam_ids = np.array([m.camera(c).id for c in self.cameras])
        self.image_size = image_size
        self.renderer = rd.Renderer(m, height=image_size, width=image_size, shadows=shadows)
        self.table_geom = m.geom("table").id

    # ------------------------------------------------------- accessors (work on one env's mjx.Data)
    def obj_pos(self, data, name) -> jax.Array:
        """(3,) object centre."""
        a = self.obj_qadr[name]
        return data.qpos[a : a + 3]

    def obj_quat(self, data, name) -> jax.Array:
        a = self.obj_qadr[name]
        return data.qpos[a + 3 : a + 7]

    def obj_upright(self, data, name) -> jax.Array:
        """() cosine between the object's z axis and world z."""
        w, x, y, z = self.obj_quat(data, name)
        return 1 - 2 * (x * x + y * y)

    def fix_pos(self, data, name) -> jax.Array:
        return data.mocap_pos[self.fix_mocap[name]]

    def hand_pos(self, data) -> jax.Array:
        return data.xpos[self.hand_body]

    def hand_yaw(self, data) -> jax.Array:
        """() the hand body's rotation about world z (rad)."""
        return quat_yaw(data.xquat[self.hand_body])

    def mocap_yaw(self, data) -> jax.Array:
        """() the commanded (hand mocap) yaw (rad), in [-YAW_LIMIT, YAW_LIMIT]."""
        return quat_yaw(data.mocap_quat[0])

    def gripper_opening(self, data) -> jax.Array:
        """() in [0, 1]; 1 fully open."""
        return (data.qpos[self.finger_qadr[0]] + data.qpos[self.finger_qadr[1]]) / (
            2 * sc.FINGER_MAX
        )

    # ----------------------------------------------------------------- API
    def initial_pose(self, rng: jax.Array):
        """Layout of a new episode: (qpos (nq,), mocap_pos (nmocap, 3), layout dict) from
        task.sample.

        The hand starts level with yaw 0 (identity quaternion); `reset` also sets the hand mocap's
        quaternion to identity, so a yaw=True env starts every episode at yaw 0."""
        lay = self.task.sample(self, rng)
        d = self._data0
        qpos = d.qpos
        hand = lay["hand"]
        qpos = qpos.at[self.hand_qadr : self.hand_qadr + 7].set(
            jnp.concatenate([hand, jnp.array([1.0, 0, 0, 0])])
        )
        qpos = qpos.at[self.finger_qadr].set(sc.FINGER_MAX)
        for name, p in lay["obj_pos"].items():
            a = self.obj_qadr[name]
            qpos = qpos.at[a : a + 7].set(jnp.concatenate([p, jnp.array([1.0, 0, 0, 0])]))
        mocap = d.mocap_pos.at[0].set(hand)
        for name, p in lay["fix_pos"].items():
            mocap = mocap.at[self.fix_mocap[name]].set(p)
            if name in self.button_qadr:  # the cap rides on x/y slides: put it over its base
                qpos = qpos.at[self.button_xy_qadr[name]].set(p[:2])
        return qpos, mocap, lay

    def reset_mj(self, rng: jax.Array) -> mujoco.MjData:
        """The layout `reset(rng)` makes, as C MuJoCo data after mj_forward
        (for reference renders, tests)."""
        qpos, mocap, _ = self.initial_pose(jax.random.split(rng)[1])
        d = mujoco.MjData(self.mj_model)
        d.qpos[:], d.mocap_pos[:] = np.asarray(qpos), np.asarray(mocap)
        d.ctrl[:] = sc.FINGER_MAX
        mujoco.mj_forward(self.mj_model, d)
        return d

    def reset(self, rng: jax.Array) -> State:
        """One env. rng: key. Layout from
        task.sample(env, rng) -> dict(obj_pos {name: (3,)}, fix_pos, hand, ...)."""
        rng, k = jax.random.split(rng)
        qpos, mocap, lay = self.initial_pose(k)
        d = self._data0
        d = d.replace(
            qpos=qpos,
            qvel=jnp.zeros_like(d.qvel),
            mocap_pos=mocap,
            mocap_quat=d.mocap_quat.at[0].set(jnp.array([1.0, 0, 0, 0])),  # hand yaw 0 (= _data0's)
            ctrl=jnp.full_like(d.ctrl, sc.FINGER_MAX),
            act=jnp.zeros_like(d.act),
        )
        # positions only (geoms, cameras) for observe/success; mjx.step recomputes the rest. Much
        # cheaper to compile than mjx.forward, which matters because BatchEnv.step contains a reset.
        d = mjx.camlight(self.model, mjx.com_pos(self.model, mjx.kinematics(self.model, d)))
        params = dict(lay.get("params", {}))
        params["instruction"] = jnp.asarray(lay["instruction"], jnp.int32)
        if self.randomize_table:
            params["table_rgb"] = sample_table_rgb(jax.random.fold_in(k, TABLE_KEY))
        succ, latch = self.task.success(self, d, params, jnp.zeros((N_LATCH,), bool))
        return State(
            data=d,
            params=params,
            t=jnp.zeros((), jnp.int32),
            rng=rng,
            reward=succ.astype(jnp.float32),
            done=jnp.zeros((), bool),
            info={"success": succ, "latch": latch},
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One env, action (env.action_dim,): [dx, dy, dz, grip],
        or [dx, dy, dz, dyaw, grip] if yaw."""
        a = jnp.clip(action, -1.0, 1.0)
        d = state.data
        target = jnp.clip(d.mocap_pos[0] + a[:3] * ACTION_SCALE, sc.WORKSPACE_LO, sc.WORKSPACE_HI)
        grip = sc.FINGER_MAX * (1.0 - a[self.action_dim - 1]) / 2.0
        if self.yaw:
            yaw = jnp.clip(self.mocap_yaw(d) + a[3] * YAW_SCALE, -YAW_LIMIT, YAW_LIMIT)
            d = d.replace(mocap_quat=d.mocap_quat.at[0].set(yaw_quat(yaw)))
        d = d.replace(mocap_pos=d.mocap_pos.at[0].set(target), ctrl=jnp.full_like(d.ctrl, grip))
        # N_SUBSTEPS mjx.step; vmapped in LAPACK-safe chunks on CPU (lapack_safe_chunk)
        d = self._physics(d)
        succ, latch = self.task.success(self, d, state.params, state.info["latch"])
        t = state.t + 1
        return state.replace(
            data=d,
            t=t,
            reward=succ.astype(jnp.float32),
            done=succ | (t >= self.max_steps),
            info={"success": succ, "latch": latch},
        )

    def state_vector(self, data, params=None) -> jax.Array:
        """(env.state_dim,): hand xyz + gripper opening, or hand xyz + hand yaw + gripper opening
        if yaw; then, with privileged_state, `Task.privileged` (params: the episode's task
        parameters, needed for it)."""
        parts = [self.hand_pos(data)]
        if self.yaw:
            parts.append(self.hand_yaw(data)[None])
        parts.append(self.gripper_opening(data)[None])
        if self.privileged_state:
            if params is None:
                raise ValueError("privileged_state: state_vector needs the episode's params")
            parts.append(self.task.privileged(self, data, params))
        return jnp.concatenate(parts)

    def geom_rgb(self, params: dict | None):
        """(ngeom, 3) geom colours of an episode: the model's, with its table's colour when the
        params hold one ('table_rgb', randomize_table); None when the model's are unchanged."""
        if params is None or "table_rgb" not in params:
            return None
        return self.renderer.rgb.at[self.table_geom].set(params["table_rgb"])

    def render(self, data, segmentation: bool = False, params: dict | None = None):
        """(V, H, W, 3) uint8 for one env (and (V, H, W) int32 geom ids if segmentation); params:
        the episode's (its table colour under randomize_table)."""
        return self.renderer.render_cameras(
            data, self.cam_ids, segmentation=segmentation, rgb=self.geom_rgb(params)
        )

    def observe(self, state: State) -> dict:
        """{'images': (V, H, W, 3) uint8, 'state': (state_dim,), 'instruction': () int32 index into
        self.instructions}."""
        return {
            "images": self.render(state.data, params=state.params),
            "state": self.state_vector(state.data, state.params),
            "instruction": state.params["instruction"],
        }

    def instruction_text(self, idx) -> str:
        return self.instructions[int(idx)]

    def expert(self, state: State, carry: dict) -> tuple[jax.Array, dict]:
        """Scripted expert for one env: (action (action_dim,), carry). The task experts give (4,)
        actions; with yaw the inserted dyaw steers the commanded yaw back to 0
        (it stays 0 from the reset)."""
        a, carry = self.task.expert(self, state, carry)
        if self.yaw:
            dyaw = jnp.clip((0.0 - self.mocap_yaw(state.data)) / YAW_SCALE, -1.0, 1.0)
            a = jnp.concatenate([a[:3], dyaw[None].astype(a.dtype), a[3:]])
        return a, carry

    def expert_init(self) -> dict:
        return {"phase": jnp.zeros((), jnp.int32), "count": jnp.zeros((), jnp.int32)}


@struct.dataclass
class BatchState:
    """B envs plus running episode statistics (all leaves lead with B)."""

    env: State
    ep_return: jax.Array  # (B,)
    ep_length: jax.Array  # (B,) int32
    last_success: jax.Array  # (B,) bool, success of the most recent finished episode
    last_return: jax.Array
    last_length: jax.Array
    episodes: jax.Array  # (B,) int32 finished episodes


class BatchEnv:
    """vmapped env with auto-reset on done and episode statistics. All methods are jitted."""

    def __init__(self, env: TabletopEnv, render_chunk: int = 64):
        """render_chunk: envs rendered at once by `observe`
        (lax.map over chunks bounds ray-cast memory)."""
        self.env = env
        self.reset = jax.jit(self._reset, static_argnums=1)
        self.step = jax.jit(self._step)
        self.observe = jax.jit(lambda s: jax.lax.map(env.observe, s, batch_size=render_chunk))
        self.expert = jax.jit(jax.vmap(env.expert))

    def _reset(self, rng, batch_size: int) -> BatchState:
        s = jax.vmap(self.env.reset)(jax.random.split(rng, batch_size))
        z = jnp.zeros((batch_size,))
        zi = jnp.zeros((batch_size,), jnp.int32)
        return BatchState(
            env=s,
            ep_return=z,
            ep_length=zi,
            last_success=jnp.zeros((batch_size,), bool),
            last_return=z,
            last_length=zi,
            episodes=zi,
        )

    def _step(self, bs: BatchState, action: jax.Array) -> BatchState:
        """action (B, env.action_dim).
        Envs that finish are reset (new layout from their own rng) in the same call."""
        s = jax.vmap(self.env.step)(bs.env, action)
        ret = bs.ep_return + s.reward
        length = bs.ep_length + 1
        keys = jax.vmap(lambda k: jax.random.split(k)[0])(s.rng)
        fresh = jax.vmap(self.env.reset)(keys)
        done = s.done

        def sel(a, b):
            return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

        new = jax.tree.map(sel, fresh, s)
        new = new.replace(done=done, info={**new.info, "success": s.info["success"]})
        return BatchState(
            env=new,
            ep_return=jnp.where(done, 0.0, ret),
            ep_length=jnp.where(done, 0, length),
            last_success=jnp.where(done, s.info["success"], bs.last_success),
            last_return=jnp.where(done, ret, bs.last_return),
            last_length=jnp.where(done, length, bs.last_length),
            episodes=bs.episodes + done.astype(jnp.int32),
        )


def rollout_expert(
    env: TabletopEnv,
    rng: jax.Array,
    batch_size: int,
    steps: int | None = None,
    policy: Callable | None = None,
    record: bool = False,
    random_mask=None,
    action_noise: float = 0.0,
):
    """Run B episodes (no auto-reset) of the expert (or `policy(state, carry, key) -> (a, carry)`).

    random_mask (B,) bool: those envs take uniform random actions in [-1, 1]^action_dim instead
    (same compiled fn).
    action_noise: std of Gaussian noise added to the executed motion dims (all but the gripper)
    while the trajectory records the expert's own action -- noise injection (DART, Laskey et al.
    2017): the closed-loop expert corrects the perturbation, so the demonstrations show recoveries
    from near-miss states.
    Returns (final State batch, success_any (B,) bool, first success step (B,), trajectory or
    None), where the trajectory holds 'state' (T, B, env.state_dim), 'action' (T, B,
    env.action_dim), 'stage' (T, B) int32 (`stages.current_stage` of the task's stage flags, success
    last, ORed over the episode up to and including each recorded state: an index into
    `env.task.stage_names`), 'success' (T, B) and the 'data' leaves needed for rendering.
    """
    steps = steps or env.max_steps
    if not action_noise >= 0.0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    fn = _rollout_fn(env, batch_size, steps, policy, record)
    mask = jnp.zeros((batch_size,), bool) if random_mask is None else jnp.asarray(random_mask, bool)
    return fn(rng, mask, jnp.float32(action_noise))


@functools.lru_cache(maxsize=32)
def _rollout_fn(env, batch_size, steps, policy, record):
    pol = policy or (lambda s, c, k: env.expert(s, c))

    @jax.jit
    def run(rng, random_mask, noise_std):
        k0, k1 = jax.random.split(rng)
        s = jax.vmap(env.reset)(jax.random.split(k0, batch_size))
        c = jax.vmap(lambda _: env.expert_init())(jnp.arange(batch_size))
        task = env.task
        start = jax.vmap(lambda d, p: task.stage_start(env, d, p))(s.data, s.params)
        flags = jax.vmap(lambda d, p, st, ok: stages.episode_flags(env, d, p, st, ok))

        def body(carry, k):
            s, c, ok, first, reached = carry
            ka, kr, kn = jax.random.split(k, 3)
            a, c = jax.vmap(pol)(s, c, jax.random.split(ka, batch_size))
            a = jnp.where(
                random_mask[:, None], jax.random.uniform(kr, a.shape, minval=-1.0, maxval=1.0), a
            )
            motion = jnp.arange(a.shape[-1]) < a.shape[-1] - 1
            executed = a + jnp.where(
                motion & ~random_mask[:, None], noise_std, 0.0
            ) * jax.random.normal(kn, a.shape)
            out = None
            if record:
                reached = reached | flags(s.data, s.params, start, s.info["success"])
                out = {
                    "state": jax.vmap(env.state_vector)(s.data, s.params),
                    "action": a,
                    "stage": stages.current_stage(reached),
                    "geom_xpos": s.data.geom_xpos,
                    "geom_xmat": s.data.geom_xmat,
                    "cam_xpos": s.data.cam_xpos,
                    "cam_xmat": s.data.cam_xmat,
                    "success": s.info["success"],
                }
            s = jax.vmap(env.step)(s, executed)
            newly = s.info["success"] & ~ok
            first = jnp.where(newly, s.t, first)
            return (s, c, ok | s.info["success"], first, reached), out

        init = (
            s,
            c,
            jnp.zeros((batch_size,), bool),
            jnp.full((batch_size,), -1, jnp.int32),
            jnp.zeros((batch_size, len(task.stage_names)), bool),
        )
        (s, c, ok, first, _), traj = jax.lax.scan(body, init, jax.random.split(k1, steps))
        return s, ok, first, traj

    return run
