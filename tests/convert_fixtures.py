"""Tiny PyTorch checkpoints with the real key names, for the conversion tests.

Models come from transformers (InternVL, `-hf` naming), `depth_anything_3`
(DinoV2 backbone, DualDPT head, camera encoder/decoder) and the reference port in `torch_reference/`
(SEM + action head). Every float parameter is rounded to bf16 precision, so bf16 files are lossless
and fp32 torch runs see the same values. The original (remote-code) InternVL names are produced by
an independent rename of the HF names.
"""

from __future__ import annotations

import json
import os
import warnings
from collections import OrderedDict

import numpy as np
import torch
from safetensors.torch import save_file
from transformers import InternVLConfig, InternVLForConditionalGeneration

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from depth_anything_3.model.cam_dec import CameraDec
    from depth_anything_3.model.cam_enc import CameraEnc
    from depth_anything_3.model.dinov2 import vision_transformer as da3_vit
    from depth_anything_3.model.dualdpt import DualDPT

from torch_reference.evo_head import EvoHead

from evojax.models.backbone import IMG_CONTEXT_ID
from evojax.models.evo_depth import EvoDepthConfig

torch.set_num_threads(2)
DA3_TORCH_IMG = (
    70  # DA3 built for a 5x5 pos grid; evojax runs at 56 px (4x4), so pos_embed is interpolated
)


def tiny_cfg(use_depth: bool = True) -> EvoDepthConfig:
    return EvoDepthConfig.tiny(use_depth=use_depth)


