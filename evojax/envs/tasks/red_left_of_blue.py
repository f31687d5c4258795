"""red_left_of_blue: put the red block to the left of the blue block (a spatial relation)."""

from __future__ import annotations

import jax.numpy as jnp

from evojax.envs.scene import Obj
from evojax.envs.tasks.base import (
    BLUE,
    RED,
    _PickPlace,
    _released,
    _xyz,
    pick_place,
    register,
    sites,
)


@register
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
