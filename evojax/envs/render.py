"""Batched renderer in pure JAX (RGB, and for pretraining depth and per-pixel geom ids): ray casting
against a model's primitive geoms from MJX state.

Draws geoms of group < 3 with alpha > 0 (MuJoCo's default visible groups), types plane
(finite when its size is non-zero), sphere, capsule, ellipsoid, cylinder and box. Shading: geom
colour × (ambient + Lambert from the model's lights + the headlight), optional hard shadows from
directional lights. Reads only `geom_xpos (ngeom, 3)`, `geom_xmat (ngeom, 3, 3)`,
`cam_xpos (ncam, 3)`, `cam_xmat (ncam, 3, 3)`, so it runs on anything JAX runs on and `vmap`s over
environments; cameras are vmapped inside.

Pixel convention matches `mujoco.Renderer`: row 0 is the top of the image, the camera looks along
its -z, +y is up, vertical field of view `cam_fovy`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_EPS = 1e-6
_INF = jnp.inf
SKY = np.array([0.62, 0.70, 0.80], np.float32)


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _first_positive(t0, t1):
    """Smallest root > eps of a pair (t0 <= t1), else inf."""
    return jnp.where(t0 > _EPS, t0, jnp.where(t1 > _EPS, t1, _INF))


def _sphere(o, d, r, center_z=0.0):
    """o, d (P, G, 3) local; r (G,). Returns t (P, G), local normal (P, G, 3)."""
    oz = o[..., 2] - center_z
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1] + oz * d[..., 2]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 + oz**2 - r**2
    disc = b * b - c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t = jnp.where(disc >= 0, _first_positive(-b - sq, -b + sq), _INF)
    p = o + t[..., None] * d
    n = jnp.stack([p[..., 0], p[..., 1], p[..., 2] - center_z], -1) / r[..., None]
    return t, n


def _ellipsoid(o, d, s):
    """s (G, 3) semi-axes."""
    os_, ds = o / s, d / s
    a = _dot(ds, ds)
    b = _dot(os_, ds)
    c = _dot(os_, os_) - 1.0
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t = jnp.where(disc >= 0, _first_positive((-b - sq) / a, (-b + sq) / a), _INF)
    p = o + t[..., None] * d
    return t, p / (s * s)


def _side(o, d, r, h):
    """Infinite-cylinder side clipped to |z| <= h: t (P, G), normal."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r**2
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.where(a > 1e-12, a, 1.0)
    t0, t1 = (-b - sq) / a_safe, (-b + sq) / a_safe
    ok = (disc >= 0) & (a > 1e-12)
    z0, z1 = o[..., 2] + t0 * d[..., 2], o[..., 2] + t1 * d[..., 2]
    t0 = jnp.where(ok & (jnp.abs(z0) <= h) & (t0 > _EPS), t0, _INF)
    t1 = jnp.where(ok & (jnp.abs(z1) <= h) & (t1 > _EPS), t1, _INF)
    t = jnp.minimum(t0, t1)
    p = o + t[..., None] * d
    n = jnp.stack([p[..., 0], p[..., 1], jnp.zeros_like(t)], -1) / r[..., None]
    return t, n


def _cylinder(o, d, s):
    r, h = s[:, 0], s[:, 1]
    t, n = _side(o, d, r, h)
    dz = jnp.where(jnp.abs(d[..., 2]) > 1e-12, d[..., 2], 1e-12)
    for sgn in (1.0, -1.0):
        tc = (sgn * h - o[..., 2]) / dz
        x, y = o[..., 0] + tc * d[..., 0], o[..., 1] + tc * d[..., 1]
        tc = jnp.where((tc > _EPS) & (x * x + y * y <= r * r), tc, _INF)
        better = tc < t
        t = jnp.where(better, tc, t)
        n = jnp.where(better[..., None], jnp.array([0.0, 0.0, sgn]), n)
    return t, n


def _capsule(o, d, s):
    r, h = s[:, 0], s[:, 1]
    t, n = _side(o, d, r, h)
    for sgn in (1.0, -1.0):
        tc, nc = _sphere(o, d, r, center_z=sgn * h)
        better = tc < t
        t = jnp.where(better, tc, t)
        n = jnp.where(better[..., None], nc, n)
    return t, n


