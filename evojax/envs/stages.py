"""Episode stages: how far an episode of a task got, read from the simulator state.

A task names its stages in order (`Task.stage_names`, e.g. reach, grasp, lift, carry, place) and
flags, at every env step, which of them hold (`Task.stage_flags`). A rollout ORs the flags over the
episode. The stages are ordered: an episode's furthest stage is the last one it reached, and an
episode that failed failed at the stage after it (a later stage reached without an earlier one,
e.g. a grasp from a poor reach, counts as reached). The last stage is always the task's success.

The pick-and-place stages, for the manipulated object o (centre), its resting position o0 at reset,
the fingertip centre f = hand - (0, 0, HAND_GRASP_DZ) and the task's goal (centre, radius):
  reach  |o - f|_xy < 1.5 cm and |o - f|_z < 2 cm (open fingers around the object)
  grasp  |o - f| < 3 cm with the gripper commanded closed
  lift   grasp and o_z > o0_z + 2 cm
  carry  lift and |o_xy - goal_xy| < goal radius
  place  the task's success predicate
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from evojax.envs import scene as sc

PICK_PLACE = ("reach", "grasp", "lift", "carry", "place")
REACH_XY, REACH_Z, HOLD_DIST, LIFT_DZ = 0.015, 0.02, 0.03, 0.02


def fingertips(env, data) -> jnp.ndarray:
    """(3,) the point between the fingertips (where a grasped object's centre sits)."""
    return env.hand_pos(data) - jnp.array([0.0, 0.0, sc.HAND_GRASP_DZ])


def gripper_closing(data) -> jnp.ndarray:
    """() bool: the fingers are commanded towards closed."""
    return data.ctrl[0] < sc.FINGER_MAX / 2


def pick_place_flags(env, data, obj, obj0, goal_xy, goal_radius) -> jnp.ndarray:
    """(4,) bool: reach, grasp, lift, carry for the object at obj (3,) that rested at obj0 (3,)."""
    d = obj - fingertips(env, data)
    reach = (jnp.linalg.norm(d[:2]) < REACH_XY) & (jnp.abs(d[2]) < REACH_Z)
    grasp = (jnp.linalg.norm(d) < HOLD_DIST) & gripper_closing(data)
    lift = grasp & (obj[2] > obj0[2] + LIFT_DZ)
    carry = lift & (jnp.linalg.norm(obj[:2] - goal_xy) < goal_radius)
    return jnp.stack([reach, grasp, lift, carry])


def current_stage(reached) -> jnp.ndarray:
    """(...,) int32 from reached (..., S) bool, the stages reached so far: the index of the stage
    being worked on, the one after the last stage reached (0 when none is), clipped to S - 1."""
    n = reached.shape[-1]
    after_last = jnp.where(reached.any(-1), n - jnp.argmax(reached[..., ::-1], axis=-1), 0)
    return jnp.minimum(after_last, n - 1).astype(jnp.int32)


def episode_flags(env, data, params, start, success) -> jnp.ndarray:
    """(S,) bool for one env: `env.task`'s stage flags with its success as the last stage."""
    return jnp.concatenate([env.task.stage_flags(env, data, params, start), success[None]])


def summarize(names, reached, success) -> dict:
    """Per-stage counts of a batch of episodes (host numpy arrays).

    reached (N, S) bool, success (N,) bool -> {'stages': names, 'reached': [episodes that reached
    stage s, ...], 'failed_at': {stage: failed episodes whose first unreached stage it is}}, stages
    in order; 'failed_at' lists only stages that some failure stopped at."""

    reached = np.asarray(reached, bool)
    success = np.asarray(success, bool)
    if reached.ndim != 2 or reached.shape[1] != len(names) or reached.shape[0] != len(success):
        raise ValueError(
            f"reached {reached.shape} does not match {len(success)} episodes x {len(names)} stages"
        )
    n_stages = reached.shape[1]
    after_last = np.where(reached.any(axis=1), n_stages - np.argmax(reached[:, ::-1], axis=1), 0)
    failed_at = {}
    for n in after_last[~success]:
        name = names[min(int(n), len(names) - 1)]
        failed_at[name] = failed_at.get(name, 0) + 1
    return {
        "stages": list(names),
        "reached": [int(x) for x in reached.sum(axis=0)],
        "failed_at": {s: failed_at[s] for s in names if s in failed_at},
    }


def describe(summary: dict) -> str:
    """'failed at: grasp 40 · lift 3' (or 'no failures') from `summarize`'s dict."""
    f = summary["failed_at"]
    if not f:
        return "no failures"
    return "failed at: " + " · ".join(f"{s} {n}" for s, n in f.items())
