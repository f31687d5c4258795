"""MJCF scene builder: a table, a mocap-welded parallel gripper,
free objects and mocap-mounted fixtures.

Everything is built from primitives so that `mjx.put_model` accepts it and the pure-JAX renderer
(`evojax.envs.render`) can draw it. Cylinders are visual only (MJX has no cylinder-box collision);
their collision proxies are boxes in geom group 3,
which neither MuJoCo's viewer nor our renderer draws.

Collision classes (contype / conaffinity bits): static S = (1, 0), objects O = (2, 7), gripper
G = (4, 0). Pairs that collide: S–O, O–O, G–O. Never: S–S, G–S (the hand cannot hit the table), G–G.

Fixtures (receptacles, buttons, target zones, platforms) are children of mocap bodies so that their
pose is per-environment state (`mocap_pos`), randomised at reset without recompiling.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

S_CLS = 'contype="1" conaffinity="0"'
O_CLS = 'contype="2" conaffinity="7"'
G_CLS = 'contype="4" conaffinity="0"'
NO_CLS = 'contype="0" conaffinity="0"'

FINGER_MAX = 0.045  # max half-opening of the gripper (m)
HAND_GRASP_DZ = 0.042  # hand origin height above a grasped object's centre
WORKSPACE_LO = np.array([-0.35, -0.38, 0.045])  # mocap (hand) bounds
WORKSPACE_HI = np.array([0.35, 0.38, 0.40])


def _f(v) -> str:
    return " ".join(f"{float(x):.5g}" for x in np.atleast_1d(v))


def _rgba(c) -> str:
    c = tuple(c)
    return _f(c if len(c) == 4 else (*c, 1.0))


@dataclasses.dataclass(frozen=True)
class Obj:
    """A free-jointed object. kind: 'sphere' | 'box' | 'cup' (visual cylinder, box proxy)."""

    name: str
    kind: str
    size: tuple  # sphere (r,), box (hx, hy, hz), cup (r, half_h)
    rgba: tuple
    mass: float = 0.05

    def xml(self) -> str:
        n, s = self.name, self.size
        frc = 'friction="1.0 0.005 0.0001"'
        if self.kind == "sphere":
            geoms = (
                f'<geom name="{n}" type="sphere" size="{_f(s)}" rgba="{_rgba(self.rgba)}" '
                f'{O_CLS} {frc} mass="{self.mass}"/>'
            )
        elif self.kind == "box":
            geoms = (
                f'<geom name="{n}" type="box" size="{_f(s)}" rgba="{_rgba(self.rgba)}" '
                f'{O_CLS} {frc} mass="{self.mass}"/>'
            )
        elif self.kind == "cup":
            r, h = s
            p = 0.8 * r
            geoms = (
                f'<geom name="{n}" type="cylinder" size="{_f((r, h))}" rgba="{_rgba(self.rgba)}" '
                f'{NO_CLS} mass="0"/>'
                f'<geom name="{n}_rim" type="cylinder" size="{_f((0.8 * r, 0.002))}" '
                f'pos="0 0 {h:.5g}" rgba="{_rgba(np.array(self.rgba[:3]) * 0.7)}" {NO_CLS} '
                'mass="0"/>'
                f'<geom name="{n}_col" type="box" size="{_f((p, p, h))}" group="3" rgba="1 1 1 0" '
                f'{O_CLS} {frc} mass="{self.mass}"/>'
            )
        else:
            raise ValueError(self.kind)
        return f'<body name="{n}" pos="0 0 1"><freejoint name="{n}_jnt"/>{geoms}</body>'


@dataclasses.dataclass(frozen=True)
class Fixture:
    """A static thing on a mocap body. kind: 'open_box' | 'bucket' | 'zone' | 'platform' | 'button'.

    size: open_box (hx, hy, h), bucket (r, h), zone (hx, hy), platform (hx, hy, h),
    button (r, travel).
    """

    name: str
    kind: str
    size: tuple
    rgba: tuple

    @property
    def top(self) -> float:
        """Height of the fixture's top above its base (m)."""
        return {
            "open_box": self.size[2],
            "bucket": self.size[1],
            "zone": 0.001,
            "platform": self.size[2],
            "button": 0.03,
        }[self.kind]

    def xml(self) -> str:
        n, s, c = self.name, self.size, _rgba(self.rgba)
        g = []
        if self.kind == "open_box":
            hx, hy, h = s
            t = 0.006
            g.append(
                f'<geom name="{n}_floor" type="box" size="{_f((hx, hy, t / 2))}" pos="0 0 {t / 2}" '
                f'rgba="{c}" {S_CLS}/>'
            )
            for i, (px, py, sx, sy) in enumerate(
                [
                    (hx - t / 2, 0, t / 2, hy),
                    (-hx + t / 2, 0, t / 2, hy),
                    (0, hy - t / 2, hx - t, t / 2),
                    (0, -hy + t / 2, hx - t, t / 2),
                ]
            ):
                g.append(
                    f'<geom name="{n}_wall{i}" type="box" size="{_f((sx, sy, h / 2))}" '
                    f'pos="{_f((px, py, h / 2))}" rgba="{c}" {S_CLS}/>'
                )
        elif self.kind == "bucket":
            r, h = s
            t, k = 0.006, 10
            g.append(
                f'<geom name="{n}_floor" type="cylinder" size="{_f((r, t / 2))}" pos="0 0 {t / 2}" '
                f'rgba="{c}" {NO_CLS}/>'
            )
            g.append(
                f'<geom name="{n}_floor_col" type="box" size="{_f((r * 0.9, r * 0.9, t / 2))}" '
                f'pos="0 0 {t / 2}" group="3" rgba="1 1 1 0" {S_CLS}/>'
            )
            half_w = r * math.tan(math.pi / k) + 0.001
            for i in range(k):
                a = 2 * math.pi * i / k
                px, py = (r - t / 2) * math.cos(a), (r - t / 2) * math.sin(a)
                g.append(
                    f'<geom name="{n}_stave{i}" type="box" size="{_f((t / 2, half_w, h / 2))}" '
                    f'pos="{_f((px, py, h / 2))}" euler="0 0 {a:.5g}" rgba="{c}" {S_CLS}/>'
                )
        elif self.kind == "zone":
            g.append(
                f'<geom name="{n}" type="box" size="{_f((s[0], s[1], 0.0005))}" pos="0 0 0.0005" '
                f'rgba="{c}" {NO_CLS}/>'
            )
        elif self.kind == "platform":
            hx, hy, h = s
            g.append(
                f'<geom name="{n}" type="box" size="{_f((hx, hy, h / 2))}" pos="0 0 {h / 2}" '
                f'rgba="{c}" {S_CLS}/>'
            )
        elif self.kind == "button":
            # MJX poses mocap bodies after the kinematic tree pass, so a mocap body's children would
            # not follow it: the cap is a world child on x/y slides (heavy, damped, set at reset)
            # and a sprung z slide.
            r, travel = s
            g.append(
                f'<geom name="{n}_base" type="box" size="{_f((0.05, 0.05, 0.01))}" pos="0 0 0.01" '
                f'rgba="0.3 0.3 0.32 1" {S_CLS}/>'
            )
            cap = (
                f'<body name="{n}_cap" pos="0 0 0.02">'
                f'<joint name="{n}_x" type="slide" axis="1 0 0" armature="50" damping="500"/>'
                f'<joint name="{n}_y" type="slide" axis="0 1 0" armature="50" damping="500"/>'
                f'<joint name="{n}_jnt" type="slide" axis="0 0 1" range="{-travel} 0" '
                f'stiffness="40" springref="0" damping="2" limited="true"/>'
                f'<geom name="{n}" type="box" size="{_f((r, r, 0.01))}" pos="0 0 0.01" rgba="{c}" '
                f'{O_CLS} mass="0.02"/></body>'
            )
            return f'<body name="{n}_mocap" mocap="true" pos="0 0 0">{"".join(g)}</body>{cap}'
        else:
            raise ValueError(self.kind)
        return f'<body name="{n}_mocap" mocap="true" pos="0 0 0">{"".join(g)}</body>'


