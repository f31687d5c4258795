"""IDEM (DA3-BASE DinoV2 backbone) against the `depth_anything_3` package,
tiny random configs, fp32."""

import warnings

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from depth_anything_3.model.dinov2 import vision_transformer as da3_vit
    from depth_anything_3.model.dinov2.dinov2 import DinoV2
    from depth_anything_3.model.dinov2.layers.rope import RotaryPositionEmbedding2D

from jaxpr_walk import primitive_inputs  # noqa: E402
from torch_to_flax.da3 import idem_params_from_torch  # noqa: E402

from evojax.convert.pos_embed import interpolate_pos_embed  # noqa: E402
from evojax.models.idem import (  # noqa: E402
    IDEM,
    IDEMConfig,
    apply_rope_2d,
    reference_permutation,
    rope_2d_tables,
    rope_positions,
    saddle_balanced_scores,
)

torch.set_num_threads(2)
PREFIX = "model.backbone.pretrained."
TORCH_IMG = (
    70  # torch model built for a 5x5 pos grid; run at 56 px (4x4), so pos_embed is interpolated
)
IMG = 56
# (alt_start, qknorm_start, rope_start): A mirrors DA3-BASE's "all from the same block"; B staggers
# them and makes the first global block the alt_start block itself (odd alt_start).
CONFIGS = {"A": (2, 2, 2), "B": (3, 1, 2)}


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.linalg.norm(a - b) / np.linalg.norm(b), np.abs(a - b).max()


def _torch_model(name: str, seed: int = 0):
    alt, qk, rope = CONFIGS[name]
    torch.manual_seed(seed)
    m = da3_vit.DinoVisionTransformer(
        img_size=TORCH_IMG,
        patch_size=14,
        embed_dim=64,
        depth=6,
        num_heads=4,
        mlp_ratio=4,
        alt_start=alt,
        qknorm_start=qk,
        rope_start=rope,
    ).eval()
    with torch.no_grad():
        for k, p in m.named_parameters():
            if k.endswith(("norm1.weight", "norm2.weight", "norm.weight")):  # incl. q_norm / k_norm
                p.copy_(1.0 + 0.2 * torch.randn_like(p))
            elif k.endswith("gamma"):
                p.copy_(0.5 + 0.3 * torch.randn_like(p))
            elif k.endswith("bias"):
                p.copy_(0.1 * torch.randn_like(p))
            elif k in ("cls_token", "pos_embed", "camera_token"):
                p.copy_(0.5 * torch.randn_like(p))
            else:  # weights: fan-in scaled
                p.copy_(torch.randn_like(p) / np.sqrt(p[0].numel()))
    return m


def _cfg(name: str, **kw) -> IDEMConfig:
    alt, qk, rope = CONFIGS[name]
    return IDEMConfig.tiny(
        image_size=IMG,
        pos_grid=TORCH_IMG // 14,
        alt_start=alt,
        qknorm_start=qk,
        rope_start=rope,
        **kw,
    )


def _params(model, cfg):
    sd = {PREFIX + k: v.detach().numpy() for k, v in model.state_dict().items()}
    return idem_params_from_torch(sd, PREFIX, cfg)


class _Recorder:
    """Wraps DA3's select_reference_view to record the token-0 features it saw and its choice."""

    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def __call__(self, x, strategy="saddle_balanced"):
        idx = self.fn(x, strategy=strategy)
        self.calls.append((x[:, :, 0].detach().numpy().copy(), idx.numpy().copy()))
        return idx


def _torch_forward(model, images_nhwc, strategy="saddle_balanced", monkeypatch=None):
    rec = _Recorder(da3_vit.select_reference_view)
    if monkeypatch is not None:
        monkeypatch.setattr(da3_vit, "select_reference_view", rec)
    x = torch.from_numpy(np.ascontiguousarray(images_nhwc.transpose(0, 1, 4, 2, 3)))
    with torch.no_grad():
        feats, _ = model.get_intermediate_layers(
            x, n=[model.n_blocks - 1], ref_view_strategy=strategy
        )
    return feats[0][0].numpy(), rec.calls


_JIT = {}


def _jax_forward(cfg, params, images):
    if cfg not in _JIT:
        _JIT[cfg] = jax.jit(IDEM(cfg).apply)
    return np.asarray(_JIT[cfg]({"params": params}, jnp.asarray(images)))


