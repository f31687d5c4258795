"""The 'idem' unit: conversion rules of the DA3 DinoV2 backbone (`params/idem`), torch keys as in
the DA3 hub weights (`model.backbone.pretrained.*`) or under the reference's DA3 prefix; its
`pos_embed` is interpolated to the grid in use (`PosEmbed`, lossy)."""

from __future__ import annotations

import numpy as np

from evojax.convert.rules.base import (
    CONV,
    IDENT,
    PosEmbed,
    Rule,
    Transform,
    dense,
    fused_qkv,
    fused_qkv_bias,
    heads_out,
    ln,
    register,
)


def _init(ucfg):
    ic = ucfg.idem
    return (
        lambda m, x: m.idem(x),
        (np.zeros((1, 1, ic.image_size, ic.image_size, 3), np.float32),),
    )


@register("idem", config=lambda cfg: cfg.idem, init=_init)
def idem_rules(
    cfg, tprefix: str, jprefix: str = "params/idem", pos_transform: Transform | None = None
) -> list[Rule]:
    """DA3 DinoV2 backbone under e.g. 'model.backbone.pretrained.'."""
    t, j, h = tprefix, jprefix, cfg.num_heads
    rules = [
        Rule((t + "patch_embed.proj.weight",), (f"{j}/patch_embed/kernel",), CONV),
        Rule((t + "patch_embed.proj.bias",), (f"{j}/patch_embed/bias",), IDENT),
        Rule((t + "cls_token",), (f"{j}/cls_token",), IDENT),
        Rule(
            (t + "pos_embed",),
            (f"{j}/pos_embed",),
            pos_transform or PosEmbed(cfg.grid).transform(src_grid=cfg.pos_grid),
        ),
    ]
    rules += ln(t + "norm", f"{j}/norm")
    if cfg.alt_start != -1:
        rules.append(Rule((t + "camera_token",), (f"{j}/camera_token",), IDENT))
    for i in range(cfg.depth):
        p, q = f"{t}blocks.{i}.", f"{j}/blocks_{i}"
        rules += [
            Rule(
                (p + "attn.qkv.weight",), tuple(f"{q}/attn/{n}/kernel" for n in "qkv"), fused_qkv(h)
            ),
            Rule(
                (p + "attn.qkv.bias",),
                tuple(f"{q}/attn/{n}/bias" for n in "qkv"),
                fused_qkv_bias(h),
            ),
            Rule((p + "attn.proj.weight",), (f"{q}/attn/proj/kernel",), heads_out(h)),
            Rule((p + "attn.proj.bias",), (f"{q}/attn/proj/bias",), IDENT),
            Rule((p + "ls1.gamma",), (f"{q}/ls1",), IDENT),
            Rule((p + "ls2.gamma",), (f"{q}/ls2",), IDENT),
        ]
        if cfg.has_qk_norm(i):
            rules += ln(p + "attn.q_norm", f"{q}/attn/q_norm") + ln(
                p + "attn.k_norm", f"{q}/attn/k_norm"
            )
        rules += ln(p + "norm1", f"{q}/norm1") + ln(p + "norm2", f"{q}/norm2")
        rules += dense(p + "mlp.fc1", f"{q}/mlp/fc1") + dense(p + "mlp.fc2", f"{q}/mlp/fc2")
    return rules