def _xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MuJoCo camera `xyaxes` looking from pos at target."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return _f(np.concatenate([x, y]))


EXTERNAL_CAM = dict(pos=(0.5, 0.0, 0.42), target=(-0.06, 0.0, 0.0), fovy=55)


def build_xml(
    objects: list[Obj],
    fixtures: list[Fixture],
    table_rgba=(0.55, 0.42, 0.30, 1.0),
    timestep: float = 0.005,
    table_checker=None,
) -> str:
    """MJCF text of a tabletop scene: hand mocap first, then fixture mocaps in the given order.

    table_checker: None, or (rgb1, rgb2, square metres): the table gets a checker texture (a 2-D
    MuJoCo texture, uniform mapping; its colours replace table_rgba), which the ray-caster samples
    from the compiled model."""
    asset, table_mat = "", ""
    if table_checker is not None:
        rgb1, rgb2, square = table_checker
        asset = (
            f'<asset><texture name="table_tex" type="2d" builtin="checker" rgb1="{_f(rgb1)}" '
            f'rgb2="{_f(rgb2)}" width="64" height="64"/>'
            '<material name="table_mat" texture="table_tex" '
            f'texrepeat="{_f((1 / square,) * 2)}" texuniform="true"/></asset>'
        )
        table_mat = 'material="table_mat"'

    gripper = f"""
    <body name="hand_mocap" mocap="true" pos="0 0 0.25"/>
    <body name="hand" pos="0 0 0.25">
      <freejoint name="hand_jnt"/>
      <geom name="palm" type="box" size="0.022 0.06 0.018" pos="0 0 0.018"
          rgba="0.25 0.25 0.28 1" {G_CLS} mass="0.5"/>
      <geom name="wrist" type="box" size="0.018 0.018 0.03" pos="0 0 0.066"
          rgba="0.6 0.6 0.62 1" {NO_CLS} mass="0.1"/>
      <camera name="wrist_cam" pos="-0.07 0 0.035"
          xyaxes="{_xyaxes((-0.07, 0, 0.035), (0.02, 0, -0.12), up=(1, 0, 0))}" fovy="70"/>
      <body name="finger_l">
        <joint name="finger_l_jnt" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" damping="2"
            armature="0.01"/>
        <geom name="finger_l" type="box" size="0.012 0.006 0.034" pos="0 0.006 -0.036"
            rgba="0.8 0.8 0.82 1" {G_CLS} mass="0.05" friction="1.5 0.005 0.0001"/>
      </body>
      <body name="finger_r">
        <joint name="finger_r_jnt" type="slide" axis="0 -1 0" range="0 {FINGER_MAX}" damping="2"
            armature="0.01"/>
        <geom name="finger_r" type="box" size="0.012 0.006 0.034" pos="0 -0.006 -0.036"
            rgba="0.8 0.8 0.82 1" {G_CLS} mass="0.05" friction="1.5 0.005 0.0001"/>
      </body>
    </body>"""
    cam = EXTERNAL_CAM
    table_look = table_mat or f'rgba="{_rgba(table_rgba)}"'
    button_excludes = "".join(
        f'<exclude body1="{f.name}_mocap" body2="{f.name}_cap"/>'
        for f in fixtures
        if f.kind == "button"
    )
    return f"""<mujoco model="evojax_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" iterations="6" ls_iterations="8" cone="pyramidal"
      integrator="implicitfast">
    <flag warmstart="enable"/>
  </option>
  <visual><headlight ambient="0.35 0.35 0.35" diffuse="0.25 0.25 0.25" specular="0 0 0"/>
    <global offwidth="640" offheight="640"/><map znear="0.01"/></visual>
  <statistic extent="1.5" center="0 0 0"/>
  <default><geom solref="0.01 1" solimp="0.95 0.99 0.001" condim="3" margin="0"/></default>
  {asset}
  <worldbody>
    <light name="sun" directional="true" pos="0.3 -0.3 2" dir="-0.25 0.35 -1"
        diffuse="0.55 0.55 0.55" specular="0 0 0" castshadow="true"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" rgba="0.42 0.44 0.48 1"
        {NO_CLS}/>
    <geom name="table" type="box" size="0.45 0.55 0.375" pos="0 0 -0.375" {table_look} {S_CLS}/>
    <camera name="external_cam" pos="{_f(cam["pos"])}"
        xyaxes="{_xyaxes(cam["pos"], cam["target"])}" fovy="{cam["fovy"]}"/>
    {gripper}
    {"".join(fx.xml() for fx in fixtures)}
    {"".join(o.xml() for o in objects)}
  </worldbody>
  <contact>{button_excludes}</contact>
  <equality><weld name="hand_weld" body1="hand_mocap" body2="hand" solref="0.01 1"/></equality>
  <actuator>
    <position name="finger_l_act" joint="finger_l_jnt" kp="300" ctrlrange="0 {FINGER_MAX}"/>
    <position name="finger_r_act" joint="finger_r_jnt" kp="300" ctrlrange="0 {FINGER_MAX}"/>
  </actuator>
</mujoco>"""
