"""place_orange_in_box: pick up the orange and drop it into the white open box."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from evojax.envs.scene import Fixture, Obj
from evojax.envs.tasks.base import ORANGE, WHITE, _DropIntoFixture, _released, register


@register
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
