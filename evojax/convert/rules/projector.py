"""Conversion rules of the `mlp1` projector (`params/vlm/vision/mlp1`: LayerNorm, fc1, fc2), torch
`mlp1.{0,1,3}` ('original') or `multi_modal_projector.*` ('hf'). Part of the 'vlm' unit
(`rules/vlm.py`)."""

from __future__ import annotations

from evojax.convert.rules.base import Rule, dense, ln


def projector_rules(naming: str, tprefix: str, jprefix: str) -> list[Rule]:
    """Torch keys under `tprefix` (the InternVL3 model's own prefix), evojax leaves under
    `jprefix`/vision/mlp1."""
    t = tprefix
    if naming == "original":
        p_ln, p_fc1, p_fc2 = t + "mlp1.0", t + "mlp1.1", t + "mlp1.3"
    else:
        p_ln, p_fc1, p_fc2 = (
            t + "multi_modal_projector." + n for n in ("layer_norm", "linear_1", "linear_2")
        )
    jm = f"{jprefix}/vision/mlp1"
    return ln(p_ln, f"{jm}/norm") + dense(p_fc1, f"{jm}/fc1") + dense(p_fc2, f"{jm}/fc2")
