"""The held-out metric: how far sampled action chunks are from demonstrations not trained on.

For N held-out windows (host numpy arrays):
  chunk (N, H, D) the policy's sampled chunk and actions (N, H, D) the demonstration's, both in
  normalized units (as the model predicts them); action_mask (N, H, D) or (N, D) bool, True on the
  native (unpadded) dims; execute_steps K: only the first K actions count (those eval executes);
  stages (N,) the task stage name of each window's state row (None where its dataset has no
  stage column); valid (N,) bool, the rows to count (False: padding, unreadable windows).

`holdout_mse(...)` -> {'mse': over every counted entry, 'mse_dim{d}': over action dim d's,
'mse_{stage}': over the windows of that stage}: the mean of (chunk - actions)^2 over the entries
(n, h < K, d) that are valid and unmasked; dims and stages without such entries are left out.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def holdout_mse(
    chunk,
    actions,
    action_mask,
    execute_steps: int,
    stages: Sequence[str | None] | None = None,
    valid=None,
) -> dict[str, float]:
    """The per-dim, per-stage and overall MSE of the module doc."""
    chunk, actions = np.asarray(chunk, np.float64), np.asarray(actions, np.float64)
    if chunk.ndim != 3 or chunk.shape != actions.shape:
        raise ValueError(f"chunk {chunk.shape}, actions {actions.shape}: expected (N, H, D) both")
    n, h, d = chunk.shape
    mask = np.asarray(action_mask, bool)
    mask = np.broadcast_to(mask[:, None] if mask.ndim == 2 else mask, (n, h, d))
    if execute_steps < 1:
        raise ValueError(f"execute_steps: expected a positive int, got {execute_steps}")
    k = min(int(execute_steps), h)
    counted = mask[:, :k]
    if valid is not None:
        counted = counted & np.asarray(valid, bool).reshape(n, 1, 1)
    sq = np.where(counted, (chunk[:, :k] - actions[:, :k]) ** 2, 0.0)
    total = int(counted.sum())
    if not total:
        raise ValueError("no valid, unmasked action entry to measure")
    out = {"mse": float(sq.sum() / total)}
    dim_sq, dim_n = sq.sum((0, 1)), counted.sum((0, 1))
    out.update({f"mse_dim{i}": float(dim_sq[i] / dim_n[i]) for i in range(d) if dim_n[i]})
    if stages is not None:
        if len(stages) != n:
            raise ValueError(f"stages: {len(stages)} names for {n} windows")
        row_sq, row_n = sq.sum((1, 2)), counted.sum((1, 2))
        labels = np.asarray(stages, object)
        for name in dict.fromkeys(s for s in stages if s is not None):
            sel = labels == name
            if row_n[sel].sum():
                out[f"mse_{name}"] = float(row_sq[sel].sum() / row_n[sel].sum())
    return out


def describe(metrics: dict[str, float]) -> str:
    """'mse 0.0123 (dims 0.01 0.02; reach 0.011, grasp 0.02)' from `holdout_mse`'s dict."""
    dims = [f"{v:.3g}" for k, v in metrics.items() if k.startswith("mse_dim")]
    stages = [
        f"{k[4:]} {v:.3g}" for k, v in metrics.items() if k != "mse" and not k.startswith("mse_dim")
    ]
    parts = ["dims " + " ".join(dims)] if dims else []
    parts += [", ".join(stages)] if stages else []
    return f"mse {metrics['mse']:.4g}" + (f" ({'; '.join(parts)})" if parts else "")
