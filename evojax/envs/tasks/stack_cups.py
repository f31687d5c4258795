"""stack_cups: place the white cup upright on top of the blue cup."""

from __future__ import annotations

import jax.numpy as jnp

from evojax.envs.scene import Obj
from evojax.envs.tasks.base import (
    BLUE,
    WHITE,
    _PickPlace,
    _released,
    _xyz,
    pick_place,
    register,
    sites,
)


@register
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
