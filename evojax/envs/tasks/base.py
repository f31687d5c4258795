"""What every task shares: the `Task` base class and the `TASKS` registry (`register`), the
pick-and-place bases `_PickPlace` and `_DropIntoFixture`, the scripted-motion blocks the experts
are built from (`pick_place`, `press`, `_move`), table sites, colours and the variants.

Each task's expert is a phase machine over privileged state (object/fixture poses), pure JAX,
vmappable: `expert(env, state, carry) -> (action (4,), carry)` with carry {'phase', 'count'} ()
int32. The action is always [dx, dy, dz, grip]; for a yaw=True env, `TabletopEnv.expert` inserts
dyaw (holding the yaw at 0).

Variants (evaluation disturbances, the paper's generalization study): 'default', 'table_color'
(unseen table colour), 'table_texture' (an unseen checker-textured table), 'distractors'
(two unseen objects), 'shift' (layout shifted horizontally by 8 cm), 'height'
(the manipulated object raised on a 5 cm platform; for block_on_plate always the red block).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from evojax.envs import stages as st
from evojax.envs.control import ACTION_SCALE
from evojax.envs.scene import HAND_GRASP_DZ, WORKSPACE_HI, WORKSPACE_LO, Fixture, Obj

TABLE_COLOR_VARIANT_RGBA = (0.2, 0.45, 0.55, 1)  # the 'table_color' variant's table (teal)
VARIANTS = ("default", "table_color", "table_texture", "distractors", "shift", "height")
SHIFT = np.array([-0.06, 0.08, 0.0], np.float32)  # numpy: importing starts no JAX backend
PLATFORM_H = 0.05

ORANGE = (1.0, 0.5, 0.05, 1)
WHITE = (0.93, 0.93, 0.9, 1)
BLUE = (0.15, 0.3, 0.85, 1)
RED = (0.85, 0.12, 0.1, 1)
GREEN = (0.15, 0.65, 0.25, 1)
TENNIS = (0.8, 0.95, 0.2, 1)


def _distractors():
    return [
        Obj("distractor_a", "box", (0.02, 0.03, 0.02), (0.55, 0.2, 0.7, 1)),
        Obj("distractor_b", "sphere", (0.022,), (0.2, 0.8, 0.8, 1)),
    ]


DISTRACTOR_X = 0.21  # beyond the task sites (x <= 0.12), one on each side, random y


def _uniform(k, lo, hi):
    return jax.random.uniform(k, (len(lo),), minval=jnp.array(lo), maxval=jnp.array(hi))


def sites(rng, n: int, min_dist: float = 0.13):
    """n table positions (n, 2) in x in [-0.16, 0.12], y in [-0.2, 0.2],
    pairwise >= min_dist (rejection)."""

    def draw(k):
        return jax.random.uniform(
            k, (n, 2), minval=jnp.array([-0.16, -0.2]), maxval=jnp.array([0.12, 0.2])
        )

    def ok(p):
        dd = jnp.linalg.norm(p[:, None] - p[None], axis=-1) + jnp.eye(n) * 10
        return jnp.all(dd >= min_dist)

    def cond(c):
        return ~ok(c[1]) & (c[2] < 64)

    def body(c):
        k, _, i = c
        k, k1 = jax.random.split(k)
        return k, draw(k1), i + 1

    k, k1 = jax.random.split(rng)
    _, p, _ = jax.lax.while_loop(cond, body, (k, draw(k1), 0))
    return p


def _xyz(xy, z):
    return jnp.concatenate([xy, jnp.array([z])])


class Task:
    """Base class. Subclasses set name, instructions, objects/fixtures and implement the hooks."""

    name = ""
    instructions: tuple = ()
    max_steps = 200
    manip = None  # name of the object raised by the 'height' variant

    def base_scene(self) -> tuple[list, list]:
        raise NotImplementedError

    def scene(self, variant: str) -> dict:
        if variant not in VARIANTS:
            raise KeyError(f"unknown variant {variant!r}; have {VARIANTS}")
        objs, fixes = self.base_scene()
        spec = {"objects": list(objs), "fixtures": list(fixes)}
        if variant == "table_color":
            spec["table_rgba"] = TABLE_COLOR_VARIANT_RGBA
        if variant == "table_texture":  # an unseen 5 cm checker, warm and cool squares
            spec["table_checker"] = ((0.78, 0.66, 0.5), (0.42, 0.52, 0.7), 0.05)
        if variant == "distractors":
            spec["objects"] += _distractors()
        if variant == "height":
            spec["fixtures"].append(
                Fixture("platform", "platform", (0.045, 0.045, PLATFORM_H), (0.45, 0.45, 0.45, 1))
            )
        return spec

    def layout(self, env, rng) -> dict:
        """Task-specific: {'obj_pos': {name: (3,)}, 'fix_pos': {name: (3,)}, 'instruction',
        'params'}."""
        raise NotImplementedError

    def sample(self, env, rng) -> dict:
        k1, k2, k3 = jax.random.split(rng, 3)
        k4 = jax.random.fold_in(rng, 7)
        lay = self.layout(env, k1)
        if env.variant == "shift":
            lay["obj_pos"] = {n: p + jnp.asarray(SHIFT) for n, p in lay["obj_pos"].items()}
            lay["fix_pos"] = {n: p + jnp.asarray(SHIFT) for n, p in lay["fix_pos"].items()}
        if env.variant == "height":
            p = lay["obj_pos"][self.manip]
            lay["fix_pos"]["platform"] = p.at[2].set(0.0)
            lay["obj_pos"][self.manip] = p.at[2].add(PLATFORM_H)
        if env.variant == "distractors":
            ya, yb = jax.random.uniform(k4, (2,), minval=0.04, maxval=0.22) * jnp.array([1.0, -1.0])
            lay["obj_pos"]["distractor_a"] = jnp.array([DISTRACTOR_X, ya, 0.02])
            lay["obj_pos"]["distractor_b"] = jnp.array([DISTRACTOR_X, yb, 0.022])
        lay["hand"] = jnp.array([-0.05, 0.0, 0.22]) + _uniform(k2, [-0.03] * 3, [0.03] * 3)
        lay.setdefault("instruction", jax.random.randint(k3, (), 0, len(self.instructions)))
        return lay

    def success(self, env, data, params, latch) -> tuple[jax.Array, jax.Array]:
        """(success () bool, latch (N_LATCH,) bool) — latch holds events seen earlier in the
        episode."""
        raise NotImplementedError

    def expert(self, env, state, carry):
        raise NotImplementedError

    # stages (evojax.envs.stages): names in order, the last one the success predicate
    stage_names: tuple = ("success",)

    def stage_start(self, env, data, params) -> dict:
        """What the stage flags compare against, read at reset (e.g. the object's resting place)."""
        return {}

    def stage_flags(self, env, data, params, start) -> jax.Array:
        """(len(stage_names) - 1,) bool: the stages before success that hold in `data`."""
        return jnp.zeros((len(self.stage_names) - 1,), bool)

    def privileged(self, env, data, params) -> jax.Array:
        """(PRIVILEGED_DIMS,) = the manipulated object's centre xyz and its goal's xy (the
        privileged state of `TabletopEnv(privileged_state=True)`)."""
        raise NotImplementedError(f"{self.name} has no privileged state")


class _PickPlace(Task):
    """A task whose expert picks one object and places it at a goal: the stages
    reach, grasp, lift, carry, place (evojax.envs.stages)."""

    stage_names = st.PICK_PLACE

    def manip_pos(self, env, data, params) -> jax.Array:
        """(3,) the manipulated object's centre."""
        return env.obj_pos(data, self.manip)

    def goal(self, env, data, params) -> tuple[jax.Array, float]:
        """((2,) goal xy, radius): where `carry` counts the object as over its goal."""
        raise NotImplementedError

    def stage_start(self, env, data, params):
        return {"obj": self.manip_pos(env, data, params)}

    def privileged(self, env, data, params):
        return jnp.concatenate([self.manip_pos(env, data, params), self.goal(env, data, params)[0]])

    def stage_flags(self, env, data, params, start):
        xy, radius = self.goal(env, data, params)
        return st.pick_place_flags(
            env, data, self.manip_pos(env, data, params), start["obj"], xy, radius
        )


# ------------------------------------------------------------------------------------ expert blocks
def _move(env, data, target):
    """xyz action (3,) driving the mocap to target at <= 1 cm per step."""
    t = jnp.clip(target, jnp.asarray(WORKSPACE_LO), jnp.asarray(WORKSPACE_HI))
    return jnp.clip((t - data.mocap_pos[0]) / ACTION_SCALE, -1.0, 1.0)


def pick_place(env, data, carry, obj_p, goal_xy, place_obj_z, lift_z, phase0: int = 0):
    """Pick the object at obj_p (3,) and release it with its centre at (goal_xy, place_obj_z).

    Phases phase0 + 0..7: above, descend, close, lift, carry, lower, open, retreat. Returns
    (xyz action, gripper, carry); a dropped object sends the machine back to `phase0`.
    """
    hand = env.hand_pos(data)
    ph = carry["phase"] - phase0
    cnt = carry["count"]
    grasp = obj_p + jnp.array([0.0, 0.0, HAND_GRASP_DZ])
    above = grasp + jnp.array([0.0, 0.0, 0.09])  # fingertips clear the object while travelling
    lift = jnp.concatenate([data.mocap_pos[0, :2], jnp.array([lift_z])])
    over = _xyz(goal_xy, lift_z)
    place = _xyz(goal_xy, place_obj_z + HAND_GRASP_DZ)
    targets = jnp.stack([above, grasp, grasp, lift, over, place, place, over])
    grips = jnp.array([-1.0, -1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
    tgt = targets[jnp.clip(ph, 0, 7)]
    err = hand - tgt
    exy, ez = jnp.linalg.norm(err[:2]), jnp.abs(err[2])
    adv = jnp.select(
        [ph == 0, ph == 1, ph == 2, ph == 3, ph == 4, ph == 5, ph == 6],
        [
            (exy < 0.008) & (ez < 0.02),
            (exy < 0.006) & (ez < 0.006),
            cnt >= 10,
            hand[2] > lift_z - 0.015,
            exy < 0.008,
            ez < 0.006,
            cnt >= 8,
        ],
        False,
    )
    held = jnp.linalg.norm(obj_p - (hand - jnp.array([0.0, 0.0, HAND_GRASP_DZ]))) < 0.03
    dropped = (ph >= 3) & (ph <= 5) & ~held
    new_ph = jnp.where(dropped, 0, jnp.where(adv, jnp.minimum(ph + 1, 7), ph))
    new_cnt = jnp.where(new_ph != ph, 0, cnt + 1)
    return (
        _move(env, data, tgt),
        grips[jnp.clip(ph, 0, 7)],
        {"phase": new_ph + phase0, "count": new_cnt},
    )


FINGERTIP_DZ = 0.072  # hand origin to fingertip
BUTTON_TOP_DZ = 0.04  # a button fixture's base to its cap's top


def press(env, data, carry, top_p, depth, phase0: int = 0, pressed=None):
    """Press down on the point top_p (3,) by `depth` with closed fingers, then retreat.
    Phases phase0+0..2."""
    hand = env.hand_pos(data)
    ph = carry["phase"] - phase0
    tip = FINGERTIP_DZ
    above = top_p + jnp.array([0.0, 0.0, tip + 0.06])
    down = top_p + jnp.array([0.0, 0.0, tip - depth])
    targets = jnp.stack([above, down, above])
    tgt = targets[jnp.clip(ph, 0, 2)]
    err = hand - tgt
    exy, ez = jnp.linalg.norm(err[:2]), jnp.abs(err[2])
    done_press = pressed if pressed is not None else ez < 0.004
    adv = jnp.select([ph == 0, ph == 1], [(exy < 0.006) & (ez < 0.01), done_press], False)
    new_ph = jnp.where(adv, jnp.minimum(ph + 1, 2), ph)
    new_cnt = jnp.where(new_ph != ph, 0, carry["count"] + 1)
    return _move(env, data, tgt), jnp.array(1.0), {"phase": new_ph + phase0, "count": new_cnt}


def _released(env, data):
    return env.gripper_opening(data) > 0.6


def _over_button(env, data, name: str = "button") -> jax.Array:
    """() bool: the fingertips are within 2 cm (xy) of the button's axis and 4 cm above its top."""
    b = env.fix_pos(data, name)
    tip = env.hand_pos(data)[2] - FINGERTIP_DZ
    top = b[2] + BUTTON_TOP_DZ
    return (jnp.linalg.norm(env.hand_pos(data)[:2] - b[:2]) < 0.02) & (tip < top + 0.04)


# --------------------------------------------------------------------------------------- task bases
class _DropIntoFixture(_PickPlace):
    """A ball-like object (`manip`, radius R) and an open receptacle (`fixture`, rim height RIM) on
    two random sites; the expert lifts the object over the rim and lets go above the receptacle's
    centre."""

    fixture = ""
    R = RIM = 0.0

    def layout(self, env, rng):
        p = sites(rng, 2, 0.17)
        return {
            "obj_pos": {self.manip: _xyz(p[0], self.R)},
            "fix_pos": {self.fixture: _xyz(p[1], 0.0)},
        }

    goal_radius = 0.0

    def goal(self, env, data, params):
        return env.fix_pos(data, self.fixture)[:2], self.goal_radius

    def expert(self, env, state, carry):
        d = state.data
        b = env.fix_pos(d, self.fixture)
        xyz, g, carry = pick_place(
            env,
            d,
            carry,
            env.obj_pos(d, self.manip),
            b[:2],
            b[2] + self.RIM + self.R + 0.01,
            b[2] + self.RIM + 0.13,
        )
        return jnp.concatenate([xyz, g[None]]), carry


TASKS: dict[str, type[Task]] = {}  # name -> Task subclass, in registration (import) order


def register(cls: type[Task]) -> type[Task]:
    """Class decorator: adds the task `cls` to TASKS under `cls.name`."""
    if cls.name in TASKS:
        raise ValueError(f"task {cls.name!r} is registered twice")
    TASKS[cls.name] = cls
    return cls