def _randomize(model: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if (
                name.endswith(("norm1.weight", "norm2.weight", "norm.weight", "norm_out.weight"))
                or "layernorm" in name
                or name.endswith("layer_norm.weight")
            ):
                p.copy_(1.0 + 0.2 * r)
            elif name.endswith(("gamma", "lambda_1", "lambda_2", "ls1", "ls2")):
                p.copy_(0.5 + 0.3 * r)
            elif name.endswith("bias"):
                p.copy_(0.1 * r)
            elif p.ndim <= 1 or name.endswith(
                ("cls_token", "pos_embed", "camera_token", "position_embeddings")
            ):
                p.copy_(0.5 * r)
            else:
                p.copy_(r / np.sqrt(p[0].numel()))
        pe = [
            b for n, b in model.named_buffers() if n == "pe" or n.endswith(".pe")
        ]  # checkpoint buffers
        for p in (
            list(model.parameters()) + pe
        ):  # (not rotary inv_freq tables: those are recomputed)
            if p.is_floating_point():
                p.copy_(p.to(torch.bfloat16).to(p.dtype))


def hf_internvl_config(bb) -> InternVLConfig:
    """transformers' InternVLConfig matching a (tiny) evojax `BackboneConfig`, with one LM layer
    more than it keeps, eager attention everywhere."""
    vc, lc = bb.vision, bb.lm
    hf_cfg = InternVLConfig(
        vision_config=dict(
            hidden_size=vc.width,
            intermediate_size=vc.mlp_dim,
            num_hidden_layers=vc.depth,
            num_attention_heads=vc.num_heads,
            image_size=[vc.image_size] * 2,
            patch_size=[vc.patch_size] * 2,
            attention_bias=True,
            layer_norm_eps=vc.ln_eps,
            use_mean_pooling=True,
            hidden_act="gelu",
        ),
        text_config=dict(
            model_type="qwen2",
            hidden_size=lc.hidden,
            intermediate_size=lc.mlp_dim,
            num_hidden_layers=lc.num_layers + 1,
            num_attention_heads=lc.num_heads,
            num_key_value_heads=lc.num_kv_heads,
            vocab_size=lc.vocab_size,
            rms_norm_eps=lc.rms_eps,
            rope_parameters={"rope_theta": lc.rope_theta, "rope_type": "default"},
            tie_word_embeddings=False,
        ),
        image_token_id=IMG_CONTEXT_ID,
        downsample_ratio=vc.downsample_ratio,
        projector_hidden_act="gelu",
        vision_feature_layer=-1,
        vision_feature_select_strategy="default",
    )
    for c in (hf_cfg, hf_cfg.text_config, hf_cfg.vision_config):
        c._attn_implementation = "eager"
    return hf_cfg


def hf_internvl(cfg: EvoDepthConfig, seed: int = 0) -> InternVLForConditionalGeneration:
    """Tiny InternVL3 (`-hf` naming) with one LM layer more than the config keeps,
    and an lm_head."""
    hf_cfg = hf_internvl_config(cfg.backbone)
    torch.manual_seed(seed)
    model = InternVLForConditionalGeneration(hf_cfg).eval()
    _randomize(model, seed)
    return model


def sd(model: torch.nn.Module, prefix: str = "") -> OrderedDict[str, torch.Tensor]:
    return OrderedDict((prefix + k, v.detach().clone()) for k, v in model.state_dict().items())


_ORIGINAL = [  # HF-native -> InternVL remote-code names
    ("model.vision_tower.embeddings.cls_token", "vision_model.embeddings.class_embedding"),
    (
        "model.vision_tower.embeddings.position_embeddings",
        "vision_model.embeddings.position_embedding",
    ),
    (
        "model.vision_tower.embeddings.patch_embeddings.projection",
        "vision_model.embeddings.patch_embedding",
    ),
    ("model.vision_tower.encoder.layer.", "vision_model.encoder.layers."),
    ("attention.projection_layer", "attn.proj"),
    ("lambda_", "ls"),
    ("layernorm_before", "norm1"),
    ("layernorm_after", "norm2"),
    ("model.multi_modal_projector.layer_norm", "mlp1.0"),
    ("model.multi_modal_projector.linear_1", "mlp1.1"),
    ("model.multi_modal_projector.linear_2", "mlp1.3"),
    ("model.language_model.", "language_model.model."),
    ("lm_head.", "language_model.lm_head."),
]


def to_original_naming(hf: OrderedDict[str, torch.Tensor]) -> OrderedDict[str, torch.Tensor]:
    out = OrderedDict()
    pending = {}
    for k, v in hf.items():
        for a, b in _ORIGINAL:
            if a.startswith(("model.", "lm_head")):
                k = b + k[len(a) :] if k.startswith(a) else k
            else:
                k = k.replace(a, b)
        if ".attention." in k and k.endswith(
            (
                "q_proj.weight",
                "k_proj.weight",
                "v_proj.weight",
                "q_proj.bias",
                "k_proj.bias",
                "v_proj.bias",
            )
        ):
            base, n, kind = k.rsplit(".", 2)
            pending.setdefault((base, kind), {})[n[0]] = v
            if len(pending[(base, kind)]) == 3:
                qkv = pending.pop((base, kind))
                out[base.replace(".attention", ".attn") + f".qkv.{kind}"] = torch.cat(
                    [qkv[c] for c in "qkv"]
                )
            continue
        out[k] = v
    return out


def da3_modules(cfg: EvoDepthConfig, seed: int = 1):
    """(DinoV2 backbone, {'head', 'cam_enc', 'cam_dec'} modules) at tiny sizes."""
    ic = cfg.idem
    torch.manual_seed(seed)
    backbone = da3_vit.DinoVisionTransformer(
        img_size=DA3_TORCH_IMG,
        patch_size=ic.patch_size,
        embed_dim=ic.dim,
        depth=ic.depth,
        num_heads=ic.num_heads,
        mlp_ratio=ic.mlp_dim // ic.dim,
        alt_start=ic.alt_start,
        qknorm_start=ic.qknorm_start,
        rope_start=ic.rope_start,
    ).eval()
    _randomize(backbone, seed)
    others = {
        "head": DualDPT(dim_in=2 * ic.dim, features=8, out_channels=[4, 8, 8, 8]),
        "cam_enc": CameraEnc(dim_out=ic.dim, trunk_depth=1, num_heads=ic.num_heads),
        "cam_dec": CameraDec(dim_in=2 * ic.dim),
    }
    for i, m in enumerate(others.values()):
        _randomize(m, seed + 10 + i)
    return backbone, others


def da3_state_dict(backbone, others, prefix: str = "model.") -> OrderedDict[str, torch.Tensor]:
    out = sd(backbone, prefix + "backbone.pretrained.")
    for name, m in others.items():
        out.update(sd(m, f"{prefix}{name}."))
    return out


def evo_head(cfg: EvoDepthConfig, seed: int = 2) -> EvoHead:
    e = cfg.expert
    torch.manual_seed(seed)
    head = EvoHead(
        dim_in=2 * cfg.idem.dim,
        embed_dim=e.embed_dim,
        num_heads=e.num_heads,
        num_layers=e.num_layers,
        hidden_dim=e.hidden_dim,
        state_hidden_dim=e.state_hidden_dim,
        horizon=e.horizon,
        per_action_dim=e.per_action_dim,
        state_dim=e.state_dim,
        num_categories=e.num_categories,
        dropout=0.0,
    ).eval()
    _randomize(head, seed)
    return head


def reference_config_json(cfg: EvoDepthConfig) -> dict:
    """A config.json as the reference train.py writes it
    (argparse dict + horizon/per_action_dim/action_dim)."""
    e = cfg.expert
    return {
        "run_name": "tiny",
        "vlm_name": "OpenGVLab/InternVL3-1B",
        "use_da3": cfg.use_depth,
        "lr": 1e-5,
        "batch_size": 16,
        "finetune_action_head": True,
        "finetune_vlm": False,
        "num_layers": e.num_layers,
        "dropout": 0.2,
        "state_dim": e.state_dim,
        "embed_dim": e.embed_dim,
        "hidden_dim": e.hidden_dim,
        "state_hidden_dim": e.state_hidden_dim,
        "num_heads": e.num_heads,
        "horizon": e.horizon,
        "per_action_dim": e.per_action_dim,
        "action_dim": e.action_dim,
    }


NORM_STATS = {
    "libero": {
        "observation.state": {"min": [-1.0, 0.0, 0.5], "max": [1.0, 2.0, 0.75]},
        "action": {"min": [-0.5, -0.5], "max": [0.5, 0.25]},
    }
}


def reference_module(cfg, vlm, da3=None, head=None) -> OrderedDict[str, torch.Tensor]:
    """The DeepSpeed `module` dict (the reference checkpoint's names, docs/conversion.md) in
    bf16."""
    m = OrderedDict(
        (("embedder.model." + k), v)
        for k, v in to_original_naming(sd(vlm)).items()
        if "lm_head" not in k and f".layers.{cfg.backbone.lm.num_layers}." not in k
    )
    if cfg.use_depth:
        m.update(da3_state_dict(*da3, prefix="embedder.dpt_embedder.model.model."))
        m.update(sd(head.dpt_linear_film, "embedder.dpt_linear_film."))
    m.update(sd(head.action_head, "action_head."))
    return OrderedDict(
        (k, v.to(torch.bfloat16) if v.is_floating_point() else v) for k, v in m.items()
    )


def write_deepspeed(path: str, cfg, module, config: dict | None = None) -> str:
    os.makedirs(path, exist_ok=True)
    config = config if config is not None else reference_config_json(cfg)
    buffers = [k for k in module if k.endswith(".pe")]
    top = {
        "module": module,
        "buffer_names": buffers,
        "optimizer": None,
        "param_shapes": [OrderedDict((k, v.shape) for k, v in module.items() if k not in buffers)],
        "frozen_param_shapes": None,
        "shared_params": {},
        "frozen_param_fragments": None,
        "lr_scheduler": None,
        "data_sampler": None,
        "random_ltd": None,
        "sparse_tensor_module_names": set(),
        "skipped_steps": 3,
        "global_steps": 2500,
        "global_samples": 40000,
        "dp_world_size": 1,
        "mp_world_size": 1,
        "ds_config": {"bf16": {"enabled": True}, "zero_optimization": {"stage": 2}},
        "ds_version": "0.16.4",
        "step": 2500,
        "best_loss": 0.0123,
        "config": config,
    }
    torch.save(top, os.path.join(path, "mp_rank_00_model_states.pt"))
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    with open(os.path.join(path, "norm_stats.json"), "w") as f:
        json.dump(NORM_STATS, f, indent=2)
    with open(os.path.join(path, "checkpoint.json"), "w") as f:
        json.dump(
            {"type": "ds_model", "version": 0.0, "checkpoints": "mp_rank_00_model_states.pt"}, f
        )
    return path


def write_safetensors(path: str, tensors, config: dict | None = None, extra_files=()) -> str:
    os.makedirs(path, exist_ok=True)
    save_file(
        {k: v.contiguous() for k, v in tensors.items()},
        os.path.join(path, "model.safetensors"),
        metadata={"format": "pt"},
    )
    if config is not None:
        with open(os.path.join(path, "config.json"), "w") as f:
            json.dump(config, f, indent=2)
    for name in extra_files:
        with open(os.path.join(path, name), "w") as f:
            f.write("{}")
    return path


def lerobot_state_dict(cfg, vlm, head) -> OrderedDict[str, torch.Tensor]:
    """lerobot Evo-1 `model.safetensors`:
    Evo1Policy.model = Evo1Model(embedder.model = HF InternVLModel)."""
    out = OrderedDict()
    for k, v in sd(vlm.model, "model.embedder.model.").items():
        # lerobot truncates the LM in the module
        if f".layers.{cfg.backbone.lm.num_layers}." not in k:
            out[k] = v
    out.update(sd(head.action_head, "model.action_head."))
    return out


def lerobot_config(cfg) -> dict:
    e = cfg.expert
    return {
        "type": "evo1",
        "chunk_size": e.horizon,
        "n_action_steps": e.horizon,
        "max_state_dim": e.state_dim,
        "max_action_dim": e.per_action_dim,
        "vlm_model_name": "OpenGVLab/InternVL3-1B-hf",
        "vlm_num_layers": cfg.backbone.lm.num_layers,
        "embed_dim": e.embed_dim,
        "hidden_dim": e.hidden_dim,
        "state_hidden_dim": e.state_hidden_dim,
        "num_heads": e.num_heads,
        "num_layers": e.num_layers,
        "dropout": 0.0,
        "num_inference_timesteps": 32,
        "num_categories": 1,
    }
