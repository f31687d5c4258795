"""Video test frames that survive lossy encoding: `color_frames` writes integers as uniform colours,
`frame_value` reads them back (tests of the LeRobot readers and the loader)."""

from __future__ import annotations

import numpy as np


def color_frames(values: np.ndarray, hw: tuple[int, int] = (32, 32)) -> np.ndarray:
    """Uniform test frames identifying integers v (T,) in [0, 127]: RGB = (2v, v, 255 - 2v),
    uint8 (T, H, W, 3).

    Uniform colours survive yuv420p encoding to within a few levels; `frame_value` inverts it.
    """
    v = np.asarray(values, np.int64)
    if np.any((v < 0) | (v > 127)):
        raise ValueError("values: expected integers in [0, 127]")
    rgb = np.stack([2 * v, v, 255 - 2 * v], -1).astype(np.uint8)
    return np.broadcast_to(rgb[:, None, None, :], (len(v), *hw, 3)).copy()


def frame_value(frame: np.ndarray) -> float:
    """The value v a `color_frames` frame encodes (mean of R/2, G, (255 - B)/2)."""
    f = np.asarray(frame, np.float64).reshape(-1, 3).mean(0)
    return float((f[0] / 2 + f[1] + (255 - f[2]) / 2) / 3)
