"""Layout transforms from PyTorch tensors (as numpy arrays) to evojax kernels,
and strict key access."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


class StateDict:
    """Read-once view of a flat {name: array} state dict with a prefix;
    reports missing/unused keys."""

    def __init__(
        self, tensors: Mapping[str, np.ndarray], prefix: str = "", source: str = "state dict"
    ):
        self._t = tensors
        self._prefix = prefix
        self._source = source
        self.used: set[str] = set()

    def __call__(self, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
        key = self._prefix + name
        if key not in self._t:
            raise KeyError(f"{self._source}: missing key {key!r}")
        arr = np.asarray(self._t[key])
        if shape is not None and tuple(arr.shape) != tuple(shape):
            raise ValueError(
                f"{self._source}: key {key!r} has shape {tuple(arr.shape)}, expected {tuple(shape)}"
            )
        self.used.add(key)
        return arr

    def has(self, name: str) -> bool:
        return self._prefix + name in self._t

    def unused(self) -> list[str]:
        return sorted(k for k in self._t if k.startswith(self._prefix) and k not in self.used)


def linear(w: np.ndarray) -> np.ndarray:
    """torch Linear weight (out, in) -> kernel (in, out)."""
    return np.ascontiguousarray(w.T)


def linear_heads(w: np.ndarray, heads: int) -> np.ndarray:
    """torch Linear weight (heads·hd, in) -> kernel (in, heads, hd)."""
    out, inp = w.shape
    return np.ascontiguousarray(w.T.reshape(inp, heads, out // heads))


def bias_heads(b: np.ndarray, heads: int) -> np.ndarray:
    return b.reshape(heads, -1)


def linear_from_heads(w: np.ndarray, heads: int) -> np.ndarray:
    """torch Linear weight (out, heads·hd) -> kernel (heads, hd, out)."""
    out, inp = w.shape
    return np.ascontiguousarray(w.T.reshape(heads, inp // heads, out))


def conv_patch(w: np.ndarray) -> np.ndarray:
    """torch Conv2d weight (O, I, kh, kw) -> patch kernel (kh, kw, I, O)."""
    return np.ascontiguousarray(w.transpose(2, 3, 1, 0))


def split_rows(w: np.ndarray, parts: int = 3) -> list[np.ndarray]:
    """Fused [q; k; v] rows (3·d, ...) -> [q, k, v]."""
    if w.shape[0] % parts:
        raise ValueError(f"cannot split {w.shape[0]} rows into {parts} equal parts")
    return np.split(w, parts, axis=0)
