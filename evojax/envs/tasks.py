"""Tasks: scene, randomised layout, instruction paraphrases,
JAX success predicate and a scripted expert.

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

from evojax.envs import stages as st
from evojax.envs.control import ACTION_SCALE
from evojax.envs.scene import HAND_GRASP_DZ, WORKSPACE_HI, WORKSPACE_LO, Fixture, Obj

TABLE_COLOR_VARIANT_RGBA = (0.2, 0.45, 0.55, 1)  # the 'table_color' variant's table (teal)
VARIANTS = ("default", "table_color", "table_texture", "distractors", "shift", "height")
SHIFT = jnp.array([-0.06, 0.08, 0.0])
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
            lay["obj_pos"] = {n: p + SHIFT for n, p in lay["obj_pos"].items()}
            lay["fix_pos"] = {n: p + SHIFT for n, p in lay["fix_pos"].items()}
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


# -------------------------------------------------------------------------------------------- tasks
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


class PlaceOrangeInBox(_DropIntoFixture):
    name = "place_orange_in_box"
    instructions = (
        "place the orange in the white box",
        "put the orange into the white box",
        "pick up the orange and drop it in the white box",
    )
    manip, fixture = "orange", "box"
    R, HX, H = 0.03, 0.07, 0.05
    RIM = H
    goal_radius = HX - 0.006

    def base_scene(self):
        return [Obj("orange", "sphere", (self.R,), ORANGE, 0.05)], [
            Fixture("box", "open_box", (self.HX, self.HX, self.H), WHITE)
        ]

    @classmethod
    def in_box(cls, env, data) -> jax.Array:
        """() bool: the orange inside the box walls, resting on its floor."""
        o, b = env.obj_pos(data, "orange"), env.fix_pos(data, "box")
        return jnp.all(jnp.abs(o[:2] - b[:2]) < cls.goal_radius) & (o[2] < b[2] + cls.R + 0.02)

    def success(self, env, data, params, latch):
        return self.in_box(env, data) & _released(env, data), latch


class TennisBallInBucket(_DropIntoFixture):
    name = "ball_in_bucket"
    instructions = (
        "put the tennis ball in the orange bucket",
        "drop the tennis ball into the orange bucket",
        "place the yellow ball inside the orange bucket",
    )
    manip, fixture = "ball", "bucket"
    R, BR, BH = 0.032, 0.07, 0.08
    RIM = BH
    goal_radius = BR - 0.01

    def base_scene(self):
        # low rolling friction: the ball rolls when pushed
        return (
            [Obj("ball", "sphere", (self.R,), TENNIS, 0.057)],
            [Fixture("bucket", "bucket", (self.BR, self.BH), ORANGE)],
        )

    def success(self, env, data, params, latch):
        o, b = env.obj_pos(data, "ball"), env.fix_pos(data, "bucket")
        inside = (jnp.linalg.norm(o[:2] - b[:2]) < self.BR - 0.01) & (o[2] < b[2] + self.BH)
        return inside & _released(env, data), latch


class StackCups(_PickPlace):
    name = "stack_cups"
    instructions = (
        "stack the white cup on the blue cup",
        "put the white cup on top of the blue cup",
        "place the white cup onto the blue one",
    )
    manip = "white_cup"
    WR, WH, BR, BH = 0.027, 0.03, 0.03, 0.035  # radius, half height

    def base_scene(self):
        return [
            Obj("white_cup", "cup", (self.WR, self.WH), WHITE, 0.04),
            Obj("blue_cup", "cup", (self.BR, self.BH), BLUE, 0.08),
        ], []

    def layout(self, env, rng):
        p = sites(rng, 2, 0.15)
        return {
            "obj_pos": {"white_cup": _xyz(p[0], self.WH), "blue_cup": _xyz(p[1], self.BH)},
            "fix_pos": {},
        }

    def goal(self, env, data, params):
        return env.obj_pos(data, "blue_cup")[:2], 0.015

    def success(self, env, data, params, latch):
        w, b = env.obj_pos(data, "white_cup"), env.obj_pos(data, "blue_cup")
        ok = (
            (jnp.linalg.norm(w[:2] - b[:2]) < 0.015)
            & (jnp.abs((w[2] - self.WH) - (b[2] + self.BH)) < 0.008)
            & (env.obj_upright(data, "white_cup") > 0.98)
            & (env.obj_upright(data, "blue_cup") > 0.98)
        )
        return ok & _released(env, data), latch

    def expert(self, env, state, carry):
        d = state.data
        b = env.obj_pos(d, "blue_cup")
        xyz, g, carry = pick_place(
            env,
            d,
            carry,
            env.obj_pos(d, "white_cup"),
            b[:2],
            b[2] + self.BH + self.WH + 0.004,
            b[2] + self.BH + 0.14,
        )
        return jnp.concatenate([xyz, g[None]]), carry


class PressButton(Task):
    name = "press_button"
    instructions = ("press the red button", "push the red button down", "push down on the button")
    manip = None
    max_steps = 120
    stage_names = ("reach", "press")

    def base_scene(self):
        return [], [Fixture("button", "button", (0.025, 0.015), RED)]

    def scene(self, variant):
        if variant == "height":
            raise KeyError("press_button has no 'height' variant")
        return super().scene(variant)

    def layout(self, env, rng):
        p = sites(rng, 1)
        return {"obj_pos": {}, "fix_pos": {"button": _xyz(p[0], 0.0)}}

    def pressed(self, env, data):
        return data.qpos[env.button_qadr["button"]] < -0.008

    def stage_flags(self, env, data, params, start):
        return _over_button(env, data)[None]

    def privileged(self, env, data, params):
        b = env.fix_pos(data, "button")
        return jnp.concatenate([b, b[:2]])

    def success(self, env, data, params, latch):
        latch = latch.at[0].set(latch[0] | self.pressed(env, data))
        return latch[0], latch

    def expert(self, env, state, carry):
        d = state.data
        top = env.fix_pos(d, "button") + jnp.array([0.0, 0.0, BUTTON_TOP_DZ])
        xyz, g, carry = press(env, d, carry, top, 0.013, pressed=self.pressed(env, d))
        return jnp.concatenate([xyz, g[None]]), carry


_PLATE_TEMPLATES = (
    "put the {} block on the green plate",
    "place the {} cube onto the green plate",
    "move the {} block to the green plate",
)


class PickColorBlockOnPlate(_PickPlace):
    """LIBERO-like goal task with two same-shape objects:
    which one to move is given by the instruction."""

    name = "block_on_plate"
    colors = ("red", "blue")
    templates = _PLATE_TEMPLATES
    instructions = tuple(t.format(c) for c in ("red", "blue") for t in _PLATE_TEMPLATES)
    manip = "red_block"
    S, PH, PX = 0.022, 0.012, 0.06

    def base_scene(self):
        return (
            [
                Obj("red_block", "box", (self.S,) * 3, RED, 0.05),
                Obj("blue_block", "box", (self.S,) * 3, BLUE, 0.05),
            ],
            [Fixture("plate", "platform", (self.PX, self.PX, self.PH), GREEN)],
        )

    def layout(self, env, rng):
        k1, k2, k3 = jax.random.split(rng, 3)
        p = sites(k1, 3, 0.14)
        target = jax.random.randint(k2, (), 0, 2)
        para = jax.random.randint(k3, (), 0, len(self.templates))
        return {
            "obj_pos": {"red_block": _xyz(p[0], self.S), "blue_block": _xyz(p[1], self.S)},
            "fix_pos": {"plate": _xyz(p[2], 0.0)},
            "params": {"target": target},
            "instruction": target * len(self.templates) + para,
        }

    def _target_pos(self, env, data, params):
        return jnp.where(
            params["target"] == 0, env.obj_pos(data, "red_block"), env.obj_pos(data, "blue_block")
        )

    def manip_pos(self, env, data, params):
        return self._target_pos(env, data, params)

    def goal(self, env, data, params):
        return env.fix_pos(data, "plate")[:2], self.PX

    def success(self, env, data, params, latch):
        o, p = self._target_pos(env, data, params), env.fix_pos(data, "plate")
        on = jnp.all(jnp.abs(o[:2] - p[:2]) < self.PX) & (
            jnp.abs(o[2] - (p[2] + self.PH + self.S)) < 0.01
        )
        return on & _released(env, data), latch

    def expert(self, env, state, carry):
        d = state.data
        p = env.fix_pos(d, "plate")
        xyz, g, carry = pick_place(
            env,
            d,
            carry,
            self._target_pos(env, d, state.params),
            p[:2],
            p[2] + self.PH + self.S + 0.006,
            p[2] + self.PH + 0.12,
        )
        return jnp.concatenate([xyz, g[None]]), carry


class OrangeInBoxThenButton(Task):
    """Two-step task: the button press only counts once the orange lies in the box."""

    name = "orange_box_then_button"
    instructions = (
        "put the orange in the white box, then press the red button",
        "first place the orange in the white box and then push the button",
        "drop the orange into the white box and press the red button afterwards",
    )
    manip = "orange"
    max_steps = 300
    stage_names = st.PICK_PLACE + ("press",)

    def base_scene(self):
        o, f = PlaceOrangeInBox().base_scene()
        return o, f + [Fixture("button", "button", (0.025, 0.015), RED)]

    def layout(self, env, rng):
        p = sites(rng, 3, 0.17)
        return {
            "obj_pos": {"orange": _xyz(p[0], PlaceOrangeInBox.R)},
            "fix_pos": {"box": _xyz(p[1], 0.0), "button": _xyz(p[2], 0.0)},
        }

    stage_start = _PickPlace.stage_start
    manip_pos = _PickPlace.manip_pos

    def privileged(self, env, data, params):  # the orange and the box (the button: unseen)
        o, b = env.obj_pos(data, "orange"), env.fix_pos(data, "box")
        return jnp.concatenate([o, b[:2]])

    def stage_flags(self, env, data, params, start):
        o, b = env.obj_pos(data, "orange"), env.fix_pos(data, "box")
        pick = st.pick_place_flags(env, data, o, start["obj"], b[:2], PlaceOrangeInBox.goal_radius)
        placed = PlaceOrangeInBox.in_box(env, data) & _released(env, data)
        return jnp.concatenate([pick, placed[None]])

    def success(self, env, data, params, latch):
        in_box = PlaceOrangeInBox.in_box(env, data)
        pressed = data.qpos[env.button_qadr["button"]] < -0.008
        latch = latch.at[0].set(latch[0] | (in_box & pressed))
        return latch[0] & in_box, latch

    def expert(self, env, state, carry):
        d = state.data
        b = env.fix_pos(d, "box")
        R, H = PlaceOrangeInBox.R, PlaceOrangeInBox.H
        xyz1, g1, c1 = pick_place(
            env, d, carry, env.obj_pos(d, "orange"), b[:2], b[2] + H + R + 0.01, b[2] + H + 0.13
        )
        # after the retreat phase (7) the press machine runs from phase 8
        c1 = {
            "phase": jnp.where((carry["phase"] == 7) & (carry["count"] >= 3), 8, c1["phase"]),
            "count": c1["count"],
        }
        top = env.fix_pos(d, "button") + jnp.array([0.0, 0.0, BUTTON_TOP_DZ])
        pressed = d.qpos[env.button_qadr["button"]] < -0.008
        xyz2, g2, c2 = press(env, d, carry, top, 0.013, phase0=8, pressed=pressed)
        second = carry["phase"] >= 8
        xyz = jnp.where(second, xyz2, xyz1)
        g = jnp.where(second, g2, g1)
        carry = jax.tree.map(lambda a, b_: jnp.where(second, a, b_), c2, c1)
        return jnp.concatenate([xyz, g[None]]), carry


class RedLeftOfBlue(_PickPlace):
    """LIBERO-like spatial relation, "left" as seen from the external camera (world -y)."""

    name = "red_left_of_blue"
    instructions = (
        "put the red block to the left of the blue block",
        "place the red cube left of the blue cube",
        "move the red block so it is on the left of the blue one",
    )
    manip = "red_block"
    S, GAP = 0.022, 0.08

    def base_scene(self):
        return [
            Obj("red_block", "box", (self.S,) * 3, RED, 0.05),
            Obj("blue_block", "box", (self.S,) * 3, BLUE, 0.05),
        ], []

    def layout(self, env, rng):
        p = sites(rng, 2, 0.14)
        p = jnp.where(p[0, 1] > p[1, 1], p, p[::-1])  # red starts on the right (larger y) of blue
        p = p.at[:, 1].add(0.04)  # keep the goal (blue y - 8 cm) on the table
        return {
            "obj_pos": {"red_block": _xyz(p[0], self.S), "blue_block": _xyz(p[1], self.S)},
            "fix_pos": {},
        }

    def goal(self, env, data, params):
        return env.obj_pos(data, "blue_block")[:2] - jnp.array([0.0, self.GAP]), 0.02

    def success(self, env, data, params, latch):
        r, b = env.obj_pos(data, "red_block"), env.obj_pos(data, "blue_block")
        ok = (
            (b[1] - r[1] > 0.05)
            & (b[1] - r[1] < 0.12)
            & (jnp.abs(r[0] - b[0]) < 0.04)
            & (jnp.abs(r[2] - b[2]) < 0.01)
            & (env.obj_upright(data, "red_block") > 0.95)
        )
        return ok & _released(env, data), latch

    def expert(self, env, state, carry):
        d = state.data
        b = env.obj_pos(d, "blue_block")
        goal = b[:2] - jnp.array([0.0, self.GAP])
        xyz, g, carry = pick_place(
            env, d, carry, env.obj_pos(d, "red_block"), goal, b[2] + 0.004, b[2] + 0.12
        )
        return jnp.concatenate([xyz, g[None]]), carry


class PushBlockToZone(Task):
    """Push (not lift) the block onto a flat target zone with the closed fingers."""

    name = "push_block_to_zone"
    instructions = (
        "push the red block onto the green square",
        "slide the red block to the green area",
        "push the red cube into the green zone",
    )
    manip = None
    max_steps = 250
    S, Z = 0.022, 0.04
    stage_names = ("reach", "push", "zone")

    def base_scene(self):
        return [Obj("red_block", "box", (self.S,) * 3, RED, 0.1)], [
            Fixture("zone", "zone", (self.Z, self.Z), GREEN)
        ]

    def scene(self, variant):
        if variant == "height":
            raise KeyError("push_block_to_zone has no 'height' variant")
        return super().scene(variant)

    def layout(self, env, rng):
        p = sites(rng, 2, 0.15)
        return {"obj_pos": {"red_block": _xyz(p[0], self.S)}, "fix_pos": {"zone": _xyz(p[1], 0.0)}}

    def stage_start(self, env, data, params):
        return {"obj": env.obj_pos(data, "red_block")}

    def privileged(self, env, data, params):
        return jnp.concatenate([env.obj_pos(data, "red_block"), env.fix_pos(data, "zone")[:2]])

    def stage_flags(self, env, data, params, start):
        o = env.obj_pos(data, "red_block")
        tips = st.fingertips(env, data)
        reach = (jnp.linalg.norm(tips[:2] - o[:2]) < self.S + 0.04) & (tips[2] < o[2] + self.S)
        push = jnp.linalg.norm(o[:2] - start["obj"][:2]) > 0.01
        return jnp.stack([reach, push])

    def success(self, env, data, params, latch):
        o, z = env.obj_pos(data, "red_block"), env.fix_pos(data, "zone")
        return jnp.all(jnp.abs(o[:2] - z[:2]) < self.Z - 0.01) & (o[2] < self.S + 0.01), latch

    def expert(self, env, state, carry):
        d = state.data
        hand = env.hand_pos(d)
        o, z = env.obj_pos(d, "red_block")[:2], env.fix_pos(d, "zone")[:2]
        ph, cnt = carry["phase"], carry["count"]
        v = z - o
        u = v / jnp.maximum(jnp.linalg.norm(v), 1e-6)
        back = o - u * (self.S + 0.012 + 0.025)
        low, high = 0.082, 0.15  # hand heights: fingertips 1 cm over the table / clear of the block
        rel = hand[:2] - o
        lateral = jnp.linalg.norm(rel - u * jnp.dot(rel, u))
        targets = jnp.stack(
            [_xyz(back, high), _xyz(back, low), _xyz(o + u * 0.01, low), _xyz(hand[:2], high)]
        )
        tgt = targets[jnp.clip(ph, 0, 3)]
        err = hand - tgt
        exy, ez = jnp.linalg.norm(err[:2]), jnp.abs(err[2])
        nxt = jnp.select(
            [ph == 0, ph == 1, ph == 2, ph == 3],
            [
                jnp.where((exy < 0.006) & (ez < 0.02), 1, 0),
                jnp.where(ez < 0.006, 2, 1),
                jnp.where(jnp.linalg.norm(v) < 0.008, 3, jnp.where(lateral > 0.02, 3, 2)),
                jnp.where((ez < 0.01) & (jnp.linalg.norm(v) >= 0.008), 0, 3),
            ],
            ph,
        )
        xyz = _move(env, d, tgt) * jnp.where(ph == 2, 0.5, 1.0)
        new = {"phase": nxt, "count": jnp.where(nxt != ph, 0, cnt + 1)}
        return jnp.concatenate([xyz, jnp.array([1.0])]), new


TASKS = {
    t.name: t
    for t in (
        PlaceOrangeInBox,
        TennisBallInBucket,
        StackCups,
        PressButton,
        PickColorBlockOnPlate,
        RedLeftOfBlue,
        PushBlockToZone,
        OrangeInBoxThenButton,
    )
}
