"""Randomized scenes of the MJX suite with the renderer's truth, for pretraining the towers.

`render_scenes(env, key, n, extra_views)` draws n scenes of one env (a task and variant): the
task's own layout draw (`env.reset`), the hand anywhere in the workspace with a random finger
opening, and views from the policy's cameras (`env.cameras`, the wrist camera riding on the hand)
plus `extra_views` random viewpoints around the table. Per view it returns the picture, the depth
(metres along the view axis, 0 on the sky) and per-pixel classes (`SEG_CLASSES`).
`scene_pool(...)` concatenates such draws over many (task, variant) envs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from evojax.envs import scene as sc

SEG_CLASSES = ("sky", "table", "gripper", "manipulated", "other_objects", "fixtures")
SKY, TABLE, GRIPPER, MANIPULATED, OTHER_OBJECTS, FIXTURES = range(len(SEG_CLASSES))

# random viewpoints: spherical around a jittered look-at point near the external camera's target
VIEW_TARGET_JITTER = (0.08, 0.12, 0.05)  # metres, ± in x and y, + in z
VIEW_RADIUS = (0.45, 0.85)
VIEW_AZIMUTH = (-1.05, 1.05)  # radians around +x (the external camera's side), about ±60°
VIEW_ELEVATION = (0.35, 1.05)  # radians above the table, about 20°–60°


def geom_classes(env) -> np.ndarray:
    """(ngeom,) int32 class of each geom of `env`'s model, by the top-level body that holds it."""
    m = env.mj_model
    objects = {o.name for o in env.objects}
    manip = getattr(env.task, "manip", None)
    out = np.full(m.ngeom, TABLE, np.int32)
    for g in range(m.ngeom):
        b = int(m.geom_bodyid[g])
        while b and int(m.body_parentid[b]):
            b = int(m.body_parentid[b])
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) if b else ""
        if name == "hand":
            out[g] = GRIPPER
        elif name == manip:
            out[g] = MANIPULATED
        elif name in objects:
            out[g] = OTHER_OBJECTS
        elif b:
            out[g] = FIXTURES
    return out


def look_at(pos: jax.Array, target: jax.Array) -> jax.Array:
    """(3, 3) camera frame (columns x right, y up, z backwards, MuJoCo's cam_xmat) at pos
    looking at target, z up."""
    fwd = target - pos
    fwd = fwd / jnp.linalg.norm(fwd)
    x = jnp.cross(fwd, jnp.array([0.0, 0.0, 1.0]))
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(x, fwd)
    return jnp.stack([x, y, -fwd], axis=1)


def random_view(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A viewpoint around the table: (pos (3,), cam_mat (3, 3))."""
    kt, kr, ka, ke = jax.random.split(key, 4)
    jx, jy, jz = VIEW_TARGET_JITTER
    target = jnp.asarray(sc.EXTERNAL_CAM["target"], jnp.float32) + jax.random.uniform(
        kt, (3,), minval=jnp.array([-jx, -jy, 0.0]), maxval=jnp.array([jx, jy, jz])
    )
    r = jax.random.uniform(kr, minval=VIEW_RADIUS[0], maxval=VIEW_RADIUS[1])
    az = jax.random.uniform(ka, minval=VIEW_AZIMUTH[0], maxval=VIEW_AZIMUTH[1])
    el = jax.random.uniform(ke, minval=VIEW_ELEVATION[0], maxval=VIEW_ELEVATION[1])
    pos = target + r * jnp.array(
        [jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)]
    )
    return pos, look_at(pos, target)


def _posed(env, key: jax.Array):
    """(mjx.Data of a new layout with the hand at a random place and opening (positions only),
    the episode's params)."""
    kl, kh, kf = jax.random.split(key, 3)
    state = env.reset(kl)
    data = state.data
    hand = jax.random.uniform(kh, (3,), minval=sc.WORKSPACE_LO, maxval=sc.WORKSPACE_HI)
    qpos = data.qpos.at[env.hand_qadr : env.hand_qadr + 3].set(hand)
    qpos = qpos.at[env.finger_qadr].set(jax.random.uniform(kf, minval=0.0, maxval=sc.FINGER_MAX))
    data = data.replace(qpos=qpos, mocap_pos=data.mocap_pos.at[0].set(hand))
    data = mjx.camlight(env.model, mjx.com_pos(env.model, mjx.kinematics(env.model, data)))
    return data, state.params


@functools.lru_cache(maxsize=64)
def _scene_fn(env, extra_views: int):
    classes = jnp.asarray(geom_classes(env))
    ext = int(env.mj_model.camera("external_cam").id)
    fovy_ext = float(env.mj_model.cam_fovy[ext])

    def one(key):
        kp, kv = jax.random.split(key)
        d, params = _posed(env, kp)
        rgb = env.geom_rgb(params)  # the table's own colour under randomize_table
        views = [
            (d.cam_xpos[c], d.cam_xmat[c], float(env.mj_model.cam_fovy[c])) for c in env.cam_ids
        ]
        views += [(*random_view(k), fovy_ext) for k in jax.random.split(kv, extra_views)]
        maps = [
            env.renderer.render_maps(d.geom_xpos, d.geom_xmat, p, m, f, rgb) for p, m, f in views
        ]
        seg = jnp.stack([x["segmentation"] for x in maps])
        return {
            "rgb": jnp.stack([x["rgb"] for x in maps]),
            "depth": jnp.stack([x["depth"] for x in maps]),
            "classes": jnp.where(seg >= 0, classes[jnp.maximum(seg, 0)], SKY).astype(jnp.uint8),
        }

    return jax.jit(jax.vmap(one))


def render_scenes(env, key: jax.Array, n: int, extra_views: int = 1, chunk: int = 16) -> dict:
    """n scenes of `env` -> numpy {'rgb': (n, V, S, S, 3) uint8, 'depth': (n, V, S, S) float32,
    'classes': (n, V, S, S) uint8}, V = len(env.cameras) + extra_views, S = env.image_size;
    drawn `chunk` at a time (one compile per env)."""
    fn = _scene_fn(env, int(extra_views))
    keys = jax.random.split(key, -(-n // chunk) * chunk).reshape(-1, chunk, 2)
    parts = [jax.device_get(fn(k)) for k in keys]
    return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}


def scene_pool(env_list, key: jax.Array, per_env: int, extra_views: int = 1) -> dict:
    """`render_scenes` of every env in env_list (per_env scenes each), concatenated."""
    parts = [
        render_scenes(env, jax.random.fold_in(key, i), per_env, extra_views)
        for i, env in enumerate(env_list)
    ]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
