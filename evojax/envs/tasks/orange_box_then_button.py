"""orange_box_then_button: the orange into the white box, then press the red button (two steps)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from evojax.envs import stages as st
from evojax.envs.scene import Fixture
from evojax.envs.tasks.base import (
    BUTTON_TOP_DZ,
    RED,
    Task,
    _PickPlace,
    _released,
    _xyz,
    pick_place,
    press,
    register,
    sites,
)
from evojax.envs.tasks.place_orange_in_box import PlaceOrangeInBox


@register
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