def _box(o, d, s):
    dsafe = jnp.where(jnp.abs(d) > 1e-12, d, 1e-12)
    t1 = (-s - o) / dsafe
    t2 = (s - o) / dsafe
    tlo = jnp.minimum(t1, t2)
    thi = jnp.maximum(t1, t2)
    tmin = jnp.max(tlo, -1)
    tmax = jnp.min(thi, -1)
    hit = (tmax >= tmin) & (tmax > _EPS)
    t = jnp.where(hit, jnp.where(tmin > _EPS, tmin, tmax), _INF)
    axis = jnp.argmax(tlo, -1)
    n = jax.nn.one_hot(axis, 3) * -jnp.sign(dsafe)
    return t, n


def _plane(o, d, s):
    dz = jnp.where(jnp.abs(d[..., 2]) > 1e-12, d[..., 2], 1e-12)
    t = -o[..., 2] / dz
    x, y = o[..., 0] + t * d[..., 0], o[..., 1] + t * d[..., 1]
    inside = ((s[:, 0] <= 0) | (jnp.abs(x) <= s[:, 0])) & ((s[:, 1] <= 0) | (jnp.abs(y) <= s[:, 1]))
    t = jnp.where((t > _EPS) & inside, t, _INF)
    n = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), o.shape)
    return t, n


_FUNCS = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): _plane,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): lambda o, d, s: _sphere(o, d, s[:, 0]),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): _capsule,
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): _ellipsoid,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): _cylinder,
    int(mujoco.mjtGeom.mjGEOM_BOX): _box,
}