def _images(seed, b, v):
    return np.random.default_rng(seed).standard_normal((b, v, IMG, IMG, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def three_view_images():
    """(2, 3, 56, 56, 3) where torch's saddle_balanced picks view 2 for sample 0 and view 1 for
    sample 1, each by a clear margin (so fp32 noise cannot flip the choice)."""
    model, want, found = _torch_model("A"), {2: None, 1: None}, {}
    orig = da3_vit.select_reference_view
    for seed in range(200):
        img = _images(1000 + seed, 1, 3)
        rec = _Recorder(orig)
        da3_vit.select_reference_view = rec
        try:
            _torch_forward(model, img)
        finally:
            da3_vit.select_reference_view = orig
        tok, idx = rec.calls[0]
        score = np.sort(np.asarray(saddle_balanced_scores(jnp.asarray(tok)))[0])
        if int(idx[0]) in want and int(idx[0]) not in found and score[1] - score[0] > 1e-2:
            found[int(idx[0])] = img
        if len(found) == 2:
            break
    assert len(found) == 2, f"no seed gave references {sorted(want)} (found {sorted(found)})"
    return np.concatenate([found[2], found[1]], axis=0)


# ------------------------------------------------------------------------------------ pos embed
@pytest.mark.parametrize("m_in,g_out", [(37, 36), (5, 4), (5, 8), (4, 9)])
def test_interpolate_pos_embed_matches_torch_scale_factor(m_in, g_out):
    d = 768 if m_in == 37 else 16
    pe = (
        np.random.default_rng(m_in * 100 + g_out)
        .uniform(-1, 1, (1, 1 + m_in * m_in, d))
        .astype(np.float32)
    )
    s = (g_out + 0.1) / m_in
    grid = torch.from_numpy(pe[:, 1:]).reshape(1, m_in, m_in, d).permute(0, 3, 1, 2)
    ref = torch.nn.functional.interpolate(
        grid, scale_factor=(s, s), mode="bicubic", align_corners=False
    )
    ref = ref.permute(0, 2, 3, 1).reshape(1, -1, d).numpy()
    out = interpolate_pos_embed(pe, g_out)
    assert out.shape == (1, 1 + g_out * g_out, d) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:, :1], pe[:, :1])
    assert np.abs(out[:, 1:] - ref).max() <= 1e-6
    # the size ratio (plain `size=` mode) is a different map: the offset matters
    by_size = torch.nn.functional.interpolate(grid, size=(g_out, g_out), mode="bicubic").permute(
        0, 2, 3, 1
    )
    assert np.abs(by_size.reshape(1, -1, d).numpy() - ref).max() > 1e-3
    assert (
        np.abs(
            interpolate_pos_embed(pe, g_out, offset=0.0)[:, 1:] - by_size.reshape(1, -1, d).numpy()
        ).max()
        <= 1e-6
    )


