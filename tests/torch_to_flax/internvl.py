"""InternVL3 (InternViT + mlp1 + Qwen2) PyTorch state dict -> evojax `VLBackbone` params.

Two namings are read:
  'original': InternVL's remote code and the Evo-Depth checkpoint (`vision_model.*` with fused
              `attn.qkv`, `mlp1.{0,1,3}`, `language_model.model.*`), under an optional prefix such
              as `embedder.model.`;
  'hf':       transformers-native InternVL (`vision_tower.*` with split q/k/v, `lambda_1/2`,
              `multi_modal_projector.*`, `language_model.*`), under e.g. `model.`.
LM layers beyond `cfg.lm.num_layers` and `lm_head` are ignored.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import numpy as np

from evojax.models.backbone import BackboneConfig
from evojax.models.stack import stack_layer_params
from torch_to_flax.layout import (
    StateDict,
    bias_heads,
    conv_patch,
    linear,
    linear_from_heads,
    linear_heads,
    split_rows,
)

Naming = Literal["original", "hf"]


def _ln(sd: StateDict, name: str) -> dict:
    return {"scale": sd(f"{name}.weight"), "bias": sd(f"{name}.bias")}


def _dense(sd: StateDict, name: str, bias: bool = True) -> dict:
    out = {"kernel": linear(sd(f"{name}.weight"))}
    if bias:
        out["bias"] = sd(f"{name}.bias")
    return out


def _vision_layer(sd: StateDict, p: str, heads: int, naming: Naming) -> dict:
    if naming == "original":
        qkv_w, qkv_b = split_rows(sd(f"{p}attn.qkv.weight")), split_rows(sd(f"{p}attn.qkv.bias"))
        proj, n1, n2, ls1, ls2 = f"{p}attn.proj", f"{p}norm1", f"{p}norm2", f"{p}ls1", f"{p}ls2"
    else:
        qkv_w = [sd(f"{p}attention.{n}_proj.weight") for n in "qkv"]
        qkv_b = [sd(f"{p}attention.{n}_proj.bias") for n in "qkv"]
        proj, n1, n2 = (
            f"{p}attention.projection_layer",
            f"{p}layernorm_before",
            f"{p}layernorm_after",
        )
        ls1, ls2 = f"{p}lambda_1", f"{p}lambda_2"
    attn = {
        n: {"kernel": linear_heads(w, heads), "bias": bias_heads(b, heads)}
        for n, w, b in zip("qkv", qkv_w, qkv_b)
    }
    attn["proj"] = {
        "kernel": linear_from_heads(sd(f"{proj}.weight"), heads),
        "bias": sd(f"{proj}.bias"),
    }
    return {
        "norm1": _ln(sd, n1),
        "norm2": _ln(sd, n2),
        "attn": attn,
        "ls1": sd(ls1),
        "ls2": sd(ls2),
        "mlp": {"fc1": _dense(sd, f"{p}mlp.fc1"), "fc2": _dense(sd, f"{p}mlp.fc2")},
    }


def _lm_layer(sd: StateDict, p: str, cfg) -> dict:
    a = f"{p}self_attn."
    attn = {
        "q_proj": {
            "kernel": linear_heads(sd(a + "q_proj.weight"), cfg.num_heads),
            "bias": bias_heads(sd(a + "q_proj.bias"), cfg.num_heads),
        },
        "k_proj": {
            "kernel": linear_heads(sd(a + "k_proj.weight"), cfg.num_kv_heads),
            "bias": bias_heads(sd(a + "k_proj.bias"), cfg.num_kv_heads),
        },
        "v_proj": {
            "kernel": linear_heads(sd(a + "v_proj.weight"), cfg.num_kv_heads),
            "bias": bias_heads(sd(a + "v_proj.bias"), cfg.num_kv_heads),
        },
        "o_proj": {"kernel": linear_from_heads(sd(a + "o_proj.weight"), cfg.num_heads)},
    }
    mlp = {n: _dense(sd, f"{p}mlp.{n}", bias=False) for n in ("gate_proj", "up_proj", "down_proj")}
    return {
        "input_layernorm": {"scale": sd(f"{p}input_layernorm.weight")},
        "post_attention_layernorm": {"scale": sd(f"{p}post_attention_layernorm.weight")},
        "self_attn": attn,
        "mlp": mlp,
    }


def backbone_params_from_torch(
    tensors: Mapping[str, np.ndarray],
    cfg: BackboneConfig,
    *,
    naming: Naming = "original",
    prefix: str = "",
    source: str = "state dict",
) -> tuple[dict, list[str]]:
    """Returns (params for `VLBackbone(cfg)`, unused keys under `prefix`: e.g. the LM layers beyond
    `cfg.lm.num_layers` and `lm_head`). Raises on missing keys or wrong shapes."""
    sd = StateDict(tensors, prefix, source)
    vc, lc = cfg.vision, cfg.lm
    if naming == "original":
        ve, vl, proj, lm = (
            "vision_model.embeddings.",
            "vision_model.encoder.layers.",
            "mlp1.",
            "language_model.model.",
        )
        cls, patch, pos = ve + "class_embedding", ve + "patch_embedding", ve + "position_embedding"
        p_ln, p_fc1, p_fc2 = proj + "0", proj + "1", proj + "3"
    elif naming == "hf":
        ve, vl, proj, lm = (
            "vision_tower.embeddings.",
            "vision_tower.encoder.layer.",
            "multi_modal_projector.",
            "language_model.",
        )
        cls, patch, pos = (
            ve + "cls_token",
            ve + "patch_embeddings.projection",
            ve + "position_embeddings",
        )
        p_ln, p_fc1, p_fc2 = proj + "layer_norm", proj + "linear_1", proj + "linear_2"
    else:
        raise ValueError(f"naming must be 'original' or 'hf', got {naming!r}")
    g = vc.grid
    vision_model = {
        "class_embedding": sd(cls, (1, 1, vc.width)),
        "position_embedding": sd(pos, (1, g * g + 1, vc.width)),
        "patch_embedding": {
            "kernel": conv_patch(
                sd(f"{patch}.weight", (vc.width, 3, vc.patch_size, vc.patch_size))
            ),
            "bias": sd(f"{patch}.bias"),
        },
    }
    for i in range(vc.depth):
        vision_model[f"layers_{i}"] = _vision_layer(sd, f"{vl}{i}.", vc.num_heads, naming)
    mlp1 = {"norm": _ln(sd, p_ln), "fc1": _dense(sd, p_fc1), "fc2": _dense(sd, p_fc2)}
    language_model = {
        f"layers_{i}": _lm_layer(sd, f"{lm}layers.{i}.", lc) for i in range(lc.num_layers)
    }
    language_model["norm"] = {"scale": sd(f"{lm}norm.weight", (lc.hidden,))}
    embed = {"embedding": sd(f"{lm}embed_tokens.weight", (lc.vocab_size, lc.hidden))}
    vision = {
        "vision_model": stack_layer_params(vision_model) if vc.scan_layers else vision_model,
        "mlp1": mlp1,
    }
    if lc.scan_layers:
        language_model = stack_layer_params(language_model)
    params = {"vision": vision, "embed_tokens": embed, "language_model": language_model}
    return params, sd.unused()
