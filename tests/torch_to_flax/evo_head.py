"""Evo-Depth SEM and action head: PyTorch state dict (numpy arrays) <-> evojax
`SEM` / `ActionExpert` trees.

Torch names (the reference checkpoint's, relative to `prefix`):
  SEM  (prefix e.g. 'embedder.dpt_linear_film.'): proj, norm, proj_c.0 .{weight, bias}
  head (prefix e.g. 'action_head.'): time_pos_enc.pe (1, 1000, E); action_encoder.pos_encoding.pe
  (1, H, E);
    transformer_blocks.N.{attn.in_proj_weight (3E, E) = [Wq; Wk; Wv], attn.in_proj_bias,
    attn.out_proj, norm1, norm2, ff.0, ff.2}; norm_out; seq_pool_proj; {mlp_head,
    state_encoder}.fc{1,2}; action_encoder.W{1,2,3}. Category-specific linears are
    `<name>.linear.{weight, bias}` for C = 1 and `<name>.{weight (C, in, out), bias (C, out)}`
    (not transposed) for C > 1.
Layouts: Linear (out, in) -> kernel (in, out); in_proj rows split in thirds (q, k, v),
each -> (E, heads, head_dim) head-major; out_proj -> (heads, head_dim, E); LayerNorm
weight -> scale. The `pe` buffers go to the 'buffers' collection as (L, E) fp32
(the checkpoint's bf16-rounded values are kept exactly). Array dtypes are kept
(cast the result as needed); the `*_from_torch` functions return (tree, unused keys under prefix)
and raise on missing keys (KeyError) or wrong shapes (ValueError).
"""

from __future__ import annotations

from collections.abc import Mapping

import flax.linen as nn
import numpy as np

from evojax.models.action_expert import ActionExpertConfig
from evojax.models.sem import SEMConfig
from torch_to_flax.layout import (
    StateDict,
    bias_heads,
    linear,
    linear_from_heads,
    linear_heads,
    split_rows,
)


def _dense(sd: StateDict, name: str, d_in: int, d_out: int) -> dict:
    return {
        "kernel": linear(sd(f"{name}.weight", (d_out, d_in))),
        "bias": sd(f"{name}.bias", (d_out,)),
    }


def _ln(sd: StateDict, name: str, d: int) -> dict:
    return {"scale": sd(f"{name}.weight", (d,)), "bias": sd(f"{name}.bias", (d,))}


def sem_params_from_torch(
    tensors: Mapping[str, np.ndarray],
    cfg: SEMConfig,
    *,
    prefix: str = "",
    source: str = "state dict",
) -> tuple[dict, list[str]]:
    """-> (params of `SEM(cfg)`, unused keys under prefix)."""
    sd = StateDict(tensors, prefix, source)
    e = cfg.embed_dim
    params = {
        "proj": _dense(sd, "proj", cfg.in_dim, e),
        "norm": _ln(sd, "norm", e),
        "proj_c": _dense(sd, "proj_c.0", e, 2 * e),
    }
    return params, sd.unused()


def _cat_linear(sd: StateDict, name: str, d_in: int, d_out: int, c: int) -> dict:
    if c == 1:
        return {"linear": _dense(sd, f"{name}.linear", d_in, d_out)}
    return {
        "weight": sd(f"{name}.weight", (c, d_in, d_out)),
        "bias": sd(f"{name}.bias", (c, d_out)),
    }


def _cat_mlp(sd: StateDict, name: str, d_in: int, d_hidden: int, d_out: int, c: int) -> dict:
    return {
        "fc1": _cat_linear(sd, f"{name}.fc1", d_in, d_hidden, c),
        "fc2": _cat_linear(sd, f"{name}.fc2", d_hidden, d_out, c),
    }


def _block(sd: StateDict, p: str, cfg: ActionExpertConfig) -> dict:
    e, n = cfg.embed_dim, cfg.num_heads
    ws = split_rows(sd(f"{p}attn.in_proj_weight", (3 * e, e)))
    bs = split_rows(sd(f"{p}attn.in_proj_bias", (3 * e,)))
    out = {
        name: {"kernel": linear_heads(w, n), "bias": bias_heads(b, n)}
        for name, w, b in zip("qkv", ws, bs)
    }
    out["out_proj"] = {
        "kernel": linear_from_heads(sd(f"{p}attn.out_proj.weight", (e, e)), n),
        "bias": sd(f"{p}attn.out_proj.bias", (e,)),
    }
    out["norm1"], out["norm2"] = _ln(sd, f"{p}norm1", e), _ln(sd, f"{p}norm2", e)
    out["ff_0"] = _dense(sd, f"{p}ff.0", e, cfg.ff_dim)
    out["ff_2"] = _dense(sd, f"{p}ff.2", cfg.ff_dim, e)
    return out