def test_interpolate_pos_embed_matches_da3_and_validates():
    model = _torch_model("A")
    x = torch.zeros(1, 1 + (IMG // 14) ** 2, 64)
    with torch.no_grad():
        ref = model.interpolate_pos_encoding(x, IMG, IMG).numpy()
    pe = model.pos_embed.detach().numpy()
    assert np.abs(interpolate_pos_embed(pe, IMG // 14) - ref).max() <= 1e-6
    np.testing.assert_array_equal(
        interpolate_pos_embed(pe, TORCH_IMG // 14), pe
    )  # same grid: unchanged
    with pytest.raises(ValueError, match="pos_embed"):
        interpolate_pos_embed(pe[:, :-1], 4)
    with pytest.raises(ValueError, match="grid_out"):
        interpolate_pos_embed(pe, 0)


# ------------------------------------------------------------------------------------ RoPE
def test_rope_matches_da3():
    model = _torch_model("A")
    pos, pos_nodiff = model._prepare_rope(1, 2, IMG, IMG, "cpu")  # (1, S, T, 2)
    g = IMG // 14
    np.testing.assert_array_equal(pos[0, 0].numpy(), rope_positions(g, "local"))
    np.testing.assert_array_equal(pos_nodiff[0, 1].numpy(), rope_positions(g, "global"))
    rope = RotaryPositionEmbedding2D(frequency=100.0)
    for positions in (rope_positions(g, "local"), rope_positions(9, "local")):
        t = positions.shape[0]
        x = torch.randn(2, 3, t, 32)  # (B, heads, T, hd)
        ref = rope(x, torch.from_numpy(positions)[None].expand(2, -1, -1)).numpy()
        cos, sin = rope_2d_tables(positions, 32, 100.0)
        out = apply_rope_2d(
            jnp.asarray(x.numpy().transpose(0, 2, 1, 3)), jnp.asarray(cos), jnp.asarray(sin)
        )
        assert np.abs(np.asarray(out).transpose(0, 2, 1, 3) - ref).max() <= 1e-5


@pytest.mark.parametrize("views", [3, 4, 6])
def test_saddle_balanced_matches_da3_selector(views):
    from depth_anything_3.model.reference_view_selector import select_reference_view

    rng = np.random.default_rng(views)
    # token-0 features with view-dependent scale and offset so all three metrics vary
    tok = (
        rng.standard_normal((512, views, 16)) * rng.uniform(0.5, 2.0, (512, views, 1))
        + rng.standard_normal((512, 1, 16))
    ).astype(np.float32)
    want = select_reference_view(
        torch.from_numpy(tok)[:, :, None], strategy="saddle_balanced"
    ).numpy()
    score = np.asarray(saddle_balanced_scores(jnp.asarray(tok)))
    srt = np.sort(score, axis=1)
    clear = srt[:, 1] - srt[:, 0] > 1e-4  # skip near-ties, where fp32 rounding may pick either
    assert clear.mean() > 0.9 and len(set(want.tolist())) == views
    np.testing.assert_array_equal(np.argmin(score, 1)[clear], want[clear])


def test_reference_permutation_matches_da3():
    from depth_anything_3.model.reference_view_selector import (
        reorder_by_reference,
        restore_original_order,
    )

    ref = np.array([0, 2, 4, 1])
    x = torch.arange(4 * 5).reshape(4, 5)
    perm = np.asarray(reference_permutation(jnp.asarray(ref), 5))
    want = reorder_by_reference(x[..., None, None], torch.from_numpy(ref))[..., 0, 0].numpy()
    np.testing.assert_array_equal(np.take_along_axis(x.numpy(), perm, 1), want)
    back = restore_original_order(torch.from_numpy(want)[..., None, None], torch.from_numpy(ref))[
        ..., 0, 0
    ]
    np.testing.assert_array_equal(np.take_along_axis(want, np.argsort(perm, 1), 1), back.numpy())


# ------------------------------------------------------------------------------------ parity
@pytest.mark.parametrize("name,views", [("A", 1), ("A", 2), ("A", 3), ("B", 3)])
def test_parity_with_da3(name, views, three_view_images, monkeypatch):
    model, cfg = _torch_model(name), _cfg(name)
    images = three_view_images if views == 3 else _images(7 + views, 2, views)
    ref, calls = _torch_forward(model, images, monkeypatch=monkeypatch)
    out = _jax_forward(cfg, _params(model, cfg), images)
    assert out.shape == ref.shape == (2, views, (IMG // 14) ** 2, 128)
    rel, mx = _rel(out, ref)
    assert rel <= 1e-5 and mx <= 1e-4 * np.abs(ref).max(), (rel, mx)
    if views == 3:
        ((tok, idx),) = calls  # torch selected once, per sample; our scores pick the same views
        np.testing.assert_array_equal(
            np.argmin(np.asarray(saddle_balanced_scores(jnp.asarray(tok))), 1), idx
        )
        if name == "A":
            np.testing.assert_array_equal(idx, [2, 1])
    else:
        assert calls == []  # DA3 selects only with >= 3 views


@pytest.mark.parametrize("name", ["A", "B"])
def test_tokens_padded_once_match_da3(name, three_view_images, monkeypatch):
    """cuDNN's layout on XLA attention: each view's 17 tokens padded once to 24 (seq_pad_to=8),
    never attended; the global blocks take the real tokens only.
    Same features as DA3, same gradients as unpadded."""
    model, cfg = _torch_model(name), _cfg(name, seq_pad_to=8)
    assert cfg.pad_to == 8 and _cfg(name).pad_to == 0
    ref, _ = _torch_forward(model, three_view_images, monkeypatch=monkeypatch)
    params = _params(model, cfg)
    out = _jax_forward(cfg, params, three_view_images)
    rel, mx = _rel(out, ref)
    assert rel <= 1e-5 and mx <= 1e-4 * np.abs(ref).max(), (rel, mx)
    images = jnp.asarray(three_view_images)
    jaxpr = jax.make_jaxpr(lambda p: IDEM(cfg).apply({"params": p}, images))(params).jaxpr
    n_global = sum(cfg.is_global(i) for i in range(cfg.depth))
    assert n_global >= 1 and primitive_inputs(jaxpr, "pad") == [(2, 3, cfg.num_tokens, cfg.dim)] * (
        1 + n_global
    )  # once, + after globals
    if name == "A":
        w = jnp.asarray(np.random.default_rng(9).normal(size=out.shape).astype(np.float32))
        grad = lambda c: jax.jit(
            jax.grad(lambda p: jnp.sum(IDEM(c).apply({"params": p}, images) * w))
        )(params)
        g_pad, g_ref = grad(cfg), grad(_cfg(name))
        scale = max(float(jnp.abs(r).max()) for r in jax.tree_util.tree_leaves(g_ref))
        for a, b in zip(jax.tree_util.tree_leaves(g_pad), jax.tree_util.tree_leaves(g_ref)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * scale)


def test_first_strategy_parity_and_reordering_matters(three_view_images):
    model, cfg = _torch_model("A"), _cfg("A", ref_view_strategy="first")
    params = _params(model, cfg)
    ref, _ = _torch_forward(model, three_view_images, strategy="first")
    out = _jax_forward(cfg, params, three_view_images)
    rel, _ = _rel(out, ref)
    assert rel <= 1e-5, rel
    saddle = _jax_forward(_cfg("A"), params, three_view_images)
    assert (
        _rel(saddle, out)[0] > 1e-2
    )  # the reference view (camera token 0) changes every view's features
    # per-sample: a batch of one sample gives that sample's rows of the batch of two
    single = _jax_forward(_cfg("A"), params, three_view_images[1:])
    assert _rel(single, saddle[1:])[0] <= 1e-5


def test_bf16_and_remat_run():
    model, cfg = _torch_model("A"), _cfg("A")
    params = _params(model, cfg)
    images = _images(
        3, 2, 2
    )  # the shape of the 2-view parity case: reuses its compiled fp32 forward
    low = _jax_forward(_cfg("A", dtype=jnp.bfloat16), params, images)
    assert low.dtype == np.float32 and _rel(low, _jax_forward(cfg, params, images))[0] < 3e-2

    # remat wiring, traced only (compiling a backward pass costs ~10 s on 2 cores)
    def loss(p, c):
        return jnp.sum(IDEM(c).apply({"params": p}, jnp.asarray(images)) ** 2)

    for policy, present in (("none", False), ("full", True), ("dots", True)):
        jaxpr = str(
            jax.make_jaxpr(jax.grad(loss), static_argnums=1)(params, _cfg("A", remat=policy))
        )
        assert ("checkpoint" in jaxpr or "remat" in jaxpr) == present, policy


# ------------------------------------------------------------------------------------ params
def test_converter_matches_init_tree_and_validates():
    model, cfg = _torch_model("B"), _cfg("B")
    params = _params(model, cfg)
    init = flax.core.meta.unbox(
        jax.eval_shape(IDEM(cfg).init, jax.random.PRNGKey(0), jnp.zeros((1, 2, IMG, IMG, 3)))[
            "params"
        ]
    )
    shapes = lambda t: jax.tree_util.tree_map(lambda a: tuple(a.shape), t)
    assert shapes(params) == shapes(init)
    assert "q_norm" not in params["blocks_0"]["attn"] and "q_norm" in params["blocks_1"]["attn"]
    sd = {PREFIX + k: v.detach().numpy() for k, v in model.state_dict().items()}
    # q, k, v: thirds of the fused rows, head-major
    w = sd[PREFIX + "blocks.2.attn.qkv.weight"]
    np.testing.assert_array_equal(
        params["blocks_2"]["attn"]["k"]["kernel"][:, 1, :], w[64 + 16 : 64 + 32].T
    )
    with pytest.raises(ValueError, match="not used"):
        idem_params_from_torch(
            {**sd, PREFIX + "register_tokens": np.zeros((1, 4, 64))}, PREFIX, cfg
        )
    with pytest.raises(ValueError, match="shape"):
        idem_params_from_torch({**sd, PREFIX + "cls_token": np.zeros((1, 2, 64))}, PREFIX, cfg)
    with pytest.raises(KeyError):
        idem_params_from_torch(sd, "model.backbone.", cfg)
    with pytest.raises(ValueError, match="images"):
        IDEM(cfg).apply({"params": params}, jnp.zeros((1, 2, IMG, IMG + 14, 3)))
    with pytest.raises(ValueError, match="ref_view_strategy"):
        _cfg("A", ref_view_strategy="middle")


def test_full_size_param_count_and_shapes():
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = DinoV2(
            name="vitb", out_layers=[5, 7, 9, 11], alt_start=4, qknorm_start=4, rope_start=4
        )
    n_torch = sum(p.numel() for p in ref.parameters())
    assert n_torch == 86_583_296
    cfg = IDEMConfig.full()
    images = jax.ShapeDtypeStruct((2, 3, 504, 504, 3), jnp.float32)
    abstract = flax.core.meta.unbox(
        jax.eval_shape(IDEM(cfg).init, jax.random.PRNGKey(0), images)["params"]
    )
    n_jax = sum(int(np.prod(a.shape)) for a in jax.tree_util.tree_leaves(abstract))
    assert abstract["pos_embed"].shape == (1, 1297, 768)
    assert n_jax == n_torch - (1370 - 1297) * 768 == 86_527_232
    sd = {k: v.detach().numpy() for k, v in ref.state_dict().items()}
    converted = idem_params_from_torch(sd, "pretrained", cfg)
    assert jax.tree_util.tree_map(lambda a: a.shape, converted) == jax.tree_util.tree_map(
        lambda a: a.shape, abstract
    )
    out = jax.eval_shape(IDEM(cfg).apply, {"params": abstract}, images)
    assert out.shape == (2, 3, 1296, 1536) and out.dtype == jnp.float32
