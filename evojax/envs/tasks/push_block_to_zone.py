"""push_block_to_zone: push (not lift) the red block onto the green zone."""

from __future__ import annotations

import jax.numpy as jnp

from evojax.envs import stages as st
from evojax.envs.scene import Fixture, Obj
from evojax.envs.tasks.base import GREEN, RED, Task, _move, _xyz, register, sites


@register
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
