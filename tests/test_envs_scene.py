"""Scenes: every registered task/variant compiles in MuJoCo,
passes mjx.put_model and steps without NaN."""

import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import collision_driver

from evojax import envs
from evojax.envs import scene

NAMES = envs.registry()


def test_registry_covers_tasks_and_variants():
    assert len(envs.TASKS) >= 6
    for t in envs.TASKS:
        assert t in NAMES and f"{t}/distractors" in NAMES and f"{t}/shift" in NAMES
    with pytest.raises(KeyError):
        envs.make("no_such_task")
    with pytest.raises(KeyError):
        envs.make("place_orange_in_box/no_such_variant")


@pytest.mark.parametrize("name", NAMES)
def test_scene_put_model_and_c_steps(name):
    env = envs.make(name, image_size=8)
    m = env.mj_model
    mjx.put_model(m)  # raises on unsupported collision pairs
    # collision classes: the gripper never meets static geometry; no cylinder collides
    pairs = [(m.geom(a).name, m.geom(b).name) for a, b, _ in collision_driver.geom_pairs(m)]
    grip = {"palm", "finger_l", "finger_r"}
    static = {
        m.geom(i).name
        for i in range(m.ngeom)
        if m.geom_bodyid[i] == 0 or m.body_mocapid[m.geom_bodyid[i]] >= 0
    }
    assert not [
        p for p in pairs if (p[0] in grip and p[1] in static) or (p[1] in grip and p[0] in static)
    ]
    cyl = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
    assert all(
        m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 0
        for i in range(m.ngeom)
        if m.geom_type[i] == cyl
    )
    # C MuJoCo: random gripper commands for 200 steps stay finite
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(200):
        d.mocap_pos[0] = np.clip(
            d.mocap_pos[0] + rng.uniform(-1, 1, 3) * envs.ACTION_SCALE,
            scene.WORKSPACE_LO,
            scene.WORKSPACE_HI,
        )
        d.ctrl[:] = scene.FINGER_MAX * (1 - rng.uniform(-1, 1)) / 2
        mujoco.mj_step(m, d, nstep=4)
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()


def test_two_cameras_and_instructions():
    env = envs.make("stack_cups", image_size=8)
    assert env.cameras == ("external_cam", "wrist_cam")
    m = env.mj_model
    assert m.cam_bodyid[m.camera("wrist_cam").id] == m.body("hand").id
    assert m.cam_bodyid[m.camera("external_cam").id] == 0
    for t in envs.TASKS.values():
        assert len(t.instructions) >= 3 and len(set(t.instructions)) == len(t.instructions)


def test_no_geoms_on_mocap_children():
    """MJX poses mocap bodies after the tree pass, so a mocap body's child bodies would not follow
    it."""
    for name in envs.TASKS:
        m = envs.make(name, image_size=8).mj_model
        for b in range(m.nbody):
            p = m.body_parentid[b]
            assert not (p > 0 and m.body_mocapid[p] >= 0), (name, m.body(b).name)
