"""Checkpoint conversion PyTorch <-> evojax: parity of converted weights, exact round trips,
strict errors.

Synthetic checkpoints with the real key names at tiny sizes (see convert_fixtures). Parity in fp32
(rel ≤ 1e-5): vision tokens, LM hidden states, IDEM features,
SEM (γ, β) and sampled chunks with fed noise.
"""

import functools
import json
import os
from collections import OrderedDict

import convert_fixtures as cf
import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file
from torch_reference.evo_head import sem_per_sample
from torch_to_flax.da3 import idem_params_from_torch
from torch_to_flax.evo_head import action_expert_variables_from_torch, sem_params_from_torch
from torch_to_flax.internvl import backbone_params_from_torch

from evojax import checkpoint as CK
from evojax.convert import formats as F
from evojax.convert import pytorch as C
from evojax.convert import reference_config as RC
from evojax.convert.__main__ import main as cli
from evojax.models.action_expert import ActionExpert
from evojax.models.backbone import IMG_CONTEXT_ID, VLBackbone
from evojax.models.evo_depth import EvoDepthConfig
from evojax.models.flow_matching import sample_actions
from evojax.models.idem import IDEM
from evojax.models.intern_vit import VisionTower
from evojax.models.sem import SEM

T = torch.from_numpy


def rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def f32(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), tree)


@pytest.fixture(scope="module")
def models():
    cfg = cf.tiny_cfg()
    return cfg, cf.hf_internvl(cfg), cf.da3_modules(cfg), cf.evo_head(cfg)


@pytest.fixture(scope="module")
def dirs(models, tmp_path_factory):
    """Source dirs of every format, written once."""
    cfg, vlm, da3, head = models
    root = tmp_path_factory.mktemp("sources")
    hf = cf.sd(vlm)
    out = {
        "internvl_hf": cf.write_safetensors(
            str(root / "InternVL3-1B-hf"),
            hf,
            vlm.config.to_dict(),
            extra_files=["tokenizer_config.json"],
        ),
        "internvl": cf.write_safetensors(str(root / "InternVL3-1B"), cf.to_original_naming(hf)),
        "da3": cf.write_safetensors(str(root / "DA3-BASE"), cf.da3_state_dict(*da3)),
        "evo_depth": cf.write_deepspeed(
            str(root / "evo_depth" / "step_2500"), cfg, cf.reference_module(cfg, vlm, da3, head)
        ),
    }
    cfg1 = cf.tiny_cfg(use_depth=False)
    out["evo1"] = cf.write_deepspeed(
        str(root / "evo1" / "step_best"), cfg1, cf.reference_module(cfg1, vlm, None, head)
    )
    out["lerobot"] = cf.write_safetensors(
        str(root / "lerobot_evo1"), cf.lerobot_state_dict(cfg1, vlm, head), cf.lerobot_config(cfg1)
    )
    return out


@pytest.fixture(scope="module")
def converted(dirs, tmp_path_factory):
    root = tmp_path_factory.mktemp("evojax")
    out = {}
    for name, src in dirs.items():
        base = cf.tiny_cfg(use_depth=name not in ("evo1", "lerobot", "internvl", "internvl_hf"))
        allow = {
            "internvl": ["action_head/*"],
            "internvl_hf": ["action_head/*"],
            "da3": ["sem/*", "action_head/*"],
        }.get(name, [])
        srcs = (
            [dirs["internvl_hf"], src] if name == "da3" else [src]
        )  # DA3-BASE: with a VLM, as for stage 1
        dst = str(root / name)
        report = C.convert(srcs, dst, base_cfg=base, allow_missing=allow)
        out[name] = (dst, report)
    return out


# ---------------------------------------------------------------------------------------- parity


def _vlm_inputs(cfg, seed=0):
    rng = np.random.default_rng(seed)
    vc = cfg.backbone.vision
    b, v, t = 1, 3, vc.tokens_per_image
    row = []
    for _ in range(v):
        row += list(rng.integers(100, 1000, 2)) + [151665] + [IMG_CONTEXT_ID] * t + [151666]
    row += list(rng.integers(100, 1000, 5))
    ids = np.asarray([row], np.int64)
    pixels = rng.normal(size=(b, v, vc.image_size, vc.image_size, 3)).astype(np.float32)
    return pixels, ids, np.ones_like(ids, bool), np.ones((b, v), bool)


