"""Conversion rules of the truncated Qwen2 language model (`params/vlm/embed_tokens` and
`params/vlm/language_model`: the first `num_layers` decoder layers and the final norm), torch
`language_model.model.*` ('original') or `language_model.*` ('hf'). Part of the 'vlm' unit
(`rules/vlm.py`)."""

from __future__ import annotations

from evojax.convert.rules.base import IDENT, Rule, dense, heads_bias, heads_in, heads_out, ln


def lm_rules(lc, naming: str, tprefix: str, jprefix: str) -> list[Rule]:
    """`lc`: the LMConfig; torch keys under `tprefix` (the InternVL3 model's own prefix), evojax
    leaves under `jprefix`."""
    j = jprefix
    lm = tprefix + ("language_model.model." if naming == "original" else "language_model.")
    rules = [Rule((lm + "embed_tokens.weight",), (f"{j}/embed_tokens/embedding",), IDENT)]
    for i in range(lc.num_layers):
        p, q = f"{lm}layers.{i}.", f"{j}/language_model/layers_{i}"
        for n, nh in (("q", lc.num_heads), ("k", lc.num_kv_heads), ("v", lc.num_kv_heads)):
            rules += [
                Rule(
                    (f"{p}self_attn.{n}_proj.weight",),
                    (f"{q}/self_attn/{n}_proj/kernel",),
                    heads_in(nh),
                ),
                Rule(
                    (f"{p}self_attn.{n}_proj.bias",),
                    (f"{q}/self_attn/{n}_proj/bias",),
                    heads_bias(nh),
                ),
            ]
        rules.append(
            Rule(
                (f"{p}self_attn.o_proj.weight",),
                (f"{q}/self_attn/o_proj/kernel",),
                heads_out(lc.num_heads),
            )
        )
        for n in ("gate_proj", "up_proj", "down_proj"):
            rules += dense(f"{p}mlp.{n}", f"{q}/mlp/{n}", bias=False)
        rules += ln(p + "input_layernorm", f"{q}/input_layernorm", scale_only=True)
        rules += ln(
            p + "post_attention_layernorm", f"{q}/post_attention_layernorm", scale_only=True
        )
    rules += ln(lm + "norm", f"{j}/language_model/norm", scale_only=True)
    return rules
