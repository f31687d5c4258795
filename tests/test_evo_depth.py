"""The composed policy: full-size shapes/counts, Evo-1 variant, loss and sampler behaviour, bad
input."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn
from flax.core import meta

from evojax.models import evo_depth as ed


def count(tree) -> int:
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(meta.unbox(tree)))


def test_full_preset_param_count_and_output_shapes():
    cfg = ed.EvoDepthConfig.full()
    shapes = jax.eval_shape(lambda: ed.init_variables(cfg, jax.random.key(0), 2, 3, seq_len=1024))
    # the reference model has 864,768,304 parameters used in the forward pass, with DA3's pos_embed
    # at 37² + 1 = 1370 tokens; evojax stores it interpolated to the 36² + 1 = 1297 tokens of 504 px
    # (precomputed at conversion).
    assert count(shapes["params"]) == 864_768_304 - (1370 - 1297) * 768
    assert set(shapes["params"]) == {"vlm", "idem", "sem", "action_head"}
    assert count(shapes["buffers"]) == 1000 * 896 + 50 * 896
    model = ed.EvoDepth(cfg)
    args = ed.example_inputs(cfg, 2, 3, seq_len=1024)
    ctx, mask = jax.eval_shape(
        lambda v: model.apply(v, *args[:4], method=ed.EvoDepth.prefix), shapes
    )
    assert ctx.shape == (2, 1024, 896) and mask.shape == (2, 1024)
    obs = dict(
        images=args[0],
        image_mask=args[1],
        input_ids=args[2],
        attention_mask=args[3],
        state=args[4],
        action_mask=jnp.ones((2, 24), bool),
    )
    chunk = jax.eval_shape(
        lambda v: ed.sample_chunk(model, v, obs, jax.random.key(0)), meta.unbox(shapes)
    )
    assert chunk.shape == (2, 50, 24) and chunk.dtype == jnp.float32


def test_evo1_variant_has_no_depth_modules():
    cfg = ed.EvoDepthConfig.full(use_depth=False)
    shapes = jax.eval_shape(lambda: ed.init_variables(cfg, jax.random.key(0), 1, 3, seq_len=1024))
    assert set(shapes["params"]) == {"vlm", "action_head"}
    assert count(shapes["params"]) == 653_169_280 + 122_029_360


def _tiny_batch(cfg, b=2, seed=0):
    rng = np.random.default_rng(seed)
    images, image_mask, ids, attn, state, actions, _ = ed.example_inputs(cfg, b, 3)
    images = rng.integers(0, 256, images.shape, dtype=np.uint8)
    image_mask = np.array([[1, 1, 0], [1, 0, 0]][:b], bool)
    attn = np.asarray(attn).copy()
    attn[:, -4:] = False
    e = cfg.expert
    action_mask = np.ones(actions.shape, bool)
    action_mask[1, :, -1] = False
    return dict(
        images=jnp.asarray(images),
        image_mask=jnp.asarray(image_mask),
        input_ids=ids,
        attention_mask=jnp.asarray(attn),
        state=jnp.asarray(rng.uniform(-1, 1, (b, e.state_dim)), jnp.float32),
        actions=jnp.asarray(rng.uniform(-1, 1, actions.shape) * action_mask, jnp.float32),
        action_mask=jnp.asarray(action_mask),
    )


@pytest.fixture(scope="module")
def tiny():
    cfg = ed.EvoDepthConfig.tiny()
    variables = jax.jit(lambda k: meta.unbox(ed.init_variables(cfg, k, 2, 3)))(jax.random.key(0))
    return cfg, ed.EvoDepth(cfg), variables


@pytest.mark.slow  # the whole tiny model's gradient: its compile takes minutes on 2 cores
def test_loss_is_finite_differentiable_and_depends_on_depth(tiny):
    cfg, model, variables = tiny
    batch = _tiny_batch(cfg)
    loss_fn = jax.jit(lambda v, k: ed.policy_loss(model, v, batch, k)[0])
    loss, grads = jax.value_and_grad(loss_fn)(variables, jax.random.key(1))
    assert np.isfinite(loss) and loss > 0
    g = grads["params"]
    for name in ("vlm", "idem", "sem", "action_head"):
        assert count(g[name]) == count(variables["params"][name])
        assert max(float(jnp.abs(x).max()) for x in jax.tree_util.tree_leaves(g[name])) > 0, name
    # deterministic loss with fixed t and noise is reproducible and rng-independent
    t = jnp.array([0.3, 0.7])
    noise = jnp.asarray(
        np.random.default_rng(1).uniform(-1, 1, batch["actions"].shape), jnp.float32
    )
    fixed = jax.jit(
        lambda v, k: ed.policy_loss(model, v, batch, k, deterministic=True, t=t, noise=noise)
    )
    (l1, _), (l2, _) = fixed(variables, jax.random.key(2)), fixed(variables, jax.random.key(3))
    assert float(l1) == float(l2)


def test_sampler_matches_prefix_plus_expert(tiny):
    cfg, model, variables = tiny
    batch = _tiny_batch(cfg)
    obs = {k: batch[k] for k in ("images", "image_mask", "input_ids", "attention_mask", "state")}
    obs["action_mask"] = batch["action_mask"][:, 0]
    x0 = jnp.asarray(
        np.random.default_rng(2).uniform(-1, 1, (2, cfg.expert.action_dim)), jnp.float32
    )
    chunk = ed.sample_chunk(model, variables, obs, x0=x0, num_steps=4)
    assert chunk.shape == (2, cfg.expert.horizon, cfg.expert.per_action_dim)
    # manual Euler loop over the uncached full forward
    ctx, _ = model.apply(
        variables,
        obs["images"],
        obs["image_mask"],
        obs["input_ids"],
        obs["attention_mask"],
        method=ed.EvoDepth.prefix,
    )
    m = jnp.broadcast_to(
        obs["action_mask"][:, None, :], (2, cfg.expert.horizon, cfg.expert.per_action_dim)
    )
    x = x0
    for k in range(4):
        v = model.apply(
            variables,
            ctx,
            obs["state"],
            x.reshape(m.shape) * m,
            None,
            method=ed.EvoDepth.head,
            time_index=jnp.full((2,), int(1000 * k / 4)),
        )
        x = x + v / 4
    np.testing.assert_allclose(
        np.asarray(chunk).reshape(2, -1), np.asarray(x), rtol=1e-5, atol=1e-5
    )


def test_film_modulates_and_evo1_skips_it(tiny):
    cfg, model, variables = tiny
    batch = _tiny_batch(cfg)
    args = (batch["images"], batch["image_mask"], batch["input_ids"], batch["attention_mask"])
    ctx, _ = model.apply(variables, *args, method=ed.EvoDepth.prefix)
    evo1 = ed.EvoDepth(dataclasses.replace(cfg, use_depth=False))
    v1 = {
        "params": {k: variables["params"][k] for k in ("vlm", "action_head")},
        "buffers": variables["buffers"],
    }
    ctx1, _ = evo1.apply(v1, *args, method=ed.EvoDepth.prefix)
    assert ctx.shape == ctx1.shape and not np.allclose(ctx, ctx1)

    def parts(m, images, image_mask, ids, attn):
        from evojax.models.preprocess import preprocess_da3

        h = m.vlm(ed.vit_pixels(images, 56, jnp.float32), ids, attn, image_mask)
        return h, m.sem(m.idem(preprocess_da3(images, process_res=56)), image_mask)

    h, (gamma, beta) = model.apply(variables, *args, method=parts)
    np.testing.assert_allclose(ctx, h * gamma[:, None] + beta[:, None], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ctx1, h, rtol=1e-6, atol=1e-6)


def test_depth_ablations_remove_what_depth_adds(tiny):
    """depth_ablation 'skip_film' gives the LLM tokens unmodulated (the same prefix as the Evo-1
    model of the same weights); 'zero_features' modulates with SEM of zero IDEM features."""
    cfg, model, variables = tiny
    batch = _tiny_batch(cfg)
    args = (batch["images"], batch["image_mask"], batch["input_ids"], batch["attention_mask"])
    ctx, _ = model.apply(variables, *args, method=ed.EvoDepth.prefix)

    def run(ablation):
        m = ed.EvoDepth(dataclasses.replace(cfg, depth_ablation=ablation))
        return m.apply(variables, *args, method=ed.EvoDepth.prefix)[0]

    evo1 = ed.EvoDepth(dataclasses.replace(cfg, use_depth=False))
    v1 = {
        "params": {k: variables["params"][k] for k in ("vlm", "action_head")},
        "buffers": variables["buffers"],
    }
    ctx1, _ = evo1.apply(v1, *args, method=ed.EvoDepth.prefix)
    np.testing.assert_array_equal(run("skip_film"), ctx1)
    np.testing.assert_array_equal(run("none"), ctx)

    def zero_parts(m, images, image_mask, ids, attn):
        from evojax.models.preprocess import preprocess_da3

        h = m.vlm(ed.vit_pixels(images, 56, jnp.float32), ids, attn, image_mask)
        z = m.idem(preprocess_da3(images, process_res=56))
        return h, m.sem(jnp.zeros_like(z), image_mask)

    h, (gamma, beta) = model.apply(variables, *args, method=zero_parts)
    np.testing.assert_allclose(
        run("zero_features"), h * gamma[:, None] + beta[:, None], rtol=1e-6, atol=1e-6
    )
    assert not np.allclose(run("zero_features"), ctx)
    with pytest.raises(ValueError, match="depth_ablation must be one of"):
        dataclasses.replace(cfg, depth_ablation="half")


def _vit_inputs(cfg, variables, batch):
    """The pixels the InternViT tower receives in EvoDepth.prefix."""
    seen = []

    def record(next_fun, args, kwargs, context):
        if context.method_name == "__call__" and type(context.module).__name__ == "VLBackbone":
            seen.append(np.asarray(args[0]))
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
        ed.EvoDepth(cfg).apply(
            variables,
            batch["images"],
            batch["image_mask"],
            batch["input_ids"],
            batch["attention_mask"],
            method=ed.EvoDepth.prefix,
        )
    (pixels,) = seen
    return pixels


def test_vit_pixels_are_bf16_rounded_as_the_reference_unless_switched_off(tiny):
    """fp32 model: InternViT gets the normalized pixels rounded to bf16 (the reference casts them to
    bf16 whatever its dtype) by default, the exact fp32 pixels with vit_pixels_bf16=False."""
    from evojax.models.preprocess import preprocess_internvl

    cfg, _, variables = tiny
    assert cfg.backbone.vision.dtype == jnp.float32 and cfg.vit_pixels_bf16
    batch = _tiny_batch(cfg)
    exact = np.asarray(preprocess_internvl(batch["images"], size=cfg.backbone.vision.image_size))
    rounded = exact.astype(jnp.bfloat16).astype(np.float32)
    assert not np.array_equal(exact, rounded)
    by_default = _vit_inputs(cfg, variables, batch)
    assert by_default.dtype == np.float32
    np.testing.assert_array_equal(by_default.reshape(exact.shape), rounded)
    switched_off = _vit_inputs(dataclasses.replace(cfg, vit_pixels_bf16=False), variables, batch)
    np.testing.assert_array_equal(switched_off.reshape(exact.shape), exact)
    from evojax.training.model_config import build_model_config, model_section

    section = model_section("tiny")
    assert build_model_config(section).vit_pixels_bf16
    section.vit_pixels_bf16 = False
    assert not build_model_config(section).vit_pixels_bf16


def test_bad_inputs_raise(tiny):
    cfg, model, variables = tiny
    batch = _tiny_batch(cfg)
    args = (batch["images"], batch["image_mask"], batch["input_ids"], batch["attention_mask"])
    with pytest.raises(ValueError, match="uint8"):
        model.apply(variables, args[0].astype(jnp.float32), *args[1:], method=ed.EvoDepth.prefix)
    with pytest.raises(ValueError, match="image_mask"):
        model.apply(variables, args[0], args[1][:, :2], *args[2:], method=ed.EvoDepth.prefix)
    with pytest.raises(ValueError, match="max_views"):
        four = jnp.concatenate([args[0], args[0][:, :1]], 1)
        model.apply(variables, four, jnp.ones((2, 4), bool), *args[2:], method=ed.EvoDepth.prefix)
    with pytest.raises(ValueError, match="SEM dims"):
        dataclasses.replace(cfg, sem=dataclasses.replace(cfg.sem, in_dim=7))
