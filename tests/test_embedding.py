"""The embedding lookup's sorted-segment-sum gradient equals jnp.take's scatter-add gradient."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxpr_walk import primitive_names

from evojax.models.embedding import embedding_lookup
from evojax.models.qwen2 import LMConfig, Qwen2Embed


def batch(seed=0, vocab=50, dim=16):
    rng = np.random.default_rng(seed)
    table = rng.normal(size=(vocab, dim)).astype(np.float32)
    ids = rng.integers(0, vocab, size=(3, 40))
    ids[:, 5:30] = 7  # one id repeated 75 times, as IMG_CONTEXT in a VLM batch
    ids[2, 30:] = vocab - 1
    w = rng.normal(size=(3, 40, dim)).astype(np.float32)
    return jnp.asarray(table), jnp.asarray(ids), jnp.asarray(w)


def test_forward_is_the_gather_and_gradient_equals_scatter_add():
    table, ids, w = batch()
    np.testing.assert_array_equal(
        embedding_lookup(table, ids, jnp.float32), jnp.take(table, ids, axis=0)
    )
    loss = lambda lookup: lambda t: jnp.sum(jnp.sin(lookup(t)) * w)
    ours = jax.jit(jax.grad(loss(lambda t: embedding_lookup(t, ids, jnp.float32))))(table)
    ref = jax.grad(loss(lambda t: jnp.take(t, ids, axis=0)))(table)
    assert ours.dtype == jnp.float32 and ours.shape == table.shape
    assert float(jnp.linalg.norm(ours - ref) / jnp.linalg.norm(ref)) <= 1e-6
    unused = np.setdiff1d(np.arange(table.shape[0]), np.asarray(ids))
    assert (
        unused.size and not np.asarray(ours)[unused].any()
    )  # rows never looked up get exactly zero
    jaxpr = jax.make_jaxpr(jax.grad(loss(lambda t: embedding_lookup(t, ids, jnp.float32))))(
        table
    ).jaxpr
    assert "scatter-add" not in primitive_names(
        jaxpr
    )  # each distinct row is written once, no atomic adds
    assert "scatter-add" in primitive_names(
        jax.make_jaxpr(jax.grad(loss(lambda t: jnp.take(t, ids, axis=0))))(table).jaxpr
    )


def test_bf16_compute_sums_repeats_in_fp32():
    """With bf16 activations the repeated row's total is summed in fp32 and rounded once: closer to
    the exact sum than bf16 accumulation."""
    table, ids, w = batch(1)
    g = jax.grad(lambda t: jnp.sum(embedding_lookup(t, ids, jnp.bfloat16).astype(jnp.float32) * w))(
        table
    )
    assert g.dtype == jnp.float32
    exact = np.zeros(table.shape, np.float64)
    np.add.at(
        exact,
        np.asarray(ids).reshape(-1),
        np.asarray(w.astype(jnp.bfloat16), np.float64).reshape(-1, 16),
    )
    np.testing.assert_allclose(np.asarray(g), exact, rtol=1e-5, atol=1e-5)


def test_qwen2_embed_uses_it():
    cfg = LMConfig.tiny()
    table, ids, _ = batch(2, vocab=cfg.vocab_size, dim=cfg.hidden)
    module = Qwen2Embed(cfg)
    params = {"params": {"embedding": table}}
    np.testing.assert_array_equal(module.apply(params, ids), jnp.take(table, ids, axis=0))
    grad = jax.grad(lambda p: jnp.sum(module.apply(p, ids) ** 2))(params)["params"]["embedding"]
    ref = jax.grad(lambda t: jnp.sum(jnp.take(t, ids, axis=0) ** 2))(table)
    np.testing.assert_allclose(grad, ref, rtol=1e-6, atol=1e-6)
    jaxpr = jax.make_jaxpr(jax.grad(lambda p: jnp.sum(module.apply(p, ids) ** 2)))(params).jaxpr
    assert "scatter-add" not in primitive_names(jaxpr)