def _hf_vlm_forward(model, cfg, pixels, ids):
    b, v = pixels.shape[:2]
    t = cfg.backbone.vision.tokens_per_image
    pv = T(pixels.reshape((b * v,) + pixels.shape[2:])).permute(0, 3, 1, 2)
    with torch.no_grad():
        m = model.model
        feats = m.get_image_features(
            pixel_values=pv, vision_feature_layer=-1, vision_feature_select_strategy="default"
        ).pooler_output
        emb = m.language_model.embed_tokens(T(ids)).clone()
        emb[T(ids) == IMG_CONTEXT_ID] = feats.reshape(-1, feats.shape[-1])
        lm = m.language_model
        layers = lm.layers
        lm.layers = layers[: cfg.backbone.lm.num_layers]
        try:
            h = lm(inputs_embeds=emb, attention_mask=torch.ones_like(T(ids))).last_hidden_state
        finally:
            lm.layers = layers
    return feats.reshape(b, v * t, -1).numpy(), h.numpy()


@functools.cache
def _vlm_fn(backbone_cfg):
    def run(p, pixels, ids, attn, image_mask):
        vis = VisionTower(backbone_cfg.vision).apply(
            {"params": p["vision"]}, pixels.reshape((-1,) + pixels.shape[2:])
        )
        return vis, VLBackbone(backbone_cfg).apply({"params": p}, pixels, ids, attn, image_mask)

    return jax.jit(run)


def _check_vlm(cfg, variables, vlm_torch, seed=0):
    """Vision tokens (after mlp1) and LM hidden states vs the HF model
    (LM truncated to the kept layers)."""
    pixels, ids, attn, image_mask = _vlm_inputs(cfg, seed)
    feats_ref, h_ref = _hf_vlm_forward(vlm_torch, cfg, pixels, ids)
    vis, h = _vlm_fn(cfg.backbone)(f32(variables["params"]["vlm"]), pixels, ids, attn, image_mask)
    assert rel(np.asarray(vis).reshape(feats_ref.shape), feats_ref) <= 1e-5
    assert rel(h, h_ref) <= 1e-5


def _check_idem(cfg, variables, backbone):
    x = (
        np.random.default_rng(3)
        .standard_normal((1, 2, cfg.idem.image_size, cfg.idem.image_size, 3))
        .astype(np.float32)
    )
    with torch.no_grad():
        feats, _ = backbone.get_intermediate_layers(
            T(np.ascontiguousarray(x.transpose(0, 1, 4, 2, 3))), n=[backbone.n_blocks - 1]
        )
    ref = feats[0][0].numpy()
    z = jax.jit(IDEM(cfg.idem).apply)({"params": f32(variables["params"]["idem"])}, x)
    assert z.shape == ref.shape
    assert rel(z, ref) <= 1e-5
    return z


def _check_head(cfg, variables, head, z=None):
    """SEM (γ, β) from IDEM features and a 4-step chunk from fed noise x0,
    against the torch port."""
    e = cfg.expert
    rng = np.random.default_rng(4)
    ctx = rng.normal(size=(1, 6, e.embed_dim)).astype(np.float32)
    if z is not None:  # FiLM the context with the SEM output, as the policy does
        view_mask = np.array([[True, True]])
        with torch.no_grad():
            g_ref, b_ref = sem_per_sample(head.dpt_linear_film, T(np.array(z)), T(view_mask))
        g, b = SEM(cfg.sem).apply({"params": f32(variables["params"]["sem"])}, z, view_mask)
        assert rel(g, g_ref) <= 1e-5 and rel(b, b_ref) <= 1e-5
        ctx = ctx * g_ref.numpy()[:, None] + b_ref.numpy()[:, None]
    state = rng.uniform(-1, 1, (1, e.state_dim)).astype(np.float32)
    dim_mask = np.ones((1, e.per_action_dim), bool)
    dim_mask[0, -1] = False
    x0 = rng.uniform(-1, 1, (1, e.action_dim)).astype(np.float32)
    with torch.no_grad():
        ref = head.action_head.get_action(
            T(ctx), T(state), T(dim_mask), num_steps=4, x0=T(x0)
        ).numpy()
    ev = {c: f32(variables[c]["action_head"]) for c in ("params", "buffers")}
    chunk = sample_actions(ActionExpert(cfg.expert), ev, ctx, state, dim_mask, x0=x0, num_steps=4)
    assert rel(chunk, ref) <= 1e-5


def test_evo_depth_deepspeed_parity(converted, models):
    """Evo-Depth DeepSpeed dir (bf16 module): config from config.json, dtypes kept,
    every stage matches torch."""
    _, vlm, (backbone, _), head = models
    cfg, variables, stats = CK.load_checkpoint(converted["evo_depth"][0])
    assert stats == cf.NORM_STATS
    assert cfg.use_depth and cfg.expert.dropout == 0.2 and cfg.expert.horizon == 5
    pe = variables["params"]["idem"].pop(
        "pos_embed"
    )  # the interpolated table is derived, kept fp32
    assert pe.dtype == np.float32 and pe.shape == (1, 1 + cfg.idem.grid**2, cfg.idem.dim)
    assert {x.dtype for x in jax.tree_util.tree_leaves(variables)} == {np.dtype(ml_dtypes.bfloat16)}
    variables["params"]["idem"]["pos_embed"] = pe
    _check_vlm(cfg, variables, vlm)
    z = _check_idem(cfg, variables, backbone)
    _check_head(cfg, variables, head, z)
    report = converted["evo_depth"][1]
    assert any("cam_enc" in k for k in report["ignored"][next(iter(report["ignored"]))])


