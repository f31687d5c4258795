"""block_on_plate: put the block the instruction names (red or blue) on the green plate."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from evojax.envs.scene import Fixture, Obj
from evojax.envs.tasks.base import (
    BLUE,
    GREEN,
    RED,
    _PickPlace,
    _released,
    _xyz,
    pick_place,
    register,
    sites,
)

_PLATE_TEMPLATES = (
    "put the {} block on the green plate",
    "place the {} cube onto the green plate",
    "move the {} block to the green plate",
)


@register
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
