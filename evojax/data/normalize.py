"""State/action normalization with the reference's formulas, padding with masks,
norm_stats.json I/O.

bounds:      x_hat = clip(2 (x - min) / (max - min + 1e-8) - 1, -1, 1);
             inverse (x_hat + 1)/2 (max - min + 1e-8) + min
bounds_q99:  the same with q01/q99
normal:      x_hat = (x - mean) / (std + 1e-8);
             inverse x_hat (std + 1e-8) + mean
Stats are at native (unpadded) length;
padding to 24 dims happens AFTER normalization (zeros, mask False).

norm_stats.json, the reference's layout:
{embodiment: {"observation.state": {"min": [...], "max": [...], ...}, "action": {...}}}; we also
store mean, std, q01, q99 and count beside min/max.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

EPS = 1e-8
STATE, ACTION = "observation.state", "action"
_BOUNDS = {"bounds": ("min", "max"), "bounds_q99": ("q01", "q99")}


def _stat(stats: Mapping, name: str, dim: int, what: str) -> np.ndarray:
    if name not in stats:
        raise KeyError(f"{what}: norm stats lack {name!r} (have {sorted(stats)})")
    v = np.asarray(stats[name], np.float32).reshape(-1)
    if v.shape[0] < dim:
        raise ValueError(f"{what}.{name}: {v.shape[0]} values, data has {dim} dims")
    return v[:dim]


def normalize(x, stats: Mapping, kind: str = "bounds", what: str = "x", xp=np):
    """float32 (..., D) -> normalized float32 (..., D) with stats at length >= D (sliced to D);
    xp = numpy or jax.numpy (traceable: the rollout normalizes on device)."""
    x = xp.asarray(x, xp.float32)
    d = x.shape[-1]
    if kind in _BOUNDS:
        lo, hi = (xp.asarray(_stat(stats, n, d, what)) for n in _BOUNDS[kind])
        y = np.float32(2.0) * (x - lo) / (hi - lo + np.float32(EPS)) - np.float32(1.0)
        return xp.clip(y, -1.0, 1.0).astype(xp.float32)
    if kind == "normal":
        mean, std = (
            xp.asarray(_stat(stats, "mean", d, what)),
            xp.asarray(_stat(stats, "std", d, what)),
        )
        return ((x - mean) / (std + np.float32(EPS))).astype(xp.float32)
    raise ValueError(f"kind: expected bounds, bounds_q99 or normal, got {kind!r}")


def unnormalize(y, stats: Mapping, kind: str = "bounds", what: str = "x", xp=np):
    """Inverse of `normalize` on (..., D) (xp = numpy or jax.numpy);
    padded dims must be sliced off first."""
    y = xp.asarray(y, xp.float32)
    d = y.shape[-1]
    if kind in _BOUNDS:
        lo, hi = (xp.asarray(_stat(stats, n, d, what)) for n in _BOUNDS[kind])
        return (y + 1.0) / 2.0 * (hi - lo + EPS) + lo
    if kind == "normal":
        mean, std = (
            xp.asarray(_stat(stats, "mean", d, what)),
            xp.asarray(_stat(stats, "std", d, what)),
        )
        return y * (std + EPS) + mean
    raise ValueError(f"kind: expected bounds, bounds_q99 or normal, got {kind!r}")


def select_embodiment(stats: Mapping, key: str | None = None) -> tuple[str, Mapping]:
    """norm_stats {embodiment: {...}} -> (key, its stats): `key`,
    or the only embodiment when None."""
    if key is None:
        if len(stats) != 1:
            raise ValueError(
                f"norm_stats has {len(stats)} embodiments {sorted(stats)}; pick one (--embodiment)"
            )
        key = next(iter(stats))
    if key not in stats:
        raise ValueError(f"embodiment {key!r} not in norm_stats ({sorted(stats)})")
    return key, stats[key]


def pad_last(x: np.ndarray, dim: int, what: str = "x") -> tuple[np.ndarray, np.ndarray]:
    """(..., d) -> zero-padded float32 (..., dim) and bool mask (..., dim) True on the d native
    dims."""
    x = np.asarray(x, np.float32)
    d = x.shape[-1]
    if d > dim:
        raise ValueError(f"{what}: {d} dims exceed the configured maximum {dim}")
    out = np.zeros((*x.shape[:-1], dim), np.float32)
    mask = np.zeros((*x.shape[:-1], dim), bool)
    out[..., :d] = x
    mask[..., :d] = True
    return out, mask


def save_norm_stats(path: str | Path, stats: Mapping) -> None:
    """Write {embodiment: {feature: {stat: array}}} as norm_stats.json (lists, native length)."""
    out = {
        emb: {feat: {k: np.asarray(v).tolist() for k, v in s.items()} for feat, s in feats.items()}
        for emb, feats in stats.items()
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=2))


def validate_norm_stats(stats, where: str = "norm_stats.json") -> dict:
    """The one check of the norm_stats.json layout: {embodiment: {"observation.state": {"min":
    [...], "max": [...], ...}, "action": {...}}}, min/max 1-D of equal length; -> dict(stats)."""
    if not isinstance(stats, Mapping) or not stats:
        raise ValueError(
            f"{where}: expected a non-empty object {{embodiment: {{...}}}}, "
            f"got {type(stats).__name__}"
        )
    for emb, feats in stats.items():
        for feat in (STATE, ACTION):
            s = feats.get(feat) if isinstance(feats, Mapping) else None
            if not isinstance(s, Mapping) or "min" not in s or "max" not in s:
                raise ValueError(f"{where}: {emb!r} lacks {feat!r} with 'min' and 'max'")
            lo, hi = np.asarray(s["min"], np.float64), np.asarray(s["max"], np.float64)
            if lo.ndim != 1 or lo.shape != hi.shape:
                raise ValueError(
                    f"{where}: {emb!r}.{feat}: min shape {lo.shape} vs max shape {hi.shape}; "
                    "expected equal 1-D lists"
                )
    return dict(stats)


def load_norm_stats(path: str | Path) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """Read norm_stats.json (checked by `validate_norm_stats`) as float32 arrays."""
    path = Path(path)
    text = path.read_text()
    try:
        raw = json.loads(text)
    except ValueError as e:
        raise ValueError(f"{path}: cannot read it (not JSON: {e})") from e
    validate_norm_stats(raw, str(path))
    return {
        emb: {f: {k: np.asarray(v, np.float32) for k, v in s.items()} for f, s in feats.items()}
        for emb, feats in raw.items()
    }
