"""Conversion rules per evojax module: one file per converted unit, each registering its rule
builder (`base.register`) in `UNITS`.

  base.py         Transform, Rule, the standard layouts (linear, heads, fused qkv, conv, pos_embed),
                  `ln` / `dense` rule helpers, the registry
  vlm.py          'vlm': InternVL3 = intern_vit.py (InternViT) + projector.py (mlp1) + qwen2.py
                  (Qwen2 embed_tokens, layers, norm)
  idem.py         'idem': DA3 DinoV2 backbone
  sem.py          'sem': depth-feature FiLM generator
  action_head.py  'action_head': flow-matching action expert (params and `pe` buffers)

Which units a torch layout holds, and under which prefixes, is `evojax.convert.formats.name_map`.
"""

from evojax.convert.rules.action_head import head_rules
from evojax.convert.rules.base import UNITS, Rule, Transform, Unit, register
from evojax.convert.rules.idem import idem_rules
from evojax.convert.rules.sem import sem_rules
from evojax.convert.rules.vlm import vlm_rules

__all__ = [
    "UNITS",
    "Rule",
    "Transform",
    "Unit",
    "head_rules",
    "idem_rules",
    "register",
    "sem_rules",
    "vlm_rules",
]
