"""Depth-Anything-3 DinoV2 backbone PyTorch state dict -> evojax `IDEM` params (test oracle).

Keys under a prefix such as `model.backbone.pretrained.` (DA3 hub weights) or the Evo-Depth
checkpoint's DA3 prefix. The checkpoint's `pos_embed` (1, 1 + M², D) is interpolated once, here, to
the grid in use, exactly as DA3's `interpolate_pos_encoding` does at every forward. An independent
hand-written mapping the tests compare with `evojax.convert.rules.idem`'s rules.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from evojax.convert.pos_embed import interpolate_pos_embed
from evojax.models.idem import IDEMConfig
from torch_to_flax.layout import (
    StateDict,
    bias_heads,
    conv_patch,
    linear,
    linear_from_heads,
    linear_heads,
    split_rows,
)


def _ln(sd: StateDict, name: str, dim: int) -> dict:
    return {"scale": sd(f"{name}.weight", (dim,)), "bias": sd(f"{name}.bias", (dim,))}


def idem_params_from_torch(
    state_dict: Mapping[str, np.ndarray], prefix: str, cfg: IDEMConfig, dtype=np.float32
) -> dict:
    """DA3 DinoV2 state dict (numpy arrays) -> `IDEM` params
    (plain nested dict, arrays cast to `dtype`).

    `prefix` e.g. 'model.backbone.pretrained.' (a missing trailing dot is added). qkv rows split in
    thirds then head-major; Linear (out, in) -> (in, out); conv (O, I, kh, kw) -> (kh, kw, I, O);
    `ls{1,2}.gamma` -> `ls{1,2}`; pos_embed interpolated from `cfg.pos_grid` to `cfg.grid`.
    Raises on missing keys, wrong shapes and unused keys under the prefix.
    """
    if prefix and not prefix.endswith("."):
        prefix += "."
    sd = StateDict(state_dict, prefix, source="DA3 state_dict")
    d, h, hd, p, g0 = cfg.dim, cfg.num_heads, cfg.head_dim, cfg.patch_size, cfg.pos_grid
    out: dict = {
        "patch_embed": {
            "kernel": conv_patch(sd("patch_embed.proj.weight", (d, 3, p, p))),
            "bias": sd("patch_embed.proj.bias", (d,)),
        },
        "cls_token": sd("cls_token", (1, 1, d)),
        "pos_embed": interpolate_pos_embed(sd("pos_embed", (1, 1 + g0 * g0, d)), cfg.grid),
        "norm": _ln(sd, "norm", d),
    }
    if cfg.alt_start != -1:
        out["camera_token"] = sd("camera_token", (1, 2, d))
    for i in range(cfg.depth):
        b = f"blocks.{i}."
        ws = split_rows(sd(b + "attn.qkv.weight", (3 * d, d)))
        bs = split_rows(sd(b + "attn.qkv.bias", (3 * d,)))
        attn = {
            n: {"kernel": linear_heads(w, h), "bias": bias_heads(bb, h)}
            for n, w, bb in zip("qkv", ws, bs)
        }
        attn["proj"] = {
            "kernel": linear_from_heads(sd(b + "attn.proj.weight", (d, d)), h),
            "bias": sd(b + "attn.proj.bias", (d,)),
        }
        if cfg.has_qk_norm(i):
            attn["q_norm"] = _ln(sd, b + "attn.q_norm", hd)
            attn["k_norm"] = _ln(sd, b + "attn.k_norm", hd)
        out[f"blocks_{i}"] = {
            "norm1": _ln(sd, b + "norm1", d),
            "norm2": _ln(sd, b + "norm2", d),
            "attn": attn,
            "ls1": sd(b + "ls1.gamma", (d,)),
            "ls2": sd(b + "ls2.gamma", (d,)),
            "mlp": {
                "fc1": {
                    "kernel": linear(sd(b + "mlp.fc1.weight", (cfg.mlp_dim, d))),
                    "bias": sd(b + "mlp.fc1.bias", (cfg.mlp_dim,)),
                },
                "fc2": {
                    "kernel": linear(sd(b + "mlp.fc2.weight", (d, cfg.mlp_dim))),
                    "bias": sd(b + "mlp.fc2.bias", (d,)),
                },
            },
        }
    unused = sd.unused()
    if unused:
        raise ValueError(
            f"state_dict: keys under {prefix!r} not used by IDEM(depth={cfg.depth}): {unused[:8]}"
            + (" ..." if len(unused) > 8 else "")
        )
    return _cast(out, dtype)


def _cast(tree, dtype):
    if isinstance(tree, dict):
        return {k: _cast(v, dtype) for k, v in tree.items()}
    return np.ascontiguousarray(np.asarray(tree, dtype=dtype))
