"""MJX's Warp renderer (MuJoCo Warp's BVH ray tracer, `mjx.render`) as an optional batched backend.

    # needs `pip install warp-lang` (CUDA GPUs, or its CPU backend)
    r = WarpRenderer(env, num_envs=B)
    images = r.render(states.data)  # (B, V, H, W, 3) uint8, env.cameras order
    # + (B, V, H, W) int32 geom ids, -1 background:
    images, seg = r.render(states.data, segmentation=True)

The env's physics stays MJX's JAX implementation; each call rebuilds Warp-side data from the batch's
qpos and mocap poses (`mjx.forward` with impl='warp'), refits the render context's BVH and renders
every camera of every env at once. Warp fixes the number of worlds when the context is made, so one
renderer serves batches of exactly `num_envs`. Shading is MuJoCo Warp's
(its lights, ambient, optional shadows), not the pure-JAX ray caster's, so pictures differ in tone;
geometry agrees (tests/test_envs_warp.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from evojax.envs.render import SKY


def warp_renderer(env, num_envs: int) -> WarpRenderer:
    """The env's WarpRenderer for batches of `num_envs`, made once and kept on the env: Warp frees a
    render context with its Python object, and a compiled rollout can still be running after the
    function that built it is gone."""
    cache = env.__dict__.setdefault("_warp_renderers", {})
    if num_envs not in cache:
        cache[num_envs] = WarpRenderer(env, num_envs)
    return cache[num_envs]


def warp_available() -> bool:
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


class WarpRenderer:
    """Renders B = `num_envs` envs' cameras (`env.cam_ids`) at the env's image size with MJX's Warp
    backend."""

    def __init__(self, env, num_envs: int, shadows: bool | None = None, background=None):
        if not warp_available():
            raise ImportError(
                "the Warp renderer needs NVIDIA Warp: pip install warp-lang "
                "(MJX's Warp backend; runs on CUDA GPUs and on CPU)"
            )
        m = env.mj_model
        self.env, self.num_envs = env, int(num_envs)
        self.h, self.w = env.renderer.h, env.renderer.w
        self.cam_ids = [int(c) for c in np.asarray(env.cam_ids)]
        self.model = mjx.put_model(m, impl="warp")
        self._template = mjx.make_data(m, impl="warp")
        shadows = env.renderer.shadows if shadows is None else shadows
        background = SKY if background is None else background  # the ray caster's sky
        self.ctx = mjx.create_render_context(
            m,
            nworld=self.num_envs,
            cam_res=(self.w, self.h),
            render_rgb=True,
            render_depth=False,
            render_seg=True,
            cam_active=[i in self.cam_ids for i in range(m.ncam)],
            use_shadows=bool(shadows),
            background_color=tuple(float(x) for x in background) + (1.0,),
        )
        self._pytree = self.ctx.pytree()
        # packed buffers hold the active cameras in model order;
        # env.cameras may list them differently
        active = sorted(self.cam_ids)
        self._order = [active.index(c) for c in self.cam_ids]

    def _warp_data(self, data):
        """JAX-impl mjx.Data of B envs -> Warp-impl data with the same kinematics, BVH refit."""
        from mujoco.mjx.warp import bvh

        t = self._template
        dw = jax.vmap(lambda q, mp, mq: t.replace(qpos=q, mocap_pos=mp, mocap_quat=mq))(
            data.qpos, data.mocap_pos, data.mocap_quat
        )
        dw = jax.vmap(lambda d: mjx.forward(self.model, d))(dw)
        return bvh.refit_bvh(self.model, dw, self._pytree)

    def _unpack(self, packed, channels: int):
        b, n = packed.shape[0], len(self.cam_ids)
        x = packed.reshape(b, n, self.h, self.w, *([channels] if channels else []))
        return x[:, jnp.asarray(self._order)]

    def render(self, data, segmentation: bool = False):
        """data: JAX-impl mjx.Data batched over B = num_envs
        -> (B, V, H, W, 3) uint8 [, (B, V, H, W) int32]."""
        b = data.qpos.shape[0]
        if b != self.num_envs:
            raise ValueError(f"WarpRenderer was made for {self.num_envs} envs, got a batch of {b}")
        dw = self._warp_data(data)
        if segmentation:
            rgb, _, seg, _ = mjx.render_with_segmentation(self.model, dw, self._pytree)
        else:
            rgb, _, _ = mjx.render(self.model, dw, self._pytree)
        # one uint32 per pixel, 0xAARRGGBB: bytes B, G, R, A in memory order
        px = jax.lax.bitcast_convert_type(rgb.astype(jnp.uint32), jnp.uint8)  # (B, P, 4)
        images = self._unpack(px[..., 2::-1], 3)
        if not segmentation:
            return images
        return images, self._unpack(seg[..., 0].astype(jnp.int32), 0)  # (id, object type) per pixel

    def observe(self, states) -> dict:
        """env.observe for a batch of B states with Warp-rendered images."""
        return {
            "images": self.render(states.data),
            "state": jax.vmap(self.env.state_vector)(states.data, states.params),
            "instruction": states.params["instruction"],
        }
