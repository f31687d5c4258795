"""press_button: press the red button down with the closed fingers (latched)."""

from __future__ import annotations

import jax.numpy as jnp

from evojax.envs.scene import Fixture
from evojax.envs.tasks.base import (
    BUTTON_TOP_DZ,
    RED,
    Task,
    _over_button,
    _xyz,
    press,
    register,
    sites,
)


@register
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
