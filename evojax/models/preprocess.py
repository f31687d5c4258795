"""Image preprocessing on device: separable resizing as two matmuls, then ImageNet normalization.

Images are channels-last uint8 `(..., H, W, 3)`. Resizing is `x -> Ry @ x @ Rx^T` per channel with
resize matrices built once in numpy per (in size, out size, method), mimicking the reference's
host libraries on uint8 images:
- `pil_bicubic`: Pillow's BICUBIC (a=-0.5; the support widens by the factor when shrinking, i.e.
  antialias; pixel centres at i+0.5; 22-bit fixed-point weights; horizontal then vertical pass,
  each rounded and clipped to uint8). Bit-exact: the integer weights are split into digits so the
  fp32 matmuls are exact and Pillow's fixed point is recombined in int32.
- `cv2_cubic`: OpenCV INTER_CUBIC as opencv-python runs it on x86 (through IPP): a=-0.75, 4 taps,
  no antialias, half-pixel centres, border replicate, float weights, one rounding at the end.
- `cv2_area`: OpenCV INTER_AREA for shrinking (box overlap weights, one rounding at the end).
All functions are jit-able (shapes and methods are static); matmuls run at fp32 HIGHEST precision.
docs/preprocessing.md has the measured differences to Pillow and OpenCV.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

ResizeMethod = Literal["pil_bicubic", "cv2_cubic", "cv2_area"]
METHODS: tuple[str, ...] = ("pil_bicubic", "cv2_cubic", "cv2_area")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
INTERNVL_SIZE = 448
DA3_PROCESS_RES = 504
DA3_PATCH_SIZE = 14

_PIL_PRECISION_BITS = 22  # Pillow Resample.c: 32 - 8 - 2


def _pil_bicubic_filter(x: np.ndarray) -> np.ndarray:
    a = -0.5
    x = np.abs(x)
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


def pil_taps(in_size: int, out_size: int) -> list[tuple[int, np.ndarray]]:
    """Pillow's precompute_coeffs + normalize_coeffs_8bpc per output pixel: (first input index,
    integer weights in units of 2^-22) as float64."""
    scale = in_size / out_size
    filterscale = max(scale, 1.0)
    support = 2.0 * filterscale
    ss = 1.0 / filterscale
    one = float(1 << _PIL_PRECISION_BITS)
    taps = []
    for o in range(out_size):
        center = (o + 0.5) * scale
        lo = max(int(center - support + 0.5), 0)  # C casts truncate toward zero
        hi = min(int(center + support + 0.5), in_size)
        w = _pil_bicubic_filter((np.arange(lo, hi) - center + 0.5) * ss)
        total = 0.0
        for v in w:  # sequential, as Pillow sums
            total += v
        w = w / total if total != 0.0 else w
        taps.append((lo, np.where(w < 0, np.trunc(-0.5 + w * one), np.trunc(0.5 + w * one))))
    return taps


def _pil_int_weights(in_size: int, out_size: int) -> np.ndarray:
    """Pillow's integer resize weights as a dense (out, in) matrix in units of 2^-22."""
    m = np.zeros((out_size, in_size), np.float64)
    for o, (lo, w) in enumerate(pil_taps(in_size, out_size)):
        m[o, lo : lo + len(w)] = w
    return m


def _cv2_cubic_matrix(in_size: int, out_size: int) -> np.ndarray:
    a = -0.75
    scale = 1.0 / (out_size / in_size)  # OpenCV: 1 / inv_scale, in double
    m = np.zeros((out_size, in_size), np.float64)
    for o in range(out_size):
        fx = (o + 0.5) * scale - 0.5
        sx = math.floor(fx)
        x = fx - sx
        c0 = ((a * (x + 1) - 5 * a) * (x + 1) + 8 * a) * (x + 1) - 4 * a
        c1 = ((a + 2) * x - (a + 3)) * x * x + 1
        c2 = ((a + 2) * (1 - x) - (a + 3)) * (1 - x) * (1 - x) + 1
        for k, c in enumerate((c0, c1, c2, 1.0 - c0 - c1 - c2)):
            m[o, min(max(sx - 1 + k, 0), in_size - 1)] += c  # border replicate
    return m


def _cv2_area_matrix(in_size: int, out_size: int) -> np.ndarray:
    if out_size > in_size:
        raise ValueError(f"cv2_area only shrinks: in_size {in_size} < out_size {out_size}")
    scale = 1.0 / (out_size / in_size)
    m = np.zeros((out_size, in_size), np.float64)
    for o in range(out_size):
        f1 = o * scale
        f2 = f1 + scale
        cell = min(scale, in_size - f1)
        s1, s2 = math.ceil(f1), math.floor(f2)
        s2 = min(s2, in_size - 1)
        s1 = min(s1, s2)
        if s1 - f1 > 1e-3:
            m[o, s1 - 1] += np.float32((s1 - f1) / cell)
        m[o, s1:s2] += np.float32(1.0 / cell)
        if f2 - s2 > 1e-3:
            m[o, s2] += np.float32(min(min(f2 - s2, 1.0), cell) / cell)
    return m