def test_hub_sources_parity_and_tokenizer(converted, models):
    """InternVL3 (both namings) and DA3-BASE dirs: same params as each other, parity with torch."""
    cfg, vlm, (backbone, _), _ = models
    c_hf, v_hf, _ = CK.load_checkpoint(converted["internvl_hf"][0])
    _, v_orig, _ = CK.load_checkpoint(converted["internvl"][0])
    _, v_ds, _ = CK.load_checkpoint(converted["evo_depth"][0])  # its VLM/IDEM pass the parity test
    jax.tree_util.tree_map(
        np.testing.assert_array_equal, v_hf["params"]["vlm"], v_orig["params"]["vlm"]
    )
    jax.tree_util.tree_map(
        lambda a, b: np.testing.assert_array_equal(a, np.asarray(b, np.float32)),
        v_hf["params"]["vlm"],
        v_ds["params"]["vlm"],
    )
    with open(os.path.join(converted["internvl_hf"][0], "tokenizer.json")) as f:
        assert json.load(f)["tokenizer"].endswith("InternVL3-1B-hf")
    ignored = sum(converted["internvl_hf"][1]["ignored"].values(), [])
    assert "lm_head.weight" in ignored and any(
        ".layers.2." in k for k in ignored
    )  # layer 2 = beyond the 2 kept
    assert converted["internvl_hf"][1]["fresh"] and all(
        p.startswith("params/action_head") or p.startswith("buffers/action_head")
        for p in converted["internvl_hf"][1]["fresh"]
    )
    cfg_d, v_d, _ = CK.load_checkpoint(converted["da3"][0])
    jax.tree_util.tree_map(
        lambda a, b: np.testing.assert_array_equal(a, np.asarray(b, np.float32)),
        v_d["params"]["idem"],
        v_ds["params"]["idem"],
    )
    assert v_d["params"]["idem"]["pos_embed"].shape == (1, 1 + cfg.idem.grid**2, cfg.idem.dim)


def test_evo1_and_lerobot_parity(converted, models):
    """Evo-1: the DeepSpeed dir and lerobot's model.safetensors give identical params;
    head and VLM match."""
    _, vlm, _, head = models
    cfg1, v1, _ = CK.load_checkpoint(converted["evo1"][0])
    cfg2, v2, _ = CK.load_checkpoint(converted["lerobot"][0])
    assert not cfg1.use_depth and not cfg2.use_depth and set(v1["params"]) == {"vlm", "action_head"}
    assert cfg2.num_inference_steps == 32 and cfg1.num_inference_steps == 50
    jax.tree_util.tree_map(
        lambda a, b: np.testing.assert_array_equal(np.asarray(a, np.float32), b), v1, v2
    )  # bf16 (DeepSpeed) vs fp32 (lerobot) of the same bf16-exact values
    _check_vlm(cfg2, v2, vlm, seed=2)
    _check_head(cfg2, v2, head)


def test_table_agrees_with_module_mappers(converted, models):
    """The declarative table gives the same trees as the per-module mapping functions."""
    cfg, vlm, (backbone, others), head = models
    _, v, _ = CK.load_checkpoint(converted["evo_depth"][0])
    v = f32(v)
    hf = {k: t.numpy() for k, t in cf.sd(vlm).items()}
    p_vlm, _ = backbone_params_from_torch(hf, cfg.backbone, naming="hf", prefix="model.")
    jax.tree_util.tree_map(np.testing.assert_array_equal, p_vlm, v["params"]["vlm"])
    da3 = {k: t.numpy() for k, t in cf.sd(backbone, "b.").items()}
    jax.tree_util.tree_map(
        np.testing.assert_array_equal,
        idem_params_from_torch(da3, "b.", cfg.idem),
        v["params"]["idem"],
    )
    hsd = {k: t.numpy() for k, t in cf.sd(head).items()}
    sem, _ = sem_params_from_torch(hsd, cfg.sem, prefix="dpt_linear_film.")
    jax.tree_util.tree_map(np.testing.assert_array_equal, sem, v["params"]["sem"])
    ae, _ = action_expert_variables_from_torch(hsd, cfg.expert, prefix="action_head.")
    jax.tree_util.tree_map(np.testing.assert_array_equal, ae["params"], v["params"]["action_head"])
    jax.tree_util.tree_map(
        np.testing.assert_array_equal, ae["buffers"], v["buffers"]["action_head"]
    )


