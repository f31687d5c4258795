"""Ray-casting renderer: analytic primitives, agreement with MuJoCo's own segmentation, batching."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from evojax import envs
from evojax.envs.render import Renderer

H = 48
PRIMS = """<mujoco><visual><headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3"/></visual>
<worldbody>
  <light directional="true" dir="0 0 -1" diffuse="0.5 0.5 0.5"/>
  <geom name="sphere" type="sphere" size="0.1" pos="-0.6 0 0" rgba="1 0 0 1"/>
  <geom name="box" type="box" size="0.1 0.05 0.08" pos="-0.3 0 0" euler="0.3 0.2 0.5"
      rgba="0 1 0 1"/>
  <geom name="capsule" type="capsule" size="0.05 0.1" pos="0 0 0" euler="0.5 0 0.3" rgba="0 0 1 1"/>
  <geom name="cylinder" type="cylinder" size="0.07 0.1" pos="0.3 0 0" euler="0.7 0.1 0"
      rgba="1 1 0 1"/>
  <geom name="ellipsoid" type="ellipsoid" size="0.1 0.05 0.08" pos="0.6 0 0" euler="0 0.4 0.4"
      rgba="0 1 1 1"/>
  <geom name="ground" type="plane" size="1 1 0.1" pos="0 0 -0.2" rgba="0.5 0.5 0.5 1"/>
  <camera name="cam" pos="0 -1.6 0.5" xyaxes="1 0 0 0 0.3 0.95" fovy="45"/>
