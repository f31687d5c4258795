"""layers.attention: the sequence padding taken for cuDNN (odd lengths) leaves values and gradients
unchanged.

cuDNN itself needs a GPU; here the same padded path runs through XLA (`pad_to`), which is what the
cuDNN call receives apart from the kernel."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evojax.models.layers import attention, resolve_attention


def _qkv(b, t, s, n, kv, h, seed=0):
    ks = jax.random.split(jax.random.key(seed), 3)
    return (
        jax.random.normal(ks[0], (b, t, n, h)),
        jax.random.normal(ks[1], (b, s, kv, h)),
        jax.random.normal(ks[2], (b, s, kv, h)),
    )


@pytest.mark.parametrize(
    "t,s,n,kv,causal,masked",
    [
        (1025, 1025, 2, 2, False, False),  # InternViT: 1024 patches + cls
        (9, 13, 4, 2, False, True),  # expert cross-attention with a key mask, GQA
        (11, 11, 2, 1, True, False),  # causal LM
        (7, 7, 2, 2, False, True),  # full (T, S) mask, e.g. a prefix-LM pattern
    ],
)
def test_padding_preserves_attention(t, s, n, kv, causal, masked):
    q, k, v = _qkv(2, t, s, n, kv, 8)
    mask = None
    if masked:
        rng = np.random.default_rng(0)
        if t == s:
            m = rng.random((2, 1, t, s)) < 0.7
            m[..., 0] = True  # every query sees at least one key
        else:
            m = np.ones((2, 1, 1, s), bool)
            m[1, ..., s // 2 :] = False
        mask = jnp.asarray(m)

    def f(q, k, v, pad_to):
        return attention(q, k, v, scale=0.3, mask=mask, is_causal=causal, pad_to=pad_to)

    ref = f(q, k, v, None)
    out = f(q, k, v, 8)
    assert out.shape == ref.shape == (2, t, n, 8)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)

    loss = lambda pad_to: lambda q, k, v: jnp.sum(jnp.sin(f(q, k, v, pad_to)))
    g_ref = jax.grad(loss(None), argnums=(0, 1, 2))(q, k, v)
    g_out = jax.grad(loss(8), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(g_out, g_ref):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_padding_is_a_no_op_for_aligned_lengths():
    q, k, v = _qkv(1, 16, 24, 2, 2, 8)
    jaxpr = str(jax.make_jaxpr(lambda q, k, v: attention(q, k, v, scale=1.0, pad_to=8))(q, k, v))
    assert "pad" not in jaxpr


def test_key_lengths_exclude_keys_padded_beforehand():
    q, k, v = _qkv(2, 5, 9, 2, 2, 8)  # per sample 9 and 6 valid keys, padded to 11 by the caller
    lengths = jnp.asarray([9, 6])
    pad = lambda x: jnp.pad(x, ((0, 0), (0, 2), (0, 0), (0, 0)), constant_values=7.0)
    for pad_to in (None, 8):  # also with the queries padded as for cuDNN
        out = attention(q, pad(k), pad(v), scale=0.3, key_lengths=lengths, pad_to=pad_to)
        np.testing.assert_allclose(
            out[0], attention(q[:1], k[:1], v[:1], scale=0.3)[0], rtol=1e-5, atol=1e-6
        )
        np.testing.assert_allclose(
            out[1], attention(q[1:], k[1:, :6], v[1:, :6], scale=0.3)[0], rtol=1e-5, atol=1e-6
        )
    with pytest.raises(ValueError, match="mask or key_lengths"):
        attention(q, k, v, scale=0.3, key_lengths=lengths, mask=jnp.ones((2, 1, 1, 9), bool))


def test_resolve_attention():
    """'auto' takes cuDNN's fused kernel only on GPUs for half-precision compute; an explicit
    'cudnn' that cannot run is an error naming why."""
    bf16, f32 = jnp.bfloat16, jnp.float32
    assert resolve_attention("auto", bf16, "gpu") == "cudnn"
    assert resolve_attention("auto", jnp.float16, "gpu") == "cudnn"
    assert resolve_attention("auto", f32, "gpu") is None
    assert resolve_attention("auto", bf16, "cpu") is None
    assert resolve_attention("xla", bf16, "gpu") is None
    assert resolve_attention("cudnn", bf16, "gpu") == "cudnn"
    with pytest.raises(ValueError, match="needs a GPU; the JAX backend is 'cpu'"):
        resolve_attention("cudnn", bf16, "cpu")
    with pytest.raises(ValueError, match="computes in float32"):
        resolve_attention("cudnn", f32, "gpu")
    with pytest.raises(ValueError, match="one of"):
        resolve_attention("flash", bf16, "gpu")


def test_auto_keeps_the_action_expert_on_xla_attention():
    from evojax.models.layers import resolve_attention_pair

    bf16, f32 = jnp.bfloat16, jnp.float32
    assert resolve_attention_pair("auto", bf16, "gpu") == ("cudnn", None)
    assert resolve_attention_pair("cudnn", bf16, "gpu") == (
        "cudnn",
        "cudnn",
    )  # an explicit choice is everywhere
    assert resolve_attention_pair("auto", f32, "gpu") == (None, None)
    assert resolve_attention_pair("xla", bf16, "gpu") == (None, None)
    with pytest.raises(ValueError, match="needs a GPU"):
        resolve_attention_pair("cudnn", bf16, "cpu")


def test_with_attention_sets_every_tower():
    from evojax.models.evo_depth import EvoDepthConfig

    cfg = EvoDepthConfig.tiny().with_attention("cudnn")
    towers = (cfg.backbone.vision, cfg.backbone.lm, cfg.idem, cfg.expert)
    assert [t.attention_impl for t in towers] == ["cudnn"] * 4
    cfg = EvoDepthConfig.tiny().with_attention("cudnn", expert_impl=None)
    towers = (cfg.backbone.vision, cfg.backbone.lm, cfg.idem)
    assert [t.attention_impl for t in towers] == ["cudnn"] * 3 and cfg.expert.attention_impl is None
    assert cfg.with_attention(None).idem.attention_impl is None