# -------------------------------------------------------------------------------------- round trips


def _st_tensors(path):
    with safe_open(path, "numpy") as f:
        return OrderedDict((k, f.get_tensor(k)) for k in f.keys()), f.metadata()  # noqa: SIM118


def _assert_same_tensors(a: dict, b: dict, ordered=True):
    assert list(a) == list(b) if ordered else set(a) == set(b), set(a) ^ set(b)
    for k in a:
        x, y = a[k], b[k]
        assert x.dtype == y.dtype and x.shape == y.shape, (k, x.dtype, y.dtype, x.shape, y.shape)
        if isinstance(x, torch.Tensor):
            assert torch.equal(
                x.view(torch.uint8) if x.dtype == torch.bfloat16 else x,
                y.view(torch.uint8) if y.dtype == torch.bfloat16 else y,
            ), k
        else:
            np.testing.assert_array_equal(x.view(np.uint8), y.view(np.uint8), err_msg=k)


@pytest.mark.parametrize(
    "name,naming",
    [
        ("internvl_hf", "internvl_hf"),
        ("internvl", "internvl"),
        ("da3", "da3"),
        ("lerobot", "lerobot"),
    ],
)
def test_safetensors_round_trip_is_bit_exact(converted, dirs, name, naming, tmp_path):
    out = C.export(converted[name][0], str(tmp_path / "out"), naming=naming)
    a, _ = _st_tensors(os.path.join(dirs[name], "model.safetensors"))
    b, _ = _st_tensors(os.path.join(str(tmp_path / "out"), "model.safetensors"))
    _assert_same_tensors(a, b)
    if os.path.exists(os.path.join(dirs[name], "config.json")):
        with (
            open(os.path.join(dirs[name], "config.json"), "rb") as f1,
            open(tmp_path / "out" / "config.json", "rb") as f2,
        ):
            assert f1.read() == f2.read()
    assert out["warnings"] == []


@pytest.mark.parametrize("name", ["evo_depth", "evo1"])
def test_deepspeed_round_trip_is_bit_exact(converted, dirs, name, tmp_path):
    """.pt -> evojax -> .pt: the module dict (names, order, bf16 bits) and every other top-level
    key."""
    dst = str(tmp_path / "pt")
    assert cli(["--to", "reference", converted[name][0], dst]) == 0
    a = torch.load(os.path.join(dirs[name], "mp_rank_00_model_states.pt"), weights_only=True)
    b = torch.load(os.path.join(dst, "mp_rank_00_model_states.pt"), weights_only=True)
    assert list(a) == list(b)
    _assert_same_tensors(a.pop("module"), b.pop("module"))
    assert a == b
    for fn in ("config.json", "norm_stats.json", "checkpoint.json"):
        with open(os.path.join(dirs[name], fn)) as f1, open(os.path.join(dst, fn)) as f2:
            assert json.load(f1) == json.load(f2), fn
    with (
        open(os.path.join(dirs[name], "config.json"), "rb") as f1,
        open(os.path.join(dst, "config.json"), "rb") as f2,
    ):
        assert f1.read() == f2.read()
    # the same tensors as safetensors (+ config.json / norm_stats.json)
    st = str(tmp_path / "st")
    C.export(converted[name][0], st, naming="reference", container="safetensors")
    module = torch.load(os.path.join(dirs[name], "mp_rank_00_model_states.pt"), weights_only=True)[
        "module"
    ]
    _assert_same_tensors(module, load_file(os.path.join(st, "model.safetensors")), ordered=False)
    assert os.path.exists(os.path.join(st, "norm_stats.json"))