class Renderer:
    """Ray-casting renderer for one model. Geometry arrays come from MJX data at call time.

    m: mujoco.MjModel (sizes, types, colours, lights, camera fovy are taken from it once).
    """

    def __init__(
        self,
        m: mujoco.MjModel,
        height: int = 64,
        width: int = 64,
        shadows: bool = True,
        geom_rgba: np.ndarray | None = None,
    ):
        self.h, self.w, self.shadows = height, width, shadows
        vis = [i for i in range(m.ngeom) if m.geom_group[i] < 3 and m.geom_rgba[i, 3] > 0]
        unsupported = {int(m.geom_type[i]) for i in vis} - set(_FUNCS)
        if unsupported:
            raise ValueError(f"geom types {unsupported} not supported by the ray-caster")
        self.groups = []  # (type, model geom ids (np), sizes (G, 3))
        for typ in _FUNCS:
            ids = np.array([i for i in vis if m.geom_type[i] == typ], np.int32)
            if len(ids):
                self.groups.append((typ, ids, jnp.asarray(m.geom_size[ids], jnp.float32)))
        rgba = np.asarray(m.geom_rgba if geom_rgba is None else geom_rgba, np.float32)
        self.rgb = jnp.asarray(rgba[:, :3])
        self.textures = self._textures(m, vis)
        self.cam_fovy = np.asarray(m.cam_fovy, np.float32)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        on = m.light_active.astype(bool) if hasattr(m, "light_active") else np.ones(m.nlight, bool)
        # MuJoCo lights all live in the worldbody here: their world directions are static.
        # (L, 3) direction the light travels
        self.light_dir = jnp.asarray(d.light_xdir[on], jnp.float32)
        self.light_diffuse = jnp.asarray(m.light_diffuse[on], jnp.float32)
        self.light_shadow = np.asarray(m.light_castshadow[on], bool)
        self.ambient = jnp.asarray(
            m.vis.headlight.ambient + m.light_ambient[on].sum(0), jnp.float32
        )
        self.head_diffuse = jnp.asarray(m.vis.headlight.diffuse, jnp.float32)

    @staticmethod
    def _textures(m, vis):
        """[(geom id, texture (H, W, 3) float in [0, 1] times the material colour, texrepeat (2,))]
        for visible box geoms whose material carries a 2-D RGB texture with uniform mapping."""
        out = []
        for g in vis:
            mat = int(m.geom_matid[g])
            if mat < 0:
                continue
            tid = int(
                np.asarray(m.mat_texid[mat]).reshape(-1)[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)]
            )
            if tid < 0:
                continue
            name = m.geom(g).name
            if (
                int(m.tex_type[tid]) != int(mujoco.mjtTexture.mjTEXTURE_2D)
                or not bool(m.mat_texuniform[mat])
                or int(m.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_BOX)
            ):
                raise ValueError(
                    f"geom {name!r}: the ray-caster textures boxes with 2-D uniform textures only"
                )
            h, w, c = int(m.tex_height[tid]), int(m.tex_width[tid]), int(m.tex_nchannel[tid])
            adr = int(m.tex_adr[tid])
            img = (
                np.asarray(m.tex_data[adr : adr + h * w * c], np.float32).reshape(h, w, c)[..., :3]
                / 255.0
            )
            out.append(
                (
                    g,
                    jnp.asarray(img * m.mat_rgba[mat, :3]),
                    np.asarray(m.mat_texrepeat[mat], np.float32),
                )
            )
        return out

    def _texture_colour(self, base, gid, p, gpos, gmat):
        """Textured boxes' colour at world points p (P, 3): MuJoCo's uniform 2-D mapping of the
        faces seen along the box's z axis, one texture tile per 2 / texrepeat metres of box-local x,
        y, from the box centre (checked against mujoco.Renderer: tests/test_envs_render.py)."""
        for g, img, rep in self.textures:
            h, w = img.shape[:2]
            local = (p - gpos[g]) @ gmat[g]
            u = jnp.mod(local[:, 0] * rep[0] / 2, 1.0)
            v = jnp.mod(local[:, 1] * rep[1] / 2, 1.0)
            # texture rows run against +v
            row = jnp.clip(((1.0 - v) * h).astype(jnp.int32), 0, h - 1)
            col = img[row, jnp.clip((u * w).astype(jnp.int32), 0, w - 1)]
            base = jnp.where((gid == g)[:, None], col, base)
        return base

    # rays: o (P, 3), d (P, 3) unit, world frame
    def _cast(self, o, d, gpos, gmat, normals: bool = True):
        """Nearest hit: t (P,), geom id (P,) (-1 none), world normal (P, 3)."""
        P = o.shape[0]
        best_t = jnp.full((P,), _INF)
        best_id = jnp.full((P,), -1, jnp.int32)
        best_n = jnp.zeros((P, 3))
        for typ, ids, size in self.groups:
            pos, mat = gpos[ids], gmat[ids]  # (G, 3), (G, 3, 3)
            rel = o[:, None, :] - pos[None]
            ol = jnp.einsum("pgi,gij->pgj", rel, mat)  # R^T (o - p)
            dl = jnp.einsum("pi,gij->pgj", d, mat)
            t, nl = _FUNCS[typ](ol, dl, size)
            if (
                len(ids) == 1
            ):  # no argmin/gather: with constant indices XLA folds a (P, 3) table into the program
                tk, gk = t[:, 0], jnp.full((P,), int(ids[0]), jnp.int32)
                nw = nl[:, 0] @ mat[0].T if normals else None
            else:
                k = jnp.argmin(t, -1)
                tk, gk = jnp.take_along_axis(t, k[:, None], -1)[:, 0], jnp.asarray(ids)[k]
                if normals:
                    nk = jnp.take_along_axis(nl, k[:, None, None], 1)[:, 0]
                    nw = jnp.einsum("pij,pj->pi", mat[k], nk)
            better = tk < best_t
            best_t = jnp.where(better, tk, best_t)
            best_id = jnp.where(better, gk, best_id)
            if normals:
                best_n = jnp.where(better[:, None], nw, best_n)
        return best_t, best_id, best_n

    def rays(self, cam_pos, cam_mat, fovy):
        """Camera rays (H*W, 3) origins and unit directions."""
        th = np.tan(np.deg2rad(fovy) / 2)
        aspect = self.w / self.h
        xs = ((jnp.arange(self.w) + 0.5) / self.w * 2 - 1) * th * aspect
        ys = (1 - (jnp.arange(self.h) + 0.5) / self.h * 2) * th
        X, Y = jnp.meshgrid(xs, ys)
        dc = jnp.stack([X, Y, -jnp.ones_like(X)], -1).reshape(-1, 3)
        dw = dc @ cam_mat.T
        dw = dw / jnp.linalg.norm(dw, axis=-1, keepdims=True)
        return jnp.broadcast_to(cam_pos, dw.shape), dw

    def _shade(self, gpos, gmat, cam_pos, cam_mat, fovy, rgb=None):
        """One camera: (H·W, 3) float colours in [0, 1], (H·W,) int32 geom ids (-1: background),
        (H·W,) float32 depth (distance along the camera's view axis, 0 on the background)."""
        o, d = self.rays(cam_pos, cam_mat, fovy)
        t, gid, n = self._cast(o, d, gpos, gmat)
        hit = gid >= 0
        n = jnp.where((_dot(n, d) > 0)[:, None], -n, n)
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
        p = o + jnp.where(hit, t, 0.0)[:, None] * d
        rgb = self.rgb if rgb is None else rgb
        base = self._texture_colour(rgb[jnp.maximum(gid, 0)], gid, p, gpos, gmat)
        light = (
            jnp.broadcast_to(self.ambient, base.shape)
            + self.head_diffuse * jnp.abs(_dot(n, d))[:, None]
        )
        for li in range(self.light_dir.shape[0]):
            ldir = self.light_dir[li]
            lam = jnp.maximum(-_dot(n, ldir[None]), 0.0)
            if self.shadows and self.light_shadow[li]:
                so = p + 1e-3 * n
                st, _, _ = self._cast(
                    so, jnp.broadcast_to(-ldir, so.shape), gpos, gmat, normals=False
                )
                lam = lam * (st == _INF)
            light = light + lam[:, None] * self.light_diffuse[li]
        col = jnp.where(hit[:, None], jnp.clip(base * light, 0, 1), SKY)
        depth = jnp.where(hit, t * (d @ -cam_mat[:, 2]), 0.0).astype(jnp.float32)
        return col, gid, depth

    def render_one(self, gpos, gmat, cam_pos, cam_mat, fovy, segmentation=False, rgb=None):
        """One camera: (H, W, 3) uint8 [, (H, W) int32 geom ids, -1 background].
        rgb: (ngeom, 3) geom colours in place of the model's (None: the model's)."""
        col, gid, _ = self._shade(gpos, gmat, cam_pos, cam_mat, fovy, rgb)
        img = (col * 255 + 0.5).astype(jnp.uint8).reshape(self.h, self.w, 3)
        if segmentation:
            return img, gid.reshape(self.h, self.w)
        return img

    def render_maps(self, gpos, gmat, cam_pos, cam_mat, fovy, rgb=None) -> dict:
        """One camera's pictures: {'rgb': (H, W, 3) uint8 (as render_one), 'depth': (H, W) float32
        metres along the view axis (0: no geom, the sky), 'segmentation': (H, W) int32 geom ids
        (-1: none)}; cam_pos (3,), cam_mat (3, 3) may be any pose, not only the model's cameras."""
        col, gid, depth = self._shade(gpos, gmat, cam_pos, cam_mat, fovy, rgb)
        return {
            "rgb": (col * 255 + 0.5).astype(jnp.uint8).reshape(self.h, self.w, 3),
            "depth": depth.reshape(self.h, self.w),
            "segmentation": gid.reshape(self.h, self.w),
        }

    def render(
        self, geom_xpos, geom_xmat, cam_xpos, cam_xmat, cam_ids, segmentation=False, rgb=None
    ):
        """All `cam_ids` (static ints) of one env: (V, H, W, 3) uint8 [, (V, H, W) int32].
        rgb: (ngeom, 3) geom colours in place of the model's (None: the model's)."""
        outs = [
            self.render_one(
                geom_xpos,
                geom_xmat,
                cam_xpos[c],
                cam_xmat[c],
                float(self.cam_fovy[c]),
                segmentation,
                rgb,
            )
            for c in np.asarray(cam_ids).tolist()
        ]
        if segmentation:
            return jnp.stack([a for a, _ in outs]), jnp.stack([b for _, b in outs])
        return jnp.stack(outs)

    def render_cameras(self, data, cam_ids, segmentation=False, rgb=None):
        """From an mjx.Data (one env)."""
        return self.render(
            data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat, cam_ids, segmentation, rgb
        )