@functools.lru_cache(maxsize=128)
def resize_matrix(in_size: int, out_size: int, method: ResizeMethod) -> np.ndarray:
    """Read-only float32 (out_size, in_size) matrix R with resized = R @ x along one axis."""
    if not (
        isinstance(in_size, int) and isinstance(out_size, int) and in_size > 0 and out_size > 0
    ):
        raise ValueError(f"in_size/out_size: expected positive ints, got {in_size!r}, {out_size!r}")
    if method == "pil_bicubic":
        m = _pil_int_weights(in_size, out_size) / float(1 << _PIL_PRECISION_BITS)  # exact in fp32
    elif method == "cv2_cubic":
        m = _cv2_cubic_matrix(in_size, out_size)
    elif method == "cv2_area":
        m = _cv2_area_matrix(in_size, out_size)
    else:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    m = m.astype(np.float32)
    m.setflags(write=False)
    return m


@functools.lru_cache(maxsize=128)
def _pil_limbs(in_size: int, out_size: int) -> tuple[tuple[np.ndarray, ...], int]:
    """Pillow's integer weights k as balanced digits, k = sum_j d_j * base^j, and log2(base).

    Each digit matrix times uint8 pixels sums to integers below 2^24, so fp32 matmuls are exact
    whatever their summation order;
    recombining in int32 reproduces Pillow's fixed point bit for bit.
    """
    k = _pil_int_weights(in_size, out_size).astype(np.int64)
    for n in (2, 3, 4):
        bits = -(-(_PIL_PRECISION_BITS + 2) // n)
        base, rest, digits = 1 << bits, k.copy(), []
        for _ in range(n):
            d = ((rest + base // 2) % base) - base // 2
            digits.append(d)
            rest = (rest - d) // base
        if np.all(rest == 0) and all(255 * np.abs(d).sum(axis=1).max() < (1 << 24) for d in digits):
            out = tuple(np.asarray(d, np.float32) for d in digits)
            for d in out:
                d.setflags(write=False)
            return out, bits
    raise ValueError(
        f"pil_bicubic: cannot resize {in_size} -> {out_size} exactly (factor too large)"
    )


def _pil_pass(x: jax.Array, in_size: int, out_size: int, spec: str) -> jax.Array:
    """One exact Pillow 8-bit pass along the axis named in `spec`: round half up,
    clip to [0, 255]."""
    digits, bits = _pil_limbs(in_size, out_size)
    parts = [
        jnp.einsum(spec, x, jnp.asarray(d), precision=jax.lax.Precision.HIGHEST).astype(jnp.int32)
        for d in digits
    ]
    total = parts[-1]
    for part in reversed(parts[:-1]):
        total = (total << bits) + part
    total = (total + (1 << (_PIL_PRECISION_BITS - 1))) >> _PIL_PRECISION_BITS
    return jnp.clip(total, 0, 255).astype(jnp.float32)


def _check_images(images: jax.Array, name: str = "images") -> None:
    if images.ndim < 3 or images.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., H, W, 3), got {tuple(images.shape)}")
    if images.dtype != jnp.uint8:
        raise ValueError(f"{name}: expected dtype uint8, got {images.dtype}")
    if images.shape[-3] == 0 or images.shape[-2] == 0:
        raise ValueError(f"{name}: expected non-empty H and W, got {tuple(images.shape)}")


def _as_size(size: int | Sequence[int]) -> tuple[int, int]:
    hw = (size, size) if isinstance(size, (int, np.integer)) else tuple(size)
    if len(hw) != 2 or not all(isinstance(s, (int, np.integer)) and s > 0 for s in hw):
        raise ValueError(f"size: expected a positive int or (height, width), got {size!r}")
    return int(hw[0]), int(hw[1])


def _resize_float(x: jax.Array, size: tuple[int, int], method: str, quantize: bool) -> jax.Array:
    """Resize float32 (..., H, W, C) holding uint8 values;
    the reference's rounding if `quantize`."""
    (h, w), (oh, ow) = x.shape[-3:-1], size
    hi = jax.lax.Precision.HIGHEST
    if method == "pil_bicubic":
        # Pillow <= 12: horizontal pass to uint8, then vertical pass to uint8
        # (a pass is skipped when its size is unchanged). Pillow 13 runs the vertical pass first
        # when the height shrinks much more than the width (python-pillow/Pillow#9549);
        # the reference predates it.
        for n_in, n_out, spec in ((w, ow, "...hwc,vw->...hvc"), (h, oh, "...hwc,uh->...uwc")):
            if n_in != n_out:
                x = (
                    _pil_pass(x, n_in, n_out, spec)
                    if quantize
                    else jnp.einsum(
                        spec, x, jnp.asarray(resize_matrix(n_in, n_out, method)), precision=hi
                    )
                )
        return x
    if method not in ("cv2_cubic", "cv2_area"):
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if (oh, ow) == (h, w):  # cv::resize copies
        return x
    if method == "cv2_area" and (oh > h or ow > w):
        raise ValueError(f"method: cv2_area only shrinks, got ({h}, {w}) -> ({oh}, {ow})")
    # OpenCV keeps the intermediate at full precision and rounds once. Rounding: half to even
    # (cvRound / SIMD), except INTER_AREA's exact 2x2 fast path, which rounds (sum + 2) >> 2.
    # An axis of unchanged size has an identity matrix and is skipped.
    if ow != w:
        x = jnp.einsum(
            "...hwc,vw->...hvc", x, jnp.asarray(resize_matrix(w, ow, method)), precision=hi
        )
    if oh != h:
        x = jnp.einsum(
            "...hwc,uh->...uwc", x, jnp.asarray(resize_matrix(h, oh, method)), precision=hi
        )
    if not quantize:
        return x
    area_2x2 = method == "cv2_area" and (h, w) == (2 * oh, 2 * ow)
    return jnp.clip(jnp.floor(x + 0.5) if area_2x2 else jnp.round(x), 0, 255)


def resize_images(
    images: jax.Array, size: int | Sequence[int], method: ResizeMethod, *, quantize: bool = True
) -> jax.Array:
    """uint8 (..., H, W, 3) -> float32 (..., h, w, 3) resized with `method` to `size` = (h, w).

    With `quantize` (default) the result holds the reference's uint8 values (rounded, clipped);
    without, the raw float resample (Pillow's intermediate rounding skipped too).
    """
    images = jnp.asarray(images)
    _check_images(images)
    return _resize_float(images.astype(jnp.float32), _as_size(size), method, quantize)


def normalize_images(pixels: jax.Array, dtype=jnp.float32) -> jax.Array:
    """float (..., 3) in uint8 units -> (x/255 - mean)/std in fp32, as ToTensor + Normalize,
    cast to dtype."""
    x = jnp.asarray(pixels, jnp.float32) / jnp.float32(255.0)
    x = (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)
    return x.astype(dtype)


def unit_float_to_uint8(images: jax.Array) -> jax.Array:
    """Float images in [0, 1] -> uint8 by x*255 truncated,
    as torchvision's to_pil_image (exact for k/255)."""
    images = jnp.asarray(images)
    if not jnp.issubdtype(images.dtype, jnp.floating):
        raise ValueError(f"images: expected a floating dtype, got {images.dtype}")
    return jnp.clip(images.astype(jnp.float32) * jnp.float32(255.0), 0.0, 255.0).astype(jnp.uint8)


def preprocess_internvl(
    images: jax.Array, *, size: int = INTERNVL_SIZE, quantize: bool = True, dtype=jnp.float32
) -> jax.Array:
    """uint8 (..., H, W, 3) -> normalized (..., 448, 448, 3):
    InternVL's one-tile PIL bicubic resize."""
    return normalize_images(
        resize_images(images, (size, size), "pil_bicubic", quantize=quantize), dtype
    )


def _nearest_multiple(x: int, p: int) -> int:
    down = (x // p) * p
    up = down + p
    return up if abs(up - x) <= abs(x - down) else down


def da3_resize_plan(
    height: int, width: int, process_res: int = DA3_PROCESS_RES, patch_size: int = DA3_PATCH_SIZE
) -> list[tuple[tuple[int, int], str]]:
    """DA3's `upper_bound_resize` as resize steps [((h, w), method), ...], each to uint8.

    Longest side to `process_res` (cv2 INTER_CUBIC when enlarging, INTER_AREA otherwise; sides
    Python-rounded), then each side to its nearest multiple of `patch_size` (ties up), by cubic if
    any side grows, else area. Square 448 -> [((504, 504), 'cv2_cubic')].
    """
    for name, v in (
        ("height", height),
        ("width", width),
        ("process_res", process_res),
        ("patch_size", patch_size),
    ):
        if not (isinstance(v, (int, np.integer)) and v > 0):
            raise ValueError(f"{name}: expected a positive int, got {v!r}")
    steps: list[tuple[tuple[int, int], str]] = []
    h, w = int(height), int(width)
    longest = max(h, w)
    if longest != process_res:
        scale = process_res / float(longest)
        nh, nw = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
        steps.append(((nh, nw), "cv2_cubic" if scale > 1.0 else "cv2_area"))
        h, w = nh, nw
    nh, nw = max(1, _nearest_multiple(h, patch_size)), max(1, _nearest_multiple(w, patch_size))
    if (nh, nw) != (h, w):
        steps.append(((nh, nw), "cv2_cubic" if (nh > h or nw > w) else "cv2_area"))
    return steps


def preprocess_da3(
    images: jax.Array,
    *,
    process_res: int = DA3_PROCESS_RES,
    patch_size: int = DA3_PATCH_SIZE,
    quantize: bool = True,
    dtype=jnp.float32,
) -> jax.Array:
    """uint8 (..., H, W, 3) -> normalized (..., h, w, 3) as DA3's InputProcessor
    (504 for square inputs)."""
    images = jnp.asarray(images)
    _check_images(images)
    x = images.astype(jnp.float32)
    for size, method in da3_resize_plan(
        images.shape[-3], images.shape[-2], process_res, patch_size
    ):
        x = _resize_float(x, size, method, quantize)
    return normalize_images(x, dtype)