def test_trained_params_export_and_reimport(converted, tmp_path):
    """Changed evojax params (incl. the interpolated DA3 pos_embed) survive
    evojax -> torch -> evojax;
    a config not matching the source config.json is written explicitly."""
    import dataclasses

    cfg, v, stats = CK.load_checkpoint(converted["evo_depth"][0])
    v = f32(v)
    rng = np.random.default_rng(0)
    pe = v["params"]["idem"]["pos_embed"]
    v["params"]["idem"]["pos_embed"] = pe + rng.normal(0, 0.1, pe.shape).astype(np.float32)
    k = v["params"]["sem"]["proj"]["kernel"]
    v["params"]["sem"]["proj"]["kernel"] = k + 1.0
    cfg = dataclasses.replace(cfg, num_inference_steps=10)
    CK.save_checkpoint(str(tmp_path / "trained"), cfg, v, norm_stats=stats)
    C.export(str(tmp_path / "trained"), str(tmp_path / "pt"), naming="reference", container="pt")
    top = torch.load(str(tmp_path / "pt" / "mp_rank_00_model_states.pt"), weights_only=True)
    assert {
        "module",
        "buffer_names",
        "param_shapes",
        "ds_version",
        "global_steps",
        "step",
        "config",
    } <= set(top)
    with open(tmp_path / "pt" / "config.json") as f:
        ref = json.load(f)
    assert ref["num_inference_timesteps"] == 10 and ref["use_da3"] is True
    assert RC.from_reference(ref, cfg) == cfg
    C.convert(
        str(tmp_path / "pt"), str(tmp_path / "back"), base_cfg=cf.tiny_cfg(), allow_missing=[]
    )  # strict: nothing missing, nothing unexpected
    cfg2, v2, _ = CK.load_checkpoint(str(tmp_path / "back"))
    assert cfg2 == cfg
    np.testing.assert_allclose(
        v2["params"]["idem"]["pos_embed"], v["params"]["idem"]["pos_embed"], atol=2e-6
    )
    np.testing.assert_array_equal(
        v2["params"]["sem"]["proj"]["kernel"], v["params"]["sem"]["proj"]["kernel"]
    )
    # the exported pos_embed is at the checkpoint grid, not the evojax one
    assert top["module"][F.REF_DA3_BACKBONE + "pos_embed"].shape == (
        1,
        1 + cfg.idem.pos_grid**2,
        cfg.idem.dim,
    )


def test_stage1_init_from_hub_dirs_via_cli(dirs, tmp_path):
    """InternVL3-hf + DA3-BASE -> a stage-1 init with fresh SEM/head;
    exported, it loads strictly as reference."""
    base = str(tmp_path / "tiny_config.json")
    CK.save_config(base, cf.tiny_cfg())
    dst = str(tmp_path / "stage1")
    assert (
        cli([dirs["internvl_hf"], dirs["da3"], dst, "--config", base]) == 1
    )  # strict: SEM/head missing
    assert (
        cli(
            [
                dirs["internvl_hf"],
                dirs["da3"],
                dst,
                "--config",
                base,
                "--allow-missing",
                "sem/*",
                "--allow-missing",
                "action_head/*",
                "--dtype",
                "bfloat16",
            ]
        )
        == 0
    )
    cfg, v, _ = CK.load_checkpoint(dst)
    assert cfg.sem.param_dtype == jnp.bfloat16
    assert {x.dtype for x in jax.tree_util.tree_leaves(v)} == {np.dtype(ml_dtypes.bfloat16)}
    out = C.export(dst, str(tmp_path / "ref"), naming="reference")
    assert out["warnings"] == []
    module = torch.load(str(tmp_path / "ref" / "mp_rank_00_model_states.pt"), weights_only=True)[
        "module"
    ]
    want = cf.reference_module(
        cf.tiny_cfg(),
        cf.hf_internvl(cf.tiny_cfg()),
        cf.da3_modules(cf.tiny_cfg()),
        cf.evo_head(cf.tiny_cfg()),
    )
    assert set(module) == set(
        want
    )  # DA3 head/cam came along from the hub dir, under the reference prefix
    assert all(module[k].shape == want[k].shape for k in want)
    hub = load_file(os.path.join(dirs["da3"], "model.safetensors"))
    assert torch.equal(
        module[F.REF_DA3 + "cam_dec.backbone.0.weight"], hub["model.cam_dec.backbone.0.weight"]
    )
    assert torch.equal(
        module[F.REF_DA3_BACKBONE + "pos_embed"], hub["model.backbone.pretrained.pos_embed"]
    )


# ---------------------------------------------------------------------------------------- errors


def test_strict_errors_listed_in_one_message(dirs, models, tmp_path):
    cfg, vlm, da3, head = models
    module = cf.reference_module(cfg, vlm, da3, head)
    gone = "action_head.transformer_blocks.1.ff.2.weight"
    del module[gone]
    module["embedder.dpt_linear_film.extra.weight"] = torch.zeros(3, 4, dtype=torch.bfloat16)
    bad = "embedder.model.mlp1.1.weight"
    module[bad] = module[bad][:, :-1].clone()
    cf.write_deepspeed(str(tmp_path / "broken"), cfg, module)
    with pytest.raises(F.ConversionError) as e:
        C.convert(str(tmp_path / "broken"), str(tmp_path / "out"), base_cfg=cf.tiny_cfg())
    msg = str(e.value)
    assert "3 problem(s)" in msg and "mp_rank_00_model_states.pt" in msg
    ff = cfg.expert.ff_dim
    assert f"missing     {gone}: expected ({cfg.expert.embed_dim}, {ff})" in msg
    assert "unexpected  embedder.dpt_linear_film.extra.weight: checkpoint (3, 4)" in msg
    w = vlm.model.multi_modal_projector.linear_1.weight.shape
    assert f"shape       {bad}: checkpoint ({w[0]}, {w[1] - 1}) vs expected ({w[0]}, {w[1]})" in msg
    assert not os.path.exists(tmp_path / "out")
    # --allow-missing covers the deliberate gap only; the other two problems remain
    with pytest.raises(F.ConversionError, match="2 problem"):
        C.convert(
            str(tmp_path / "broken"),
            str(tmp_path / "out"),
            base_cfg=cf.tiny_cfg(),
            allow_missing=["action_head/transformer_blocks_1/ff_2/*"],
        )