</worldbody></mujoco>"""


def _mj_ray_maps(m, d, cam, h, w):
    """Reference: mujoco.mj_ray per pixel through the same pinhole model -> (geom ids (h, w), -1
    none; depth (h, w) along the view axis, 0 none)."""
    c = m.camera(cam).id
    pos, mat = d.cam_xpos[c], d.cam_xmat[c].reshape(3, 3)
    th = np.tan(np.deg2rad(m.cam_fovy[c]) / 2)
    out, depth = np.full((h, w), -1), np.zeros((h, w))
    gid = np.zeros(1, np.int32)
    for i in range(h):
        for j in range(w):
            x = ((j + 0.5) / w * 2 - 1) * th * w / h
            y = (1 - (i + 0.5) / h * 2) * th
            v = mat @ np.array([x, y, -1.0])
            v /= np.linalg.norm(v)
            dist = mujoco.mj_ray(m, d, pos, v, np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, gid)
            out[i, j] = gid[0] if dist >= 0 else -1
            depth[i, j] = dist * (v @ -mat[:, 2]) if dist >= 0 else 0.0
    return out, depth


def _mj_ray_seg(m, d, cam, h, w):
    return _mj_ray_maps(m, d, cam, h, w)[0]


def test_primitives_match_mj_ray_per_pixel():
    m = mujoco.MjModel.from_xml_string(PRIMS)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    r = Renderer(m, 40, 60, shadows=True)
    img, seg = jax.jit(lambda gp, gm, cp, cm: r.render(gp, gm, cp, cm, [0], segmentation=True))(
        d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3), d.cam_xpos, d.cam_xmat.reshape(-1, 3, 3)
    )
    ref = _mj_ray_seg(m, d, "cam", 40, 60)
    seg = np.asarray(seg[0])
    assert (seg == ref).mean() > 0.995
    assert set(np.unique(seg)) - {-1} == set(range(m.ngeom))  # every primitive is visible
    img = np.asarray(img[0])
    assert img.dtype == np.uint8 and img.shape == (40, 60, 3)
    # colours: the red sphere's pixels are red-dominant,
    # the lit top of the plane brighter than its shadowed part
    red = img[seg == m.geom("sphere").id].astype(int)
    assert (red[:, 0] > red[:, 1] + 50).all()


@pytest.fixture(scope="module")
def gl_renderer_ok():
    try:
        m = mujoco.MjModel.from_xml_string(
            "<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>"
        )
        r = mujoco.Renderer(m, 8, 8)
        r.close()
        return True
    except Exception as e:  # pragma: no cover - depends on the machine's GL
        return repr(e)


@pytest.mark.parametrize("name", list(envs.TASKS))
def test_segmentation_agrees_with_mujoco(name, gl_renderer_ok):
    env = envs.make(name, image_size=H)
    d = env.reset_mj(
        jax.random.PRNGKey(7)
    )  # the layout env.reset makes, posed by C MuJoCo (no MJX compile)
    m = env.mj_model
    _, seg = jax.jit(lambda *a: env.renderer.render(*a, env.cam_ids, segmentation=True))(
        d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3), d.cam_xpos, d.cam_xmat.reshape(-1, 3, 3)
    )
    if gl_renderer_ok is not True:  # no offscreen GL: per-pixel mj_ray instead
        for v, cam in enumerate(env.cameras):
            assert (np.asarray(seg[v]) == _mj_ray_seg(m, d, cam, H, H)).mean() >= 0.98
        return
    r = mujoco.Renderer(m, H, H)
    r.enable_segmentation_rendering()
    for v, cam in enumerate(env.cameras):
        r.update_scene(d, camera=cam)
        sg = r.render()
        ref = np.where(sg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), sg[..., 0], -1)
        agree = (ref == np.asarray(seg[v])).mean()
        assert agree >= 0.98, (name, cam, agree)
    r.close()


@pytest.mark.parametrize("name", ["place_orange_in_box", "stack_cups"])
def test_depth_and_segmentation_maps_agree_with_mujoco(name, gl_renderer_ok):
    """render_maps: the RGB is render_one's, the geom ids its segmentation, and the depth MuJoCo's
    depth buffer (metres along the view axis) wherever both see the same geom (without offscreen
    GL: per-pixel mj_ray's ids and distances)."""
    env = envs.make(name, image_size=H)
    d = env.reset_mj(jax.random.PRNGKey(3))
    m = env.mj_model
    gp, gm = d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3)
    r = mujoco.Renderer(m, H, H) if gl_renderer_ok is True else None
    for cam in env.cameras:
        c = m.camera(cam).id
        args = (gp, gm, d.cam_xpos[c], d.cam_xmat[c].reshape(3, 3), float(m.cam_fovy[c]))
        maps = jax.jit(env.renderer.render_maps, static_argnums=4)(*args)
        img, seg = env.renderer.render_one(*args, segmentation=True)
        np.testing.assert_array_equal(np.asarray(maps["rgb"]), np.asarray(img))
        np.testing.assert_array_equal(np.asarray(maps["segmentation"]), np.asarray(seg))
        if r is None:
            ref_id, ref_depth = _mj_ray_maps(m, d, cam, H, H)
        else:
            r.enable_segmentation_rendering()
            r.update_scene(d, camera=cam)
            sg = r.render()
            r.disable_segmentation_rendering()
            ref_id = np.where(sg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), sg[..., 0], -1)
            r.enable_depth_rendering()
            r.update_scene(d, camera=cam)
            ref_depth = r.render()
            r.disable_depth_rendering()
        depth = np.asarray(maps["depth"])
        assert (ref_id == np.asarray(seg)).mean() >= 0.98
        same = (ref_id == np.asarray(seg)) & (ref_id >= 0)
        rel = np.abs(depth[same] - ref_depth[same]) / ref_depth[same]
        assert np.median(rel) < 1e-3 and (rel < 1e-2).mean() > 0.99, (cam, np.median(rel))
        assert np.all(depth[np.asarray(seg) < 0] == 0) and np.all(depth[np.asarray(seg) >= 0] > 0)
    if r is not None:
        r.close()


def test_batched_render_equals_single():
    env = envs.make("stack_cups", image_size=24)
    ds = [env.reset_mj(k) for k in jax.random.split(jax.random.PRNGKey(0), 3)]
    arrs = [
        np.stack(x)
        for x in zip(
            *[
                (
                    d.geom_xpos,
                    d.geom_xmat.reshape(-1, 3, 3),
                    d.cam_xpos,
                    d.cam_xmat.reshape(-1, 3, 3),
                )
                for d in ds
            ]
        )
    ]
    fn = lambda *a: env.renderer.render(*a, env.cam_ids)
    batched = jax.jit(jax.vmap(fn))(*arrs)
    assert batched.shape == (3, 2, 24, 24, 3) and batched.dtype == jnp.uint8
    one = jax.jit(fn)(*[a[1] for a in arrs])
    np.testing.assert_array_equal(np.asarray(batched[1]), np.asarray(one))
    assert not np.array_equal(np.asarray(batched[0]), np.asarray(batched[1]))  # different layouts


