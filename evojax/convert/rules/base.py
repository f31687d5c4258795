"""What conversion rules are written in: `Transform`, `Rule`, the standard layouts, and the registry
of per-module rule builders.

A `Rule` ties torch key(s) to evojax leaf path(s) ('params/vlm/...', 'buffers/action_head/...')
through a `Transform` with `fwd` (torch arrays -> evojax arrays) and `inv` (evojax -> torch).
Layouts:
  Linear (out, in) <-> kernel (in, out); heads: (h·hd, in) <-> (in, h, hd),
  (out, h·hd) <-> (h, hd, out); fused qkv / in_proj rows [q; k; v] <-> three head-major kernels;
  Conv (O, I, kh, kw) <-> (kh, kw, I, O); buffers (1, L, E) <-> (L, E); DA3 pos_embed
  (1, 1 + M², D) -> interpolated (1, 1 + G², D)
  (lossy: the source tensor is kept aside and restored on export; a changed table is exported as the
  original plus the minimum-norm correction that reproduces it exactly under the same
  interpolation).

`register(module, config=..., init=...)` records the rule builder of one evojax top-level module
('vlm', 'idem', 'sem', 'action_head') in `UNITS`, with what a fresh init of that module needs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from evojax.convert.pos_embed import bicubic_matrix, interpolate_pos_embed

# ------------------------------------------------------------------------------------ transforms


@dataclasses.dataclass(frozen=True)
class Transform:
    """fwd: list of torch arrays -> list of evojax arrays;
    inv: the inverse (views where possible)."""

    name: str
    fwd: Callable[[list], list]
    inv: Callable[[list], list]
    lossy: bool = False  # fwd not invertible: the source tensors are kept aside for exact export


def _c(x):
    return np.ascontiguousarray(x)


IDENT = Transform("ident", lambda a: [a[0]], lambda a: [a[0]])
LINEAR = Transform("linear", lambda a: [_c(a[0].T)], lambda a: [a[0].T])
SQUEEZE0 = Transform("squeeze0", lambda a: [a[0][0]], lambda a: [a[0][None]])
CONV = Transform(
    "conv", lambda a: [_c(a[0].transpose(2, 3, 1, 0))], lambda a: [a[0].transpose(3, 2, 0, 1)]
)


def heads_in(h: int) -> Transform:
    """(h·hd, in) <-> (in, h, hd)."""
    return Transform(
        f"heads_in{h}",
        lambda a: [_c(a[0].T.reshape(a[0].shape[1], h, -1))],
        lambda a: [a[0].reshape(a[0].shape[0], -1).T],
    )


def heads_bias(h: int) -> Transform:
    return Transform(
        f"heads_bias{h}", lambda a: [a[0].reshape(h, -1)], lambda a: [a[0].reshape(-1)]
    )


def heads_out(h: int) -> Transform:
    """(out, h·hd) <-> (h, hd, out)."""
    return Transform(
        f"heads_out{h}",
        lambda a: [_c(a[0].T.reshape(h, -1, a[0].shape[0]))],
        lambda a: [a[0].reshape(-1, a[0].shape[-1]).T],
    )


def _split3(x):
    if x.shape[0] % 3:
        raise ValueError(f"cannot split {x.shape[0]} rows into q, k, v")
    return np.split(x, 3, axis=0)


def fused_qkv(h: int) -> Transform:
    """[Wq; Wk; Wv] (3·h·hd, in) <-> three (in, h, hd)."""
    t = heads_in(h)
    return Transform(
        f"fused_qkv{h}",
        lambda a: [t.fwd([w])[0] for w in _split3(a[0])],
        lambda a: [np.concatenate([t.inv([k])[0] for k in a], axis=0)],
    )


def fused_qkv_bias(h: int) -> Transform:
    return Transform(
        f"fused_qkv_bias{h}",
        lambda a: [b.reshape(h, -1) for b in _split3(a[0])],
        lambda a: [np.concatenate([b.reshape(-1) for b in a])],
    )


class PosEmbed:
    """DA3 pos_embed: (1, 1 + M², D) --bicubic (scale (G + 0.1) / M)--> (1, 1 + G², D) in fp32."""

    def __init__(self, grid: int):
        self.grid = grid

    def transform(
        self, original: np.ndarray | None = None, src_grid: int | None = None
    ) -> Transform:
        g = self.grid

        def fwd(a):  # fp32 whatever the source dtype: a derived table (the server runs DA3 in fp32)
            return [interpolate_pos_embed(a[0], g)]

        def inv(a):
            cur = a[0]
            if original is None:
                m = src_grid or g
                base = np.zeros((1, 1 + m * m, cur.shape[-1]), np.float32)
            else:
                base = original
            m = int(round((base.shape[1] - 1) ** 0.5))
            if m == g:
                return [cur]
            approx = interpolate_pos_embed(base, g).astype(cur.dtype)
            if original is not None and np.array_equal(
                approx.view(np.uint8), np.asarray(cur).view(np.uint8)
            ):
                return [original]
            # minimum-norm correction: W (g, m) has full row rank, so W·W⁺ = I and the result
            # interpolates to `cur` (up to rounding).
            w = bicubic_matrix(m, g, (g + 0.1) / m)
            wp = np.linalg.pinv(w)
            delta = np.asarray(cur, np.float64)[0, 1:] - np.asarray(approx, np.float64)[0, 1:]
            delta = delta.reshape(g, g, -1)
            corr = np.einsum("xj,yjd->yxd", wp, np.einsum("yi,ijd->yjd", wp, delta)).reshape(
                m * m, -1
            )
            out = np.asarray(base, np.float64).copy()
            out[0, 1:] += corr
            out[0, 0] = np.asarray(cur, np.float64)[0, 0]
            return [out.astype(cur.dtype)]

        return Transform("pos_embed", fwd, inv, lossy=True)


# ------------------------------------------------------------------------------------ rules


@dataclasses.dataclass(frozen=True)
class Rule:
    torch: tuple[str, ...]
    jax: tuple[str, ...]
    t: Transform


def ln(tp: str, jp: str, scale_only: bool = False) -> list[Rule]:
    """LayerNorm / RMSNorm `tp.weight` (and `tp.bias`) -> `jp/scale` (and `jp/bias`)."""
    out = [Rule((f"{tp}.weight",), (f"{jp}/scale",), IDENT)]
    if not scale_only:
        out.append(Rule((f"{tp}.bias",), (f"{jp}/bias",), IDENT))
    return out


def dense(tp: str, jp: str, bias: bool = True) -> list[Rule]:
    """Linear `tp.weight` (and `tp.bias`) -> `jp/kernel` (and `jp/bias`)."""
    out = [Rule((f"{tp}.weight",), (f"{jp}/kernel",), LINEAR)]
    if bias:
        out.append(Rule((f"{tp}.bias",), (f"{jp}/bias",), IDENT))
    return out


# ------------------------------------------------------------------------------------ registry


@dataclasses.dataclass(frozen=True)
class Unit:
    """The conversion rules of one evojax top-level module."""

    module: str  # 'vlm' | 'idem' | 'sem' | 'action_head': the leaves params/<module>/...
    rules: Callable[..., list[Rule]]  # the rule builder (its own arguments: sub-config, prefixes)
    config: Callable  # EvoDepthConfig -> the sub-config the module is built from
    # unrolled EvoDepthConfig -> (call on an EvoDepth model running the module, its dummy inputs)
    init: Callable[..., tuple[Callable, tuple]]


UNITS: dict[str, Unit] = {}


def register(module: str, *, config: Callable, init: Callable):
    """Decorator: records the decorated rule builder as `module`'s in `UNITS` (once per module)."""

    def deco(fn):
        if module in UNITS:
            raise ValueError(f"conversion rules for {module!r} registered twice")
        UNITS[module] = Unit(module, fn, config, init)
        return fn

    return deco