def test_registered_rules_cover_every_module():
    """`rules.UNITS` holds one rule builder per top-level module of the param tree, and each
    naming's table fills exactly the modules it names, all registered."""
    from evojax.convert import rules
    from evojax.params import evojax_shapes

    assert set(rules.UNITS) == {p.split("/")[1] for p in evojax_shapes(cf.tiny_cfg())}
    for use_depth in (True, False):
        cfg = cf.tiny_cfg(use_depth)
        for naming in F.NAMINGS:
            if naming == "lerobot" and use_depth:
                continue
            nm = F.name_map(naming, cfg)
            assert set(nm.modules) <= set(rules.UNITS), naming
            assert {p.split("/")[1] for r in nm.rules for p in r.jax} == set(nm.modules), naming


def test_bad_inputs_raise(dirs, tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no mp_rank_00_model_states.pt"):
        F.detect(str(tmp_path))
    with pytest.raises(ValueError, match="cannot tell the checkpoint format"):
        F.detect_naming(["foo.weight"], "x.safetensors")
    with pytest.raises(ValueError, match="lerobot's Evo-1 layout has no depth"):
        F.name_map("lerobot", cf.tiny_cfg())
    with pytest.raises(
        ValueError, match=r"config.json: action_dim 7 != horizon 5 x per_action_dim 3"
    ):
        RC.from_reference({"horizon": 5, "per_action_dim": 3, "action_dim": 7})
    with pytest.raises(ValueError, match=r"key 'num_layers' must be an int"):
        RC.from_reference({"num_layers": "8"})
    with pytest.raises(ValueError, match=r"'libero' lacks 'action'"):
        CK.validate_norm_stats({"libero": {"observation.state": {"min": [0], "max": [1]}}})
    with pytest.raises(ValueError, match=r"min shape \(2,\) vs max shape \(3,\)"):
        CK.validate_norm_stats(
            {
                "a": {
                    "observation.state": {"min": [0, 1], "max": [1, 2, 3]},
                    "action": {"min": [0], "max": [1]},
                }
            }
        )
    with pytest.raises(ValueError, match=r"unknown SEMConfig keys \['bogus'\]"):
        CK.config_from_dict({"sem": {"bogus": 1}})
    assert cli([dirs["da3"], str(tmp_path / "x"), "--format", "lerobot"]) == 1
    assert "lerobot" in capsys.readouterr().err
    with pytest.raises(ValueError, match="container holds the reference layout only"):
        C.export(str(tmp_path), str(tmp_path / "y"), naming="da3", container="pt")


def test_config_json_and_reference_defaults(tmp_path):
    cfg = EvoDepthConfig.tiny(dtype=jnp.bfloat16, t_dtype=jnp.bfloat16)
    CK.save_config(str(tmp_path / "c.json"), cfg)
    assert CK.load_config(str(tmp_path / "c.json")) == cfg
    d = RC.from_reference({})  # every key absent: the reference model code's defaults
    e = d.expert
    assert (
        e.horizon,
        e.per_action_dim,
        e.state_dim,
        e.embed_dim,
        e.hidden_dim,
        e.state_hidden_dim,
        e.num_heads,
        e.num_layers,
        e.num_categories,
        e.dropout,
        e.ff_dim,
    ) == (16, 7, 7, 896, 1024, 1024, 8, 8, 1, 0.0, 3584)
    assert d.num_inference_steps == 50 and not d.use_depth and d.backbone.lm.num_layers == 14
    assert RC.from_reference({"action_horizon": 50, "horizon": 9}).expert.horizon == 50
    lr = RC.from_lerobot({"type": "evo1"})
    assert (lr.expert.horizon, lr.expert.per_action_dim, lr.num_inference_steps) == (50, 24, 32)
    assert (
        RC.from_reference(RC.to_reference(d), d) == d
        and RC.from_lerobot(RC.to_lerobot(lr), lr) == lr
    )


def test_sharded_safetensors_without_torch(dirs, converted, tmp_path):
    """A sharded (index.json) lerobot dir converts and exports in a process that never imports
    torch."""
    import subprocess
    import sys

    from safetensors.numpy import save_file

    src = str(tmp_path / "sharded")
    os.makedirs(src)
    tensors, _ = _st_tensors(os.path.join(dirs["lerobot"], "model.safetensors"))
    keys = list(tensors)
    wmap = {}
    for i, part in enumerate((keys[: len(keys) // 2], keys[len(keys) // 2 :])):
        fn = f"model-0000{i + 1}-of-00002.safetensors"
        save_file({k: tensors[k] for k in part}, os.path.join(src, fn))
        wmap.update({k: fn for k in part})
    with open(os.path.join(src, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {}, "weight_map": wmap}, f)
    with (
        open(os.path.join(dirs["lerobot"], "config.json")) as f1,
        open(os.path.join(src, "config.json"), "w") as f2,
    ):
        f2.write(f1.read())
    code = (
        "import sys\n"
        "from evojax.convert.__main__ import main\n"
        f"assert main([{src!r}, {str(tmp_path / 'ev')!r}, '--config', "
        f"{str(tmp_path / 'base.json')!r}]) == 0\n"
        f"assert main(['--to', 'lerobot', {str(tmp_path / 'ev')!r}, "
        f"{str(tmp_path / 'back')!r}]) == 0\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    CK.save_config(str(tmp_path / "base.json"), cf.tiny_cfg(use_depth=False))
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": os.getcwd()}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    _, v, _ = CK.load_checkpoint(str(tmp_path / "ev"))
    _, v_ref, _ = CK.load_checkpoint(converted["lerobot"][0])
    jax.tree_util.tree_map(np.testing.assert_array_equal, v, v_ref)
    back, _ = _st_tensors(str(tmp_path / "back" / "model.safetensors"))
    _assert_same_tensors(tensors, back, ordered=False)


def test_checkpoint_records_the_training_prompt_length(tmp_path):
    """Evaluation and serving must pad prompts as training did (the expert attends to every context
    token): the length is stored with the weights; earlier train.py checkpoints give it through
    training.json; converted reference weights default to 1024."""
    from evojax.testing.random_weights import random_variables, serving_tiny_config

    cfg = serving_tiny_config()
    v = random_variables(cfg)
    a = CK.Checkpoint(cfg, v, prompt_length=96).save(str(tmp_path / "a"))
    b = CK.Checkpoint(cfg, v).save(str(tmp_path / "b"))
    seq_len = lambda path: CK.Checkpoint.load(path).seq_len
    assert seq_len(a) == 96 and seq_len(b) == CK.REFERENCE_PROMPT_LENGTH == 1024
    with open(os.path.join(b, "training.json"), "w") as f:
        json.dump({"step": 1, "config": {"data": {"seq_len": 64}}}, f)
    assert seq_len(b) == 64 and CK.Checkpoint.load(b).prompt_length is None
    with open(os.path.join(b, "training.json"), "w") as f:
        json.dump({"step": 1, "config": {"data": {"seq_len": 0}}}, f)
    with pytest.raises(ValueError, match="training.json: the prompt length"):
        seq_len(b)
    with open(os.path.join(a, "tokenizer.json"), "w") as f:
        json.dump({"tokenizer": "x", "prompt_length": "96"}, f)
    with pytest.raises(ValueError, match="tokenizer.json: the prompt length"):
        seq_len(a)
    with pytest.raises(ValueError, match="prompt_length"):
        CK.save_checkpoint(str(tmp_path / "c"), cfg, v, prompt_length=0)


# -------------------------------------------------------------------------------- untrusted input


class _RunsCodeWhenUnpickled:
    """Unpickling it calls open(marker, 'w'): stands for any code a pickle can run."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return open, (self.marker, "w")


def test_checkpoint_cannot_enable_pickle(tmp_path, capsys):
    """A checkpoint dir whose conversion.json says trust_pickle next to a code-running
    deepspeed_meta.pt: export refuses (naming the file and --trust-pickle) and runs nothing; only
    --trust-pickle unpickles."""
    from evojax.testing.random_weights import write_random_checkpoint

    src = write_random_checkpoint(str(tmp_path / "ck"))
    marker = str(tmp_path / "code_ran")
    source = {"path": "x", "format": "reference", "container": "deepspeed", "hf_prefix": ""}
    with open(os.path.join(src, "conversion.json"), "w") as f:
        json.dump({"trust_pickle": True, "sources": [source]}, f)
    torch.save(
        {"step": 1, "payload": _RunsCodeWhenUnpickled(marker)},
        os.path.join(src, "deepspeed_meta.pt"),
    )
    assert cli(["--to", "reference", src, str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "deepspeed_meta.pt" in err and "--trust-pickle" in err
    assert not os.path.exists(marker)
    with pytest.raises(ValueError, match="deepspeed_meta.pt"):
        CK.Checkpoint.load(src, extras=True)
    assert not os.path.exists(marker)
    CK.Checkpoint.load(src)  # without the export fields, deepspeed_meta.pt is not read
    assert not os.path.exists(marker)
    # the explicit switch (the command line's --trust-pickle)
    CK.Checkpoint.load(src, extras=True, trust_pickle=True)
    assert os.path.exists(marker)


def test_truncated_files_are_named(dirs, converted, tmp_path, capsys):
    """A truncated .safetensors (source or the aside file) and a truncated JSON: the error names the
    file."""
    import shutil

    src = str(tmp_path / "cut")
    shutil.copytree(dirs["lerobot"], src)
    st = os.path.join(src, "model.safetensors")
    with open(st, "rb") as f:
        data = f.read()
    with open(st, "wb") as f:
        f.write(data[: len(data) - 1000])
    assert cli([src, str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert st in err and "SafetensorError" in err, err
    with pytest.raises(ValueError, match="cannot read"):
        F.SafetensorsSource(st)
    ck = str(tmp_path / "ck")
    shutil.copytree(converted["da3"][0], ck)
    aside = os.path.join(ck, "torch_aside.safetensors")
    with open(aside, "r+b") as f:
        f.truncate(40)
    with pytest.raises(ValueError, match="torch_aside.safetensors: cannot read"):
        CK.Checkpoint.load(ck, extras=True)
    with open(os.path.join(ck, "model_config.json"), "w") as f:
        f.write('{"format": ')
    with pytest.raises(ValueError, match="model_config.json: cannot read"):
        CK.load_checkpoint(ck)


def _lerobot_with(dirs, tmp_path, change):
    """The lerobot fixture rewritten after `change(tensors)`, and an evojax base config for it."""
    tensors, _ = _st_tensors(os.path.join(dirs["lerobot"], "model.safetensors"))
    change(tensors)
    src = cf.write_safetensors(
        str(tmp_path / "src"),
        {k: T(v) for k, v in tensors.items()},
        cf.lerobot_config(cf.tiny_cfg(use_depth=False)),
    )
    base = str(tmp_path / "base.json")
    CK.save_config(base, cf.tiny_cfg(use_depth=False))
    return src, base


def test_non_finite_tensor_fails_and_dtype_outlier_warns(dirs, tmp_path, capsys):
    key = "model.action_head.transformer_blocks.0.ff.0.weight"
    src, base = _lerobot_with(dirs, tmp_path, lambda t: t[key].fill(np.nan))
    assert cli([src, str(tmp_path / "nan"), "--config", base]) == 1
    err = capsys.readouterr().err
    size = np.prod(_st_tensors(src + "/model.safetensors")[0][key].shape)
    assert f"non-finite  {key}: {size} NaN" in err, err
    assert not os.path.exists(tmp_path / "nan")
    assert cli([src, str(tmp_path / "nan"), "--config", base, "--allow-non-finite"]) == 0
    capsys.readouterr()
    # the exporter refuses evojax weights holding NaN too
    with pytest.raises(F.ConversionError, match="non-finite  params/action_head/"):
        C.export(str(tmp_path / "nan"), str(tmp_path / "back"), naming="lerobot")
    assert C.export(
        str(tmp_path / "nan"), str(tmp_path / "back"), naming="lerobot", allow_non_finite=True
    )

    half = "model.action_head.transformer_blocks.1.ff.0.weight"
    src, base = _lerobot_with(
        dirs, tmp_path / "f16", lambda t: t.__setitem__(half, t[half].astype(np.float16))
    )
    assert cli([src, str(tmp_path / "f16out"), "--config", base]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and f"{half} (float16)" in err and "not float32" in err, err


def test_shard_index_naming_files_outside_the_checkpoint_is_refused(tmp_path):
    """weight_map names are read relative to the index's directory: '../' or an absolute path is
    refused before any file is opened; a shard that is a symlink (the Hugging Face cache's blobs)
    is read."""
    from safetensors.numpy import save_file

    blobs, ck = tmp_path / "blobs", tmp_path / "snapshots" / "rev"
    blobs.mkdir()
    ck.mkdir(parents=True)
    save_file({"w": np.arange(3, dtype=np.float32)}, str(blobs / "abc"))
    os.symlink(os.path.relpath(blobs / "abc", ck), ck / "model-1.safetensors")
    index = ck / "model.safetensors.index.json"
    for name in ("../../blobs/abc", str(blobs / "abc")):
        index.write_text(json.dumps({"weight_map": {"w": name}}))
        with pytest.raises(ValueError, match=r"names the shard .* outside the checkpoint dir"):
            F.SafetensorsSource(str(index))
    index.write_text(json.dumps({"weight_map": {"w": "model-1.safetensors"}}))
    assert F.SafetensorsSource(str(index)).get("w").tolist() == [0.0, 1.0, 2.0]
