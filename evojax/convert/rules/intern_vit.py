"""Conversion rules of the InternViT vision tower (`params/vlm/vision/vision_model`): patch, class
and position embeddings and the encoder layers, in InternVL3's two namings ('original' remote code,
'hf' transformers-native). Part of the 'vlm' unit (`rules/vlm.py`)."""

from __future__ import annotations

from evojax.convert.rules.base import (
    CONV,
    IDENT,
    Rule,
    dense,
    fused_qkv,
    fused_qkv_bias,
    heads_bias,
    heads_in,
    heads_out,
    ln,
)


def vision_rules(vc, naming: str, tprefix: str, jprefix: str) -> list[Rule]:
    """`vc`: the VisionConfig; torch keys under `tprefix` (the InternVL3 model's own prefix),
    evojax leaves under `jprefix`/vision/vision_model."""
    t = tprefix
    if naming == "original":
        ve, vl = t + "vision_model.embeddings.", t + "vision_model.encoder.layers."
        cls, patch, pos = ve + "class_embedding", ve + "patch_embedding", ve + "position_embedding"
    else:
        ve, vl = t + "vision_tower.embeddings.", t + "vision_tower.encoder.layer."
        cls, patch, pos = (
            ve + "cls_token",
            ve + "patch_embeddings.projection",
            ve + "position_embeddings",
        )
    jv = f"{jprefix}/vision/vision_model"
    rules = [
        Rule((cls,), (f"{jv}/class_embedding",), IDENT),
        Rule((pos,), (f"{jv}/position_embedding",), IDENT),
        Rule((patch + ".weight",), (f"{jv}/patch_embedding/kernel",), CONV),
        Rule((patch + ".bias",), (f"{jv}/patch_embedding/bias",), IDENT),
    ]
    h = vc.num_heads
    for i in range(vc.depth):
        p, q = f"{vl}{i}.", f"{jv}/layers_{i}"
        qkv = tuple(f"{q}/attn/{n}/kernel" for n in "qkv")
        qkv_b = tuple(f"{q}/attn/{n}/bias" for n in "qkv")
        if naming == "original":
            rules += [
                Rule((p + "attn.qkv.weight",), qkv, fused_qkv(h)),
                Rule((p + "attn.qkv.bias",), qkv_b, fused_qkv_bias(h)),
            ]
            proj, n1, n2, ls1, ls2 = p + "attn.proj", p + "norm1", p + "norm2", p + "ls1", p + "ls2"
        else:
            for n in "qkv":
                rules += [
                    Rule(
                        (f"{p}attention.{n}_proj.weight",), (f"{q}/attn/{n}/kernel",), heads_in(h)
                    ),
                    Rule((f"{p}attention.{n}_proj.bias",), (f"{q}/attn/{n}/bias",), heads_bias(h)),
                ]
            proj, n1, n2 = (
                p + "attention.projection_layer",
                p + "layernorm_before",
                p + "layernorm_after",
            )
            ls1, ls2 = p + "lambda_1", p + "lambda_2"
        rules += [
            Rule((proj + ".weight",), (f"{q}/attn/proj/kernel",), heads_out(h)),
            Rule((proj + ".bias",), (f"{q}/attn/proj/bias",), IDENT),
            Rule((ls1,), (f"{q}/ls1",), IDENT),
            Rule((ls2,), (f"{q}/ls2",), IDENT),
        ]
        rules += ln(n1, f"{q}/norm1") + ln(n2, f"{q}/norm2")
        rules += dense(p + "mlp.fc1", f"{q}/mlp/fc1") + dense(p + "mlp.fc2", f"{q}/mlp/fc2")
    return rules