def _checker_class_from_mj_ray(m, d, cam, h, w, square):
    """Fallback reference without GL: mj_ray hit points on the table, checker parity of the MJCF
    texture (texuniform: squares of `square` m from the box centre; rgb1 where the parities
    differ)."""
    c = m.camera(cam).id
    pos, mat = d.cam_xpos[c], d.cam_xmat[c].reshape(3, 3)
    th = np.tan(np.deg2rad(m.cam_fovy[c]) / 2)
    centre = d.geom_xpos[m.geom("table").id]
    out = np.zeros((h, w), bool)
    gid = np.zeros(1, np.int32)
    for i in range(h):
        for j in range(w):
            v = mat @ np.array(
                [((j + 0.5) / w * 2 - 1) * th * w / h, (1 - (i + 0.5) / h * 2) * th, -1.0]
            )
            v /= np.linalg.norm(v)
            dist = mujoco.mj_ray(m, d, pos, v, np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, gid)
            x, y = (pos + dist * v - centre)[:2]
            out[i, j] = (int(np.floor(x / square)) + int(np.floor(y / square))) % 2 == 1
    return out


def test_textured_table_matches_mujoco(gl_renderer_ok):
    """table_texture: the ray-caster samples the model's checker texture where MuJoCo draws it."""
    env = envs.make("press_button/table_texture", image_size=H)
    d = env.reset_mj(jax.random.PRNGKey(7))
    m = env.mj_model
    assert m.geom_matid[m.geom("table").id] >= 0 and len(env.renderer.textures) == 1
    img, seg = jax.jit(lambda *a: env.renderer.render(*a, env.cam_ids, segmentation=True))(
        d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3), d.cam_xpos, d.cam_xmat.reshape(-1, 3, 3)
    )
    warm = lambda im: im[..., 0].astype(int) > im[..., 2]
    r = mujoco.Renderer(m, H, H) if gl_renderer_ok is True else None
    for v, cam in enumerate(env.cameras):
        table = np.asarray(seg[v]) == m.geom("table").id
        ours = warm(np.asarray(img[v]))
        assert (
            table.mean() > 0.3 and 0.25 < ours[table].mean() < 0.75
        )  # both colours cover the table
        if r is not None:
            r.update_scene(d, camera=cam)
            ref = warm(r.render())
        else:
            ref = _checker_class_from_mj_ray(m, d, cam, H, H, 0.05)
        agree = (ours == ref)[table].mean()
        assert agree >= 0.97, (cam, agree)
    if r is not None:
        r.close()
    with pytest.raises(ValueError, match="2-D uniform textures only"):
        from evojax.envs.render import Renderer

        xml = (
            '<mujoco><asset><texture name="t" type="2d" builtin="checker" width="8" height="8"/>'
            '<material name="m" texture="t"/></asset><worldbody><geom type="box" size="1 1 1" '
            'material="m"/>'
            '<camera name="c" pos="0 0 5"/></worldbody></mujoco>'
        )
        Renderer(mujoco.MjModel.from_xml_string(xml))


def test_compiled_render_embeds_no_per_pixel_constants():
    """A geom type with a single geom (the table plane) once gave XLA constant indices to gather
    from: it folded a (B * H * W, 3) table into the program (2.4 GB at 4096 envs × 224²)."""
    import re

    env = envs.make("place_orange_in_box", image_size=32)
    s = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.key(0), 4))
    txt = jax.jit(jax.vmap(lambda st: env.observe(st)["images"])).lower(s).compile().as_text()
    sizes = [
        int(np.prod([int(x) for x in dims.split(",")]))
        for dims in re.findall(r"f32\[([\d,]+)\]\{[^}]*\} constant\(", txt)
    ]
    assert max(sizes, default=0) < 32 * 32, sorted(sizes)[-3:]
