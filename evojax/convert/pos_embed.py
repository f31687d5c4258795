"""PyTorch-exact bicubic resampling of DA3's positional-embedding table.

Depth-Anything-3 resizes its (1, 1 + M², D) `pos_embed` at every forward
(`interpolate_pos_encoding`); evojax does it once, at conversion, to the grid in use
(the 'idem' rules, `rules/idem.py`).
"""

from __future__ import annotations

import math

import numpy as np

_CUBIC_A = -0.75  # PyTorch's bicubic coefficient


def _fma(a: np.ndarray, b, c) -> np.ndarray:
    """fp32 a·b + c with one rounding (PyTorch's CPU build contracts these into FMAs)."""
    return (np.float64(a) * np.float64(b) + np.float64(c)).astype(np.float32)


def _cubic_weights(t: np.ndarray) -> np.ndarray:
    """Keys cubic convolution weights (..., 4) fp32 for taps floor-1..floor+2 at offset t (fp32),
    A = -0.75."""
    f = np.float32
    a = f(_CUBIC_A)

    def near(x):  # |x| <= 1: ((a+2)x - (a+3))x² + 1
        return _fma(_fma(a + f(2), x, -(a + f(3))) * x, x, f(1))

    def far(x):  # 1 < |x| < 2: ((ax - 5a)x + 8a)x - 4a
        return _fma(_fma(_fma(a, x, -f(5) * a), x, f(8) * a), x, -f(4) * a)

    x2 = f(1) - t
    return np.stack([far(t + f(1)), near(t), near(x2), far(x2 + f(1))], axis=-1)


def bicubic_matrix(n_in: int, n_out: int, scale_factor: float | None) -> np.ndarray:
    """(n_out, n_in) matrix of torch `interpolate(mode='bicubic', align_corners=False)` along one
    axis.

    With `scale_factor`, sources are src = (dst + 0.5) / scale_factor − 0.5 (PyTorch uses the given
    factor, not n_out/n_in); with None, the size ratio n_in/n_out. Taps are clamped to the border.
    Index and weight math follow PyTorch's CPU kernel (fp32 ratio, double source index cast to fp32,
    fp32 weights), so the weights agree with it to ~1 ulp.
    """
    ratio = np.float32(1.0 / scale_factor) if scale_factor else np.float32(n_in) / np.float32(n_out)
    dst = np.arange(n_out, dtype=np.float64)
    src = (np.float64(ratio) * (dst + 0.5) - 0.5).astype(np.float32)
    base = np.floor(src)
    w = _cubic_weights((src - base).astype(np.float32)).astype(np.float64)
    idx = np.clip(base.astype(np.int64)[:, None] + np.arange(-1, 3)[None, :], 0, n_in - 1)
    m = np.zeros((n_out, n_in), np.float64)
    np.add.at(m, (np.repeat(np.arange(n_out), 4), idx.ravel()), w.ravel())
    return m


def interpolate_pos_embed(pos_embed: np.ndarray, grid_out: int, offset: float = 0.1) -> np.ndarray:
    """DA3 `interpolate_pos_encoding` for a square grid:
    (1, 1 + M², D) -> (1, 1 + grid_out², D) fp32.

    Token 0 is kept; the M×M patch table is resized bicubically with scale_factor
    (grid_out + offset) / M on both axes (offset 0: plain size mode). Unchanged when M == grid_out.
    Computed in float64 from the fp32-cast table, returned as float32.
    """
    pe = np.asarray(pos_embed, dtype=np.float32)
    if pe.ndim != 3 or pe.shape[0] != 1:
        raise ValueError(f"pos_embed: expected (1, 1 + M², D), got {pe.shape}")
    n = pe.shape[1] - 1
    m = math.isqrt(n)
    if m * m != n:
        raise ValueError(f"pos_embed: expected (1, 1 + M², D) with a square grid, got {pe.shape}")
    if not isinstance(grid_out, (int, np.integer)) or grid_out < 1:
        raise ValueError(f"grid_out: expected a positive int, got {grid_out!r}")
    if m == grid_out:
        return pe.copy()
    scale = float(grid_out + offset) / m if offset else None
    if scale is not None and math.floor(m * scale) != grid_out:
        raise ValueError(
            f"grid_out: scale factor {scale} maps {m} to {math.floor(m * scale)}, not {grid_out}"
        )
    w = bicubic_matrix(m, grid_out, scale)
    patch = pe[0, 1:].astype(np.float64).reshape(m, m, -1)
    out = np.einsum("xj,yjd->yxd", w, np.einsum("yi,ijd->yjd", w, patch)).reshape(
        grid_out * grid_out, -1
    )
    return np.concatenate([pe[0, :1], out.astype(np.float32)], axis=0)[None]
