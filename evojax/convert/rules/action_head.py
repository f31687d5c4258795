"""The 'action_head' unit: conversion rules of the flow-matching action expert (`params/action_head`
and its two sinusoid `pe` tables in `buffers/action_head`), torch keys as in the reference's
`FlowmatchingActionHead`."""

from __future__ import annotations

import numpy as np

from evojax.convert.rules.base import (
    IDENT,
    SQUEEZE0,
    Rule,
    dense,
    fused_qkv,
    fused_qkv_bias,
    heads_out,
    ln,
    register,
)


def _init(ucfg):
    e = ucfg.expert
    return (
        lambda m, *a: m.action_head(*a),
        (
            np.zeros((1, 2, e.embed_dim), np.float32),
            np.zeros((1, e.state_dim), np.float32),
            np.zeros((1, e.horizon, e.per_action_dim), np.float32),
            np.full((1,), 0.5, np.float32),
        ),
    )


@register("action_head", config=lambda cfg: cfg.expert, init=_init)
def head_rules(cfg, tprefix: str, jprefix: str = "action_head") -> list[Rule]:
    """Flow-matching head (params and the two `pe` buffers)."""
    t, pj, bj = tprefix, f"params/{jprefix}", f"buffers/{jprefix}"

    def cat(tp, jp):
        if cfg.num_categories == 1:
            return dense(tp + ".linear", jp + "/linear")
        return [
            Rule((tp + ".weight",), (jp + "/weight",), IDENT),
            Rule((tp + ".bias",), (jp + "/bias",), IDENT),
        ]

    rules = [
        Rule((t + "time_pos_enc.pe",), (f"{bj}/time_pos_enc/pe",), SQUEEZE0),
        Rule(
            (t + "action_encoder.pos_encoding.pe",),
            (f"{bj}/action_encoder/pos_encoding/pe",),
            SQUEEZE0,
        ),
    ]
    for i in range(cfg.num_layers):
        p, q = f"{t}transformer_blocks.{i}.", f"{pj}/transformer_blocks_{i}"
        rules += [
            Rule(
                (p + "attn.in_proj_weight",),
                tuple(f"{q}/{n}/kernel" for n in "qkv"),
                fused_qkv(cfg.num_heads),
            ),
            Rule(
                (p + "attn.in_proj_bias",),
                tuple(f"{q}/{n}/bias" for n in "qkv"),
                fused_qkv_bias(cfg.num_heads),
            ),
            Rule(
                (p + "attn.out_proj.weight",), (f"{q}/out_proj/kernel",), heads_out(cfg.num_heads)
            ),
            Rule((p + "attn.out_proj.bias",), (f"{q}/out_proj/bias",), IDENT),
        ]
        rules += ln(p + "norm1", f"{q}/norm1") + ln(p + "norm2", f"{q}/norm2")
        rules += dense(p + "ff.0", f"{q}/ff_0") + dense(p + "ff.2", f"{q}/ff_2")
    rules += ln(t + "norm_out", f"{pj}/norm_out") + dense(
        t + "seq_pool_proj", f"{pj}/seq_pool_proj"
    )
    for m in ("mlp_head", "state_encoder"):
        for fc in ("fc1", "fc2"):
            rules += cat(f"{t}{m}.{fc}", f"{pj}/{m}/{fc}")
    for w in ("W1", "W2", "W3"):
        rules += cat(f"{t}action_encoder.{w}", f"{pj}/action_encoder/{w}")
    return rules
