"""MJX's Warp renderer as the optional batched backend (evojax.envs.warp_render),
on Warp's CPU device.

Geometry must agree with the pure-JAX ray caster (per-pixel geom ids), cameras come in env.cameras
order, and the rollout runs with renderer='warp' inside its jitted scan."""

import jax
import numpy as np
import pytest

from evojax import envs
from evojax.envs import warp_render
from evojax.envs.render import SKY
from evojax.evaluation.mjx_rollout import expert_policy, make_rollout

pytest.importorskip("warp", reason="warp-lang is in requirements/test.txt")


@pytest.mark.parametrize("task", ["place_orange_in_box", "stack_cups", "press_button"])
def test_warp_segmentation_agrees_with_the_ray_caster(task):
    env = envs.make(task, image_size=40)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), 2))
    r = warp_render.WarpRenderer(env, num_envs=2)
    img, seg = jax.jit(lambda d: r.render(d, segmentation=True))(s.data)
    img, seg = np.asarray(img), np.asarray(seg)
    assert img.shape == (2, len(env.cameras), 40, 40, 3) and img.dtype == np.uint8
    _, ref = jax.jit(jax.vmap(lambda d: env.render(d, segmentation=True)))(s.data)
    ref = np.asarray(ref)
    for v in range(len(env.cameras)):
        agree = (seg[:, v] == ref[:, v]).mean()
        assert agree >= 0.98, (task, env.cameras[v], agree)
    sky = seg == -1
    assert (
        sky.any() and np.abs(img[sky].astype(int) - np.round(SKY * 255)).max() <= 1
    )  # background colour
    assert (img[~sky].std(0) > 5).all()  # lit geometry, not a flat fill
    assert not np.array_equal(img[:, 0], img[:, 1])  # external and wrist views differ


def test_warp_cameras_follow_env_camera_order():
    env = envs.make("press_button", image_size=24)
    flipped = envs.make("press_button", image_size=24, cameras=tuple(reversed(env.cameras)))
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 1))
    a = np.asarray(warp_render.WarpRenderer(env, 1).render(s.data))
    b = np.asarray(warp_render.WarpRenderer(flipped, 1).render(s.data))
    np.testing.assert_array_equal(a[:, ::-1], b)


def test_rollout_with_the_warp_renderer():
    env = envs.make("press_button", image_size=24)
    policy, init = expert_policy(env)
    runs = {
        r: make_rollout(
            env, policy, init, num_envs=2, execute_steps=1, max_steps=40, video_envs=1, renderer=r
        )(jax.random.key(5))
        for r in ("jax", "warp")
    }
    (ok_j, len_j, fr_j, _), (ok_w, len_w, fr_w, _) = runs["jax"], runs["warp"]
    np.testing.assert_array_equal(ok_j, ok_w)
    np.testing.assert_array_equal(len_j, len_w)
    assert fr_w.shape == fr_j.shape and fr_w.dtype == np.uint8
    with pytest.raises(ValueError, match="renderer must be 'jax' or 'warp'"):
        make_rollout(env, policy, init, num_envs=2, execute_steps=1, renderer="gl")


def test_warp_renderer_errors():
    env = envs.make("press_button", image_size=16)
    r = warp_render.WarpRenderer(env, num_envs=2)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 1))
    with pytest.raises(ValueError, match="made for 2 envs, got a batch of 1"):
        r.render(s.data)


def test_missing_warp_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(warp_render, "warp_available", lambda: False)
    with pytest.raises(ImportError, match="pip install warp-lang"):
        warp_render.WarpRenderer(envs.make("press_button", image_size=16), num_envs=1)
