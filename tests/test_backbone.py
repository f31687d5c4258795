"""Parity of the InternVL3 backbone against transformers' InternVLModel (tiny random weights,
fp32)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import transformers.models.qwen2.modeling_qwen2 as hf_qwen2
from convert_fixtures import hf_internvl_config
from jaxpr_walk import primitive_inputs
from torch_to_flax.internvl import backbone_params_from_torch
from transformers import InternVLModel

from evojax.models.backbone import IMG_CONTEXT_ID, BackboneConfig, VLBackbone, fuse_image_tokens
from evojax.models.intern_vit import VisionConfig, VisionTower, pixel_shuffle
from evojax.models.qwen2 import LMConfig

IMG_START, IMG_END, PAD = 151665, 151666, 151643
B, V, L = 2, 3, 48


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def tiny_cfg(mask_mode="flash", scan=False, **kw) -> BackboneConfig:
    return BackboneConfig(
        vision=VisionConfig.tiny(scan_layers=scan, **kw),
        lm=LMConfig.tiny(mask_mode=mask_mode, scan_layers=scan, num_layers=3, **kw),
    )


@pytest.fixture(scope="module")
def hf_model():
    hf_cfg = hf_internvl_config(tiny_cfg())
    torch.manual_seed(0)
    model = InternVLModel(hf_cfg).eval()
    with torch.no_grad():  # make every parameter (norms, biases, layer scales) non-trivial
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


def make_inputs(cfg: BackboneConfig, seed=0):
    rng = np.random.default_rng(seed)
    t = cfg.vision.tokens_per_image
    ids = np.full((B, L), PAD, np.int64)
    attn = np.zeros((B, L), bool)
    for b, n_text in enumerate([5, 9]):
        row = []
        for _ in range(V):
            row += list(rng.integers(100, 1000, 3)) + [IMG_START] + [IMG_CONTEXT_ID] * t + [IMG_END]
        row += list(rng.integers(100, 1000, n_text))
        ids[b, : len(row)] = row
        attn[b, : len(row)] = True
    image_mask = np.array([[True, True, False], [True, False, True]])
    s = cfg.vision.image_size
    pixels = rng.normal(size=(B, V, s, s, 3)).astype(np.float32)
    return pixels, ids, attn, image_mask


def hf_forward(model, pixels, ids, attn, image_mask, cfg, mask_mode):
    t = cfg.vision.tokens_per_image
    pv = torch.from_numpy(pixels.reshape((B * V,) + pixels.shape[2:])).permute(0, 3, 1, 2)
    ids_t = torch.from_numpy(ids)
    with torch.no_grad():
        feats = model.get_image_features(
            pixel_values=pv, vision_feature_layer=-1, vision_feature_select_strategy="default"
        ).pooler_output
        emb = model.language_model.embed_tokens(ids_t)
        is_ctx = ids_t == IMG_CONTEXT_ID
        emb = emb.clone()
        emb[is_ctx] = feats.reshape(B, V * t, -1).reshape(-1, feats.shape[-1])
        ctx_view = (np.cumsum(ids == IMG_CONTEXT_ID, 1) - 1) // t
        mask = attn & ~(
            (ids == IMG_CONTEXT_ID)
            & ~np.take_along_axis(image_mask, np.clip(ctx_view, 0, V - 1), 1)
        )
        orig = hf_qwen2.eager_attention_forward

        def flash_like(module, query, key, value, attention_mask, scaling, dropout=0.0, **kw):
            out, w = orig(module, query, key, value, attention_mask, scaling, dropout, **kw)
            return out * torch.from_numpy(mask)[:, :, None, None].to(out.dtype), w

        hf_qwen2.eager_attention_forward = flash_like if mask_mode == "flash" else orig
        try:
            lm = model.language_model
            # Evo-Depth keeps only the first layers: run the HF decoder truncated.
            keep = cfg.lm.num_layers
            all_layers = lm.layers
            lm.layers = all_layers[:keep]
            h = lm(
                inputs_embeds=emb, attention_mask=torch.from_numpy(mask).long()
            ).last_hidden_state
            lm.layers = all_layers
        finally:
            hf_qwen2.eager_attention_forward = orig
    return feats.numpy(), h.numpy(), mask


def state_dict_np(model):
    return {k: v.detach().numpy() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("mask_mode", ["flash", "eager"])
def test_backbone_matches_transformers(hf_model, mask_mode):
    cfg = tiny_cfg(mask_mode)
    pixels, ids, attn, image_mask = make_inputs(cfg)
    feats, h_ref, mask = hf_forward(hf_model, pixels, ids, attn, image_mask, cfg, mask_mode)
    params, unused = backbone_params_from_torch(state_dict_np(hf_model), cfg, naming="hf")
    assert unused and all(k.startswith("language_model.layers.3.") for k in unused), unused
    model = VLBackbone(cfg)
    vis = VisionTower(cfg.vision).apply(
        {"params": params["vision"]}, pixels.reshape((B * V,) + pixels.shape[2:])
    )
    assert rel_err(vis, feats) < 1e-5
    h = model.apply({"params": params}, pixels, ids, attn, image_mask)
    assert h.shape == (B, L, cfg.lm.hidden) and h.dtype == jnp.float32
    assert rel_err(h, h_ref) < 1e-5
    # masked positions really differ between the two modes (so the switch is exercised)
    if mask_mode == "flash":
        eager = VLBackbone(
            dataclasses.replace(cfg, lm=dataclasses.replace(cfg.lm, mask_mode="eager"))
        )
        h_e = eager.apply({"params": params}, pixels, ids, attn, image_mask)
        np.testing.assert_allclose(np.asarray(h_e)[mask], np.asarray(h)[mask], rtol=1e-4, atol=1e-5)
        assert np.abs(np.asarray(h_e)[~mask] - np.asarray(h)[~mask]).max() > 1e-3


def test_original_naming_and_scan_agree(hf_model):
    """The remote-code naming (fused qkv, mlp1.{0,1,3}) maps to the same params; scan ==
    unrolled."""
    cfg = tiny_cfg()
    hf_sd = state_dict_np(hf_model)
    orig = {}
    for k, v in hf_sd.items():
        k2 = (
            k.replace(
                "vision_tower.embeddings.cls_token", "vision_model.embeddings.class_embedding"
            )
            .replace(
                "vision_tower.embeddings.position_embeddings",
                "vision_model.embeddings.position_embedding",
            )
            .replace(
                "vision_tower.embeddings.patch_embeddings.projection",
                "vision_model.embeddings.patch_embedding",
            )
            .replace("vision_tower.encoder.layer.", "vision_model.encoder.layers.")
            .replace("attention.projection_layer", "attn.proj")
            .replace("lambda_", "ls")
            .replace("layernorm_before", "norm1")
            .replace("layernorm_after", "norm2")
            .replace("multi_modal_projector.layer_norm", "mlp1.0")
            .replace("multi_modal_projector.linear_1", "mlp1.1")
            .replace("multi_modal_projector.linear_2", "mlp1.3")
            .replace("language_model.", "language_model.model.")
        )
        orig["embedder.model." + k2] = v
    for i in range(cfg.vision.depth):
        p = f"embedder.model.vision_model.encoder.layers.{i}.attention."
        for s in ("weight", "bias"):
            orig[f"embedder.model.vision_model.encoder.layers.{i}.attn.qkv.{s}"] = np.concatenate(
                [orig.pop(f"{p}{n}_proj.{s}") for n in "qkv"]
            )
    p_hf, _ = backbone_params_from_torch(hf_sd, cfg, naming="hf")
    p_orig, unused = backbone_params_from_torch(
        orig, cfg, naming="original", prefix="embedder.model."
    )
    jax.tree_util.tree_map(np.testing.assert_array_equal, p_hf, p_orig)
    assert unused and all(".layers.3." in k for k in unused)

    scfg = tiny_cfg(scan=True)
    p_scan, _ = backbone_params_from_torch(hf_sd, scfg, naming="hf")
    pixels, ids, attn, image_mask = make_inputs(cfg, seed=1)
    h = VLBackbone(cfg).apply({"params": p_hf}, pixels, ids, attn, image_mask)
    h_scan = jax.jit(VLBackbone(scfg).apply)({"params": p_scan}, pixels, ids, attn, image_mask)
    assert rel_err(h_scan, h) < 1e-6


def test_bf16_close_to_fp32(hf_model):
    cfg = tiny_cfg()
    params, _ = backbone_params_from_torch(state_dict_np(hf_model), cfg, naming="hf")
    pixels, ids, attn, image_mask = make_inputs(cfg, seed=2)
    h32 = VLBackbone(cfg).apply({"params": params}, pixels, ids, attn, image_mask)
    bcfg = tiny_cfg(dtype=jnp.bfloat16)
    h16 = VLBackbone(bcfg).apply({"params": params}, pixels, ids, attn, image_mask)
    assert h16.dtype == jnp.float32
    assert rel_err(h16, h32) < 1e-2


def test_pixel_shuffle_index_layout():
    g, c = 8, 5
    x = np.arange(2 * g * g * c).reshape(2, g, g, c)
    y = np.asarray(pixel_shuffle(jnp.asarray(x), 0.5))
    assert y.shape == (2, (g // 2) ** 2, 4 * c)
    for i, j, di, dj, ch in [(0, 0, 0, 0, 0), (1, 2, 1, 0, 3), (3, 3, 1, 1, 4), (2, 1, 0, 1, 2)]:
        assert y[1, i * (g // 2) + j, di * 2 * c + dj * c + ch] == x[1, 2 * i + di, 2 * j + dj, ch]


def test_fusion_replaces_context_rows_in_order():
    ids = jnp.array([[1, 7, 7, 2, 7, 7, 3], [7, 7, 7, 7, 5, 5, 5]])
    emb = jnp.zeros((2, 7, 2))
    img = jnp.arange(2 * 4 * 2, dtype=jnp.float32).reshape(2, 4, 2) + 1
    out = np.asarray(fuse_image_tokens(emb, ids, img, 7))
    np.testing.assert_array_equal(out[0, [1, 2, 4, 5]], np.asarray(img[0]))
    np.testing.assert_array_equal(out[0, [0, 3, 6]], 0)
    np.testing.assert_array_equal(out[1, :4], np.asarray(img[1]))


def test_drop_path_active_only_in_training(hf_model):
    cfg = tiny_cfg()
    vcfg = dataclasses.replace(cfg.vision, drop_path_rate=0.9)
    params, _ = backbone_params_from_torch(state_dict_np(hf_model), cfg, naming="hf")
    x = np.random.default_rng(3).normal(size=(8, 56, 56, 3)).astype(np.float32)
    tower = VisionTower(vcfg)
    a = tower.apply({"params": params["vision"]}, x)
    b = tower.apply({"params": params["vision"]}, x)
    np.testing.assert_array_equal(a, b)
    c = tower.apply({"params": params["vision"]}, x, False, rngs={"dropout": jax.random.key(0)})
    d = tower.apply({"params": params["vision"]}, x, False, rngs={"dropout": jax.random.key(1)})
    assert not np.allclose(c, a) and not np.allclose(c, d)


def test_tokens_padded_once_equal_unpadded(hf_model):
    """cuDNN's layout on XLA attention: the 17 tokens padded once to 24 (seq_pad_to=8), the padded
    ones never attended: the tower's output and gradients are unchanged, and nothing else pads."""
    cfg = tiny_cfg()
    params, _ = backbone_params_from_torch(state_dict_np(hf_model), cfg, naming="hf")
    variables = {"params": params["vision"]}
    x = np.random.default_rng(4).normal(size=(4, 56, 56, 3)).astype(np.float32)
    w = (
        np.random.default_rng(5)
        .normal(size=(4, cfg.vision.tokens_per_image, cfg.vision.out_dim))
        .astype(np.float32)
    )
    towers = {
        pad: VisionTower(
            dataclasses.replace(cfg.vision, seq_pad_to=pad, remat="full", drop_path_rate=0.5)
        )
        for pad in (0, 8)
    }
    assert towers[8].cfg.pad_to == 8 and towers[0].cfg.pad_to == 0

    def loss(tower, v, train):
        rngs = {"dropout": jax.random.key(2)} if train else None
        return jnp.sum(tower.apply(v, x, not train, rngs=rngs) * w)

    def grad_of(pad, train):
        return jax.jit(jax.value_and_grad(lambda v: loss(towers[pad], v, train)))

    # drop path draws per image: the same masks with and without padding
    for train in (False, True):
        ref, ref_grad = grad_of(0, train)(variables)
        out, grad = grad_of(8, train)(variables)
        assert rel_err(out, ref) <= 1e-6
        scale = max(float(jnp.abs(r).max()) for r in jax.tree_util.tree_leaves(ref_grad))
        for g, r in zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(ref_grad)):
            # atol: the key bias's gradient is zero up to rounding (softmax ignores a constant per
            # query)
            np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-6 * scale)
    jaxpr = jax.make_jaxpr(lambda v: towers[8].apply(v, x))(variables).jaxpr
    assert primitive_inputs(jaxpr, "pad") == [(4, 17, cfg.vision.width)]


def test_bad_inputs_raise():
    cfg = tiny_cfg()
    model = VLBackbone(cfg)
    pixels, ids, attn, image_mask = make_inputs(cfg)
    params = jax.eval_shape(lambda: model.init(jax.random.key(0), pixels, ids, attn, image_mask))
    with pytest.raises(ValueError, match="pixel_values"):
        jax.eval_shape(lambda: model.apply(params, pixels[:, :, :50], ids, attn, image_mask))
    with pytest.raises(ValueError, match="image_mask"):
        jax.eval_shape(lambda: model.apply(params, pixels, ids, attn, image_mask[:, :2]))
    with pytest.raises(ValueError, match="max_views"):
        p4 = np.concatenate([pixels, pixels[:, :1]], 1)
        jax.eval_shape(lambda: model.apply(params, p4, ids, attn, np.ones((B, 4), bool)))
