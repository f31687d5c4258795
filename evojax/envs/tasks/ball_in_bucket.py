"""ball_in_bucket: drop the (freely rolling) tennis ball into the orange bucket."""

from __future__ import annotations

import jax.numpy as jnp

from evojax.envs.scene import Fixture, Obj
from evojax.envs.tasks.base import ORANGE, TENNIS, _DropIntoFixture, _released, register


@register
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