def action_expert_variables_from_torch(
    tensors: Mapping[str, np.ndarray],
    cfg: ActionExpertConfig,
    *,
    prefix: str = "",
    source: str = "state dict",
) -> tuple[dict, list[str]]:
    """-> ({'params': ..., 'buffers': ...} of `ActionExpert(cfg)`, unused keys under prefix)."""
    sd = StateDict(tensors, prefix, source)
    e, c, h = cfg.embed_dim, cfg.num_categories, cfg.horizon
    params = {
        "state_encoder": _cat_mlp(sd, "state_encoder", cfg.state_dim, cfg.state_hidden_dim, e, c),
        "action_encoder": {
            "W1": _cat_linear(sd, "action_encoder.W1", cfg.per_action_dim, e, c),
            "W2": _cat_linear(sd, "action_encoder.W2", e, e, c),
            "W3": _cat_linear(sd, "action_encoder.W3", e, e, c),
        },
        "norm_out": _ln(sd, "norm_out", e),
        "seq_pool_proj": _dense(sd, "seq_pool_proj", h * e, e),
        "mlp_head": _cat_mlp(sd, "mlp_head", e, cfg.hidden_dim, cfg.action_dim, c),
    }
    for i in range(cfg.num_layers):
        params[f"transformer_blocks_{i}"] = _block(sd, f"transformer_blocks.{i}.", cfg)
    t_pe = sd("time_pos_enc.pe", (1, cfg.num_time_positions, e))[0]
    a_pe = sd("action_encoder.pos_encoding.pe", (1, h, e))[0]
    buffers = {
        "time_pos_enc": {"pe": t_pe.astype(np.float32)},
        "action_encoder": {"pos_encoding": {"pe": a_pe.astype(np.float32)}},
    }
    return {"params": params, "buffers": buffers}, sd.unused()


# ---- evojax -> torch (round trips, exporting) ------------------------------------------------


def _np(x) -> np.ndarray:
    return np.asarray(x)


def _dense_to(out: dict, name: str, p: dict) -> None:
    out[f"{name}.weight"] = np.ascontiguousarray(_np(p["kernel"]).T)
    out[f"{name}.bias"] = _np(p["bias"])


def _ln_to(out: dict, name: str, p: dict) -> None:
    out[f"{name}.weight"], out[f"{name}.bias"] = _np(p["scale"]), _np(p["bias"])


def sem_params_to_torch(params: dict, *, prefix: str = "") -> dict[str, np.ndarray]:
    """Inverse of `sem_params_from_torch`."""
    params = nn.meta.unbox(params)
    out: dict[str, np.ndarray] = {}
    _dense_to(out, "proj", params["proj"])
    _ln_to(out, "norm", params["norm"])
    _dense_to(out, "proj_c.0", params["proj_c"])
    return {prefix + k: v for k, v in out.items()}


def _cat_to(out: dict, name: str, p: dict) -> None:
    if "linear" in p:
        _dense_to(out, f"{name}.linear", p["linear"])
    else:
        out[f"{name}.weight"], out[f"{name}.bias"] = _np(p["weight"]), _np(p["bias"])


def action_expert_variables_to_torch(
    variables: dict, cfg: ActionExpertConfig, *, prefix: str = ""
) -> dict[str, np.ndarray]:
    """Inverse of `action_expert_variables_from_torch` (buffers as (1, L, E) fp32)."""
    variables = nn.meta.unbox(variables)
    p, buf = variables["params"], variables["buffers"]
    out: dict[str, np.ndarray] = {"time_pos_enc.pe": _np(buf["time_pos_enc"]["pe"])[None]}
    for i in range(cfg.num_layers):
        blk, q = p[f"transformer_blocks_{i}"], f"transformer_blocks.{i}."
        e = cfg.embed_dim
        out[q + "attn.in_proj_weight"] = np.concatenate(
            [_np(blk[n]["kernel"]).reshape(e, e).T for n in "qkv"], axis=0
        )
        out[q + "attn.in_proj_bias"] = np.concatenate(
            [_np(blk[n]["bias"]).reshape(e) for n in "qkv"]
        )
        out[q + "attn.out_proj.weight"] = np.ascontiguousarray(
            _np(blk["out_proj"]["kernel"]).reshape(e, e).T
        )
        out[q + "attn.out_proj.bias"] = _np(blk["out_proj"]["bias"])
        _ln_to(out, q + "norm1", blk["norm1"])
        _ln_to(out, q + "norm2", blk["norm2"])
        _dense_to(out, q + "ff.0", blk["ff_0"])
        _dense_to(out, q + "ff.2", blk["ff_2"])
    _ln_to(out, "norm_out", p["norm_out"])
    _dense_to(out, "seq_pool_proj", p["seq_pool_proj"])
    for mlp in ("mlp_head", "state_encoder"):
        for fc in ("fc1", "fc2"):
            _cat_to(out, f"{mlp}.{fc}", p[mlp][fc])
    for w in ("W1", "W2", "W3"):
        _cat_to(out, f"action_encoder.{w}", p["action_encoder"][w])
    out["action_encoder.pos_encoding.pe"] = _np(buf["action_encoder"]["pos_encoding"]["pe"])[None]
    return {prefix + k: v for k, v in out.items()}
