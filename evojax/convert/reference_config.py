"""evojax `EvoDepthConfig` <-> the reference `config.json`
(Evo-Depth / Evo-1 training dirs, lerobot Evo-1).

Reference (`Evo_depth.__init__`): keys absent from config.json take the model-code defaults
(`REFERENCE_DEFAULTS`): horizon = config['action_horizon'] or config['horizon'] (16), per_action_dim
7, state_dim 7, embed_dim 896, hidden_dim 1024, state_hidden_dim 1024, num_heads 8, num_layers 8,
dropout 0.0, num_inference_timesteps 50, num_categories 1, use_da3 False. The FF width is
4·embed_dim. The VLM/DA3 sizes are fixed by the hub models (InternVL3-1B, 14 LM layers; DA3-BASE),
so they come from `base` (default `EvoDepthConfig.full()`).
lerobot (`Evo1Config`): chunk_size 50, max_action_dim 24, max_state_dim 24, vlm_num_layers 14,
dropout 0.0, num_inference_timesteps 32, the rest as above; no depth modules.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from evojax.models.evo_depth import EvoDepthConfig

REFERENCE_DEFAULTS = dict(
    horizon=16,
    per_action_dim=7,
    state_dim=7,
    embed_dim=896,
    hidden_dim=1024,
    state_hidden_dim=1024,
    num_heads=8,
    num_layers=8,
    dropout=0.0,
    num_inference_timesteps=50,
    num_categories=1,
    use_da3=False,
)
LEROBOT_DEFAULTS = dict(
    chunk_size=50,
    max_action_dim=24,
    max_state_dim=24,
    vlm_num_layers=14,
    embed_dim=896,
    hidden_dim=1024,
    state_hidden_dim=1024,
    num_heads=8,
    num_layers=8,
    dropout=0.0,
    num_inference_timesteps=32,
    num_categories=1,
)


def _int(d: Mapping, k: str, default, where: str) -> int:
    v = d.get(k, default)
    if v is None:
        v = default
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{where}: key {k!r} must be an int, got {v!r}")
    return v


def _base(base):
    if base is None:
        base = EvoDepthConfig.full()
    return base


def _with_expert(base, *, use_depth: bool, lm_layers: int | None, steps: int, **e):
    lm = (
        base.backbone.lm
        if lm_layers is None
        else dataclasses.replace(base.backbone.lm, num_layers=lm_layers)
    )
    backbone = dataclasses.replace(base.backbone, lm=lm)
    expert = dataclasses.replace(base.expert, ff_dim=4 * e["embed_dim"], **e)
    return dataclasses.replace(
        base, backbone=backbone, expert=expert, use_depth=use_depth, num_inference_steps=steps
    )


def from_reference(ref: Mapping[str, Any], base=None, where: str = "config.json"):
    """Evo-Depth / Evo-1 `config.json`
    (argparse dict + horizon, per_action_dim, action_dim) -> EvoDepthConfig."""
    if not isinstance(ref, Mapping):
        raise ValueError(f"{where}: expected a JSON object, got {type(ref).__name__}")
    base = _base(base)
    d = REFERENCE_DEFAULTS
    horizon = ref.get("action_horizon", ref.get("horizon", d["horizon"]))
    if not isinstance(horizon, int) or isinstance(horizon, bool):
        raise ValueError(f"{where}: horizon must be an int, got {horizon!r}")
    pad = _int(ref, "per_action_dim", d["per_action_dim"], where)
    if "action_dim" in ref and ref["action_dim"] != horizon * pad:
        raise ValueError(
            f"{where}: action_dim {ref['action_dim']} != horizon {horizon} x per_action_dim {pad}"
        )
    head = ref.get("action_head", "flowmatching")
    if str(head).lower() != "flowmatching":
        raise ValueError(f"{where}: action_head {head!r} is not supported (only 'flowmatching')")
    dropout = ref.get("dropout", d["dropout"])
    return _with_expert(
        base,
        use_depth=bool(ref.get("use_da3", d["use_da3"])),
        lm_layers=None,
        steps=_int(ref, "num_inference_timesteps", d["num_inference_timesteps"], where),
        embed_dim=_int(ref, "embed_dim", d["embed_dim"], where),
        hidden_dim=_int(ref, "hidden_dim", d["hidden_dim"], where),
        state_hidden_dim=_int(ref, "state_hidden_dim", d["state_hidden_dim"], where),
        num_heads=_int(ref, "num_heads", d["num_heads"], where),
        num_layers=_int(ref, "num_layers", d["num_layers"], where),
        num_categories=_int(ref, "num_categories", d["num_categories"], where),
        horizon=horizon,
        per_action_dim=pad,
        state_dim=_int(ref, "state_dim", d["state_dim"], where),
        dropout=float(dropout),
    )


def to_reference(cfg, base: Mapping[str, Any] | None = None) -> dict:
    """EvoDepthConfig -> reference config.json dict (`base`'s other keys kept);
    explicit for every model key."""
    e = cfg.expert
    if e.ff_dim != 4 * e.embed_dim:
        raise ValueError(
            f"expert.ff_dim {e.ff_dim} != 4 x embed_dim {e.embed_dim}: not expressible in the "
            "reference"
        )
    out = dict(base or {})
    out.pop("action_horizon", None)
    out.update(
        use_da3=cfg.use_depth,
        horizon=e.horizon,
        per_action_dim=e.per_action_dim,
        action_dim=e.action_dim,
        state_dim=e.state_dim,
        embed_dim=e.embed_dim,
        hidden_dim=e.hidden_dim,
        state_hidden_dim=e.state_hidden_dim,
        num_heads=e.num_heads,
        num_layers=e.num_layers,
        num_categories=e.num_categories,
        dropout=e.dropout,
        num_inference_timesteps=cfg.num_inference_steps,
        action_head="flowmatching",
    )
    return out


def from_lerobot(ref: Mapping[str, Any], base=None, where: str = "config.json"):
    """lerobot `Evo1Config` JSON -> EvoDepthConfig (use_depth False)."""
    base = _base(base)
    d = LEROBOT_DEFAULTS
    if ref.get("type", "evo1") != "evo1":
        raise ValueError(f"{where}: type {ref.get('type')!r} is not 'evo1'")
    return _with_expert(
        base,
        use_depth=False,
        lm_layers=_int(ref, "vlm_num_layers", d["vlm_num_layers"], where),
        steps=_int(ref, "num_inference_timesteps", d["num_inference_timesteps"], where),
        embed_dim=_int(ref, "embed_dim", d["embed_dim"], where),
        hidden_dim=_int(ref, "hidden_dim", d["hidden_dim"], where),
        state_hidden_dim=_int(ref, "state_hidden_dim", d["state_hidden_dim"], where),
        num_heads=_int(ref, "num_heads", d["num_heads"], where),
        num_layers=_int(ref, "num_layers", d["num_layers"], where),
        num_categories=_int(ref, "num_categories", d["num_categories"], where),
        horizon=_int(ref, "chunk_size", d["chunk_size"], where),
        per_action_dim=_int(ref, "max_action_dim", d["max_action_dim"], where),
        state_dim=_int(ref, "max_state_dim", d["max_state_dim"], where),
        dropout=float(ref.get("dropout", d["dropout"])),
    )


def to_lerobot(cfg, base: Mapping[str, Any] | None = None) -> dict:
    e = cfg.expert
    out = dict(base or {"type": "evo1"})
    out.update(
        chunk_size=e.horizon,
        max_action_dim=e.per_action_dim,
        max_state_dim=e.state_dim,
        vlm_num_layers=cfg.backbone.lm.num_layers,
        embed_dim=e.embed_dim,
        hidden_dim=e.hidden_dim,
        state_hidden_dim=e.state_hidden_dim,
        num_heads=e.num_heads,
        num_layers=e.num_layers,
        num_categories=e.num_categories,
        dropout=e.dropout,
        num_inference_timesteps=cfg.num_inference_steps,
    )
    return out
