"""The 'vlm' unit: InternVL3 = InternViT (`rules/intern_vit.py`) + mlp1 (`rules/projector.py`) +
the first `cfg.lm.num_layers` Qwen2 layers (`rules/qwen2.py`), in that key order."""

from __future__ import annotations

import numpy as np

from evojax.convert.rules.base import Rule, register
from evojax.convert.rules.intern_vit import vision_rules
from evojax.convert.rules.projector import projector_rules
from evojax.convert.rules.qwen2 import lm_rules


def _init(ucfg):
    b = ucfg.backbone
    s, tpi = b.vision.image_size, b.vision.tokens_per_image
    ids = np.zeros((1, tpi + 4), np.int32)
    ids[0, 1 : 1 + tpi] = b.img_context_id
    return (
        lambda m, *a: m.vlm(*a),
        (
            np.zeros((1, 1, s, s, 3), np.float32),
            ids,
            np.ones(ids.shape, bool),
            np.ones((1, 1), bool),
        ),
    )


@register("vlm", config=lambda cfg: cfg.backbone, init=_init)
def vlm_rules(cfg, naming: str, tprefix: str, jprefix: str = "params/vlm") -> list[Rule]:
    """InternVL3 (ViT + mlp1 + first `cfg.lm.num_layers` Qwen2 layers);
    naming 'original' or 'hf'."""
    if naming not in ("original", "hf"):
        raise ValueError(f"naming must be 'original' or 'hf', got {naming!r}")
    return (
        vision_rules(cfg.vision, naming, tprefix, jprefix)
        + projector_rules(naming, tprefix, jprefix)
        + lm_rules(cfg.lm, naming, tprefix, jprefix)
    )
