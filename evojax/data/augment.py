"""The reference's image augmentation on device, batched, deterministic given an RNG key.

Reference (per view, independently): with p = 0.5
    RandomResizedCrop(S, scale=(0.95, 1), ratio=(3/4, 4/3), bicubic) -> RandomRotation(+-5 deg,
    bicubic, fill 0) -> ColorJitter(brightness 0.3, contrast 0.4, saturation 0.5, hue 0.08)
else Resize((S, S), bicubic). Inputs there are PIL images, so we follow Pillow's uint8 semantics:
- crop + resize: Pillow's BICUBIC resize (a = -0.5, 22-bit fixed-point weights, horizontal then
  vertical pass, each rounded to uint8), bit-exact (integer weights split into 8-bit digits for
  fp32 matmuls).
- rotation: Pillow's affine BICUBIC (a = -1 cubic on a 4x4 clamped neighbourhood, pixel centres at
  +0.5, samples outside the image -> fill 0, truncation to uint8) about the centre (W/2, H/2).
- ColorJitter: the four ops in a random order (torchvision randperm(4)), factors brightness
  U(0.7, 1.3), contrast U(0.6, 1.4), saturation U(0.5, 1.5), hue U(-0.08, 0.08); each is Pillow's
  ImageEnhance blend(degenerate, img, f) = trunc(clip(d + f (img - d))), with degenerate black
  (brightness), the rounded mean of the L image (contrast), the L image (saturation, L = (19595 R +
  38470 G + 7471 B + 2^15) >> 16); hue goes through Pillow's HSV and adds uint8(trunc(255 h)) mod
  256.
Unaugmented views are resized to S with Pillow bicubic (a no-op when already S x S).
Random parameters come from jax.random, so values differ from torch's RNG but follow the same laws.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields

import jax
import jax.numpy as jnp
import numpy as np

from evojax.models.preprocess import pil_taps, resize_images


@dataclass(frozen=True)
class AugmentConfig:
    """Switch and parameters (the reference's defaults); `size` is the output side S. The fields
    after `size` are the training config's `augment` section (`augment_params`)."""

    enabled: bool = True
    p: float = 0.5
    size: int = 448
    scale: tuple[float, float] = (0.95, 1.0)
    ratio: tuple[float, float] = (3 / 4, 4 / 3)
    degrees: float = 5.0
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.5
    hue: float = 0.08


def augment_params() -> dict:
    """The augmentation's tunable parameters and their defaults, the reference's: {name: value}
    for every AugmentConfig field but the switch (`enabled`) and the output side (`size`), which
    the trainer sets from config.use_augmentation and the model's image size."""
    defaults = AugmentConfig()
    return {
        f.name: getattr(defaults, f.name)
        for f in fields(AugmentConfig)
        if f.name not in ("enabled", "size")
    }


def augment_config(section, *, enabled: bool, size: int) -> AugmentConfig:
    """The AugmentConfig of a training config's `augment` section (None, as in configs written
    before the section existed: the defaults); sequences (lists after JSON) become tuples."""
    params = {
        k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in (section or {}).items()
    }
    return AugmentConfig(enabled=enabled, size=size, **params)


# ---- random parameters (torchvision's laws)


def crop_params(key, h: int, w: int, scale, ratio, attempts: int = 10):
    """RandomResizedCrop.get_params -> (top, left, height, width) int32 scalars (traced)."""
    ka, kr, ki, kj = jax.random.split(key, 4)
    area = h * w
    target = area * jax.random.uniform(ka, (attempts,), minval=scale[0], maxval=scale[1])
    logr = jax.random.uniform(kr, (attempts,), minval=math.log(ratio[0]), maxval=math.log(ratio[1]))
    aspect = jnp.exp(logr)
    cw = jnp.round(jnp.sqrt(target * aspect)).astype(jnp.int32)
    ch = jnp.round(jnp.sqrt(target / aspect)).astype(jnp.int32)
    ok = (cw > 0) & (cw <= w) & (ch > 0) & (ch <= h)
    first = jnp.argmax(ok)
    any_ok = ok.any()
    # Fallback (no attempt fits): centre crop at the clamped ratio.
    in_ratio = w / h
    if in_ratio < ratio[0]:
        fw, fh = w, int(round(w / ratio[0]))
    elif in_ratio > ratio[1]:
        fh, fw = h, int(round(h * ratio[1]))
    else:
        fw, fh = w, h
    ch = jnp.where(any_ok, ch[first], fh)
    cw = jnp.where(any_ok, cw[first], fw)
    top = jnp.where(any_ok, jax.random.randint(ki, (), 0, h - ch + 1), (h - fh) // 2)
    left = jnp.where(any_ok, jax.random.randint(kj, (), 0, w - cw + 1), (w - fw) // 2)
    return top.astype(jnp.int32), left.astype(jnp.int32), ch.astype(jnp.int32), cw.astype(jnp.int32)


# ---- crop + Pillow bicubic resize


def _pil_taps(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pillow's resize taps (`evojax.models.preprocess.pil_taps`) packed: first tap (out,),
    int weights (out, K)."""
    taps = pil_taps(in_size, out_size)
    weights = np.zeros((out_size, max(len(w) for _, w in taps)), np.float64)
    for o, (_, w) in enumerate(taps):
        weights[o, : len(w)] = w
    return np.asarray([lo for lo, _ in taps], np.int32), weights


@functools.lru_cache(maxsize=16)
def pil_tap_table(lmin: int, lmax: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """For crop lengths lmin..lmax: first taps int32 (L, out) and integer weights fp32
    (L, out, K)."""
    per = [_pil_taps(n, out_size) for n in range(lmin, lmax + 1)]
    k = max(w.shape[1] for _, w in per)
    first = np.stack([f for f, _ in per])
    weights = np.stack([np.pad(w, ((0, 0), (0, k - w.shape[1]))) for _, w in per]).astype(
        np.float32
    )
    return first, weights


def _min_crop_side(h: int, w: int, scale, ratio) -> tuple[int, int]:
    """Smallest crop height and width RandomResizedCrop can return (attempts and fallback)."""
    mh = int(math.floor(math.sqrt(scale[0] * h * w / ratio[1]))) - 1
    mw = int(math.floor(math.sqrt(scale[0] * h * w * ratio[0]))) - 1
    fw, fh = w, h
    if w / h < ratio[0]:
        fh = int(round(w / ratio[0]))
    elif w / h > ratio[1]:
        fw = int(round(h * ratio[1]))
    return max(1, min(mh, fh, h)), max(1, min(mw, fw, w))


def crop_resize_matrix(start, length, in_size: int, out_size: int, lmin: int = 1) -> jax.Array:
    """(out_size, in_size) Pillow integer weights K (fp32, |K| < 2^24) resizing
    x[start:start+length].

    Resized = (K @ x + 2^21) >> 22, clipped to uint8 (Pillow's 22-bit fixed point);
    length in [lmin, in_size].
    """
    first, weights = pil_tap_table(int(lmin), int(in_size), int(out_size))
    li = jnp.clip(length - lmin, 0, first.shape[0] - 1)
    f = jnp.asarray(first)[li] + start  # (out,)
    wk = jnp.asarray(weights)[li]  # (out, K)
    pos = f[:, None] + jnp.arange(wk.shape[1], dtype=jnp.int32)[None, :]  # (out, K)
    onehot = pos[:, :, None] == jnp.arange(in_size, dtype=jnp.int32)[None, None, :]
    return jnp.einsum(
        "ok,oki->oi", wk, onehot.astype(jnp.float32), precision=jax.lax.Precision.HIGHEST
    )


def _pil_pass(x, k, spec: str):
    """One exact Pillow pass: K split into 8-bit digits so every fp32 partial sum is an exact
    integer."""
    hi = jax.lax.Precision.HIGHEST
    k2 = jnp.round(k / 65536.0)
    r = k - k2 * 65536.0
    k1 = jnp.round(r / 256.0)
    k0 = r - k1 * 256.0
    total = jnp.zeros((), jnp.int32)
    for d, sh in ((k2, 16), (k1, 8), (k0, 0)):
        total = total + (jnp.einsum(spec, x, d, precision=hi).astype(jnp.int32) << sh)
    return jnp.clip((total + (1 << 21)) >> 22, 0, 255).astype(jnp.float32)


def crop_resize(img, top, left, ch, cw, size: int, min_side: tuple[int, int] = (1, 1)):
    """float (H, W, 3) uint8 values -> (size, size, 3): crop [top:top+ch, left:left+cw],
    Pillow bicubic.

    min_side = the smallest (ch, cw) that can occur (sizes the weight tables).
    """
    h, w = img.shape[:2]
    x = _pil_pass(img, crop_resize_matrix(left, cw, w, size, min_side[1]), "hwc,vw->hvc")
    return _pil_pass(x, crop_resize_matrix(top, ch, h, size, min_side[0]), "hwc,uh->uwc")


# ---- rotation (Pillow affine bicubic)


def _cubic_m1(v1, v2, v3, v4, d):
    p2 = -v1 + v3
    p3 = 2.0 * (v1 - v2) + v3 - v4
    p4 = -v1 + v2 - v3 + v4
    return v2 + d * (p2 + d * (p3 + d * p4))


def rotate(img, angle_deg):
    """float (H, W, 3) uint8 values rotated counter-clockwise by angle_deg about (W/2, H/2),
    fill 0."""
    h, w = img.shape[:2]
    theta = -jnp.deg2rad(angle_deg.astype(jnp.float32))
    a, b = jnp.cos(theta), jnp.sin(theta)
    d, e = -jnp.sin(theta), jnp.cos(theta)
    cx, cy = w / 2.0, h / 2.0
    c = a * -cx + b * -cy + cx
    f = d * -cx + e * -cy + cy
    xo = jnp.arange(w, dtype=jnp.float32)[None, :] + 0.5
    yo = jnp.arange(h, dtype=jnp.float32)[:, None] + 0.5
    xin = a * xo + b * yo + c
    yin = d * xo + e * yo + f
    valid = (xin >= 0.0) & (xin < w) & (yin >= 0.0) & (yin < h)
    xs, ys = xin - 0.5, yin - 0.5
    x0, y0 = jnp.floor(xs), jnp.floor(ys)
    dx, dy = xs - x0, ys - y0
    x0, y0 = x0.astype(jnp.int32) - 1, y0.astype(jnp.int32) - 1
    flat = img.reshape(h * w, 3)
    rows = []
    for i in range(4):
        yy = jnp.clip(y0 + i, 0, h - 1)
        taps = [
            flat[(yy * w + jnp.clip(x0 + j, 0, w - 1)).reshape(-1)].reshape(h, w, 3)
            for j in range(4)
        ]
        rows.append(_cubic_m1(*taps, dx[..., None]))
    v = _cubic_m1(*rows, dy[..., None])
    v = jnp.floor(jnp.clip(v, 0.0, 255.0))
    return jnp.where(valid[..., None], v, 0.0)


# ---- colour jitter (Pillow ImageEnhance / HSV)


def _blend(deg, img, factor):
    return jnp.floor(jnp.clip(deg + factor * (img - deg), 0.0, 255.0))


def _luma(img):
    r, g, b = (img[..., k].astype(jnp.int32) for k in range(3))
    return ((r * 19595 + g * 38470 + b * 7471 + 0x8000) >> 16).astype(jnp.float32)


def adjust_brightness(img, f):
    return _blend(jnp.zeros_like(img), img, f)


def adjust_contrast(img, f):
    mean = jnp.floor(_luma(img).mean() + 0.5)
    return _blend(jnp.full_like(img, mean), img, f)


def adjust_saturation(img, f):
    return _blend(jnp.broadcast_to(_luma(img)[..., None], img.shape), img, f)


def rgb_to_hsv_pil(img):
    """Pillow's RGB -> HSV on uint8 values (all channels 0..255)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    maxc = jnp.maximum(r, jnp.maximum(g, b))
    minc = jnp.minimum(r, jnp.minimum(g, b))
    cr = jnp.where(maxc == minc, 1.0, maxc - minc)
    s = cr / jnp.where(maxc == 0, 1.0, maxc)
    rc, gc, bc = (maxc - r) / cr, (maxc - g) / cr, (maxc - b) / cr
    hh = jnp.where(r == maxc, bc - gc, jnp.where(g == maxc, 2.0 + rc - bc, 4.0 + gc - rc))
    hh = jnp.mod(hh / 6.0 + 1.0, 1.0)
    gray = maxc == minc
    hu = jnp.where(gray, 0.0, jnp.clip(jnp.trunc(hh * 255.0), 0, 255))
    su = jnp.where(gray, 0.0, jnp.clip(jnp.trunc(s * 255.0), 0, 255))
    return jnp.stack([hu, su, maxc], -1)


def hsv_to_rgb_pil(hsv):
    """Pillow's HSV -> RGB on uint8 values."""
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    hf = h * 6.0 / 255.0
    i = jnp.floor(hf)
    f = hf - i
    fs = s / 255.0
    p = jnp.clip(jnp.round(v * (1.0 - fs)), 0, 255)
    q = jnp.clip(jnp.round(v * (1.0 - fs * f)), 0, 255)
    t = jnp.clip(jnp.round(v * (1.0 - fs * (1.0 - f))), 0, 255)
    i = jnp.mod(i.astype(jnp.int32), 6)
    r = jnp.select([i == 0, i == 1, i == 2, i == 3, i == 4], [v, q, p, p, t], v)
    g = jnp.select([i == 0, i == 1, i == 2, i == 3, i == 4], [t, v, v, q, p], p)
    b = jnp.select([i == 0, i == 1, i == 2, i == 3, i == 4], [p, p, t, v, v], q)
    rgb = jnp.stack([r, g, b], -1)
    return jnp.where((s == 0)[..., None], v[..., None], rgb)


def adjust_hue(img, hue):
    """torchvision's PIL adjust_hue: H channel += uint8(trunc(255 hue)) modulo 256."""
    hsv = rgb_to_hsv_pil(img)
    shift = jnp.mod(jnp.trunc(hue * 255.0), 256.0)
    hsv = hsv.at[..., 0].set(jnp.mod(hsv[..., 0] + shift, 256.0))
    return hsv_to_rgb_pil(hsv)


def color_jitter(img, key, cfg: AugmentConfig):
    """ColorJitter on float (H, W, 3) uint8 values: the four ops in a random order."""
    kp, kb, kc, ks, kh = jax.random.split(key, 5)
    order = jax.random.permutation(kp, 4)
    fb = jax.random.uniform(kb, (), minval=1 - cfg.brightness, maxval=1 + cfg.brightness)
    fc = jax.random.uniform(kc, (), minval=1 - cfg.contrast, maxval=1 + cfg.contrast)
    fs = jax.random.uniform(ks, (), minval=1 - cfg.saturation, maxval=1 + cfg.saturation)
    fh = jax.random.uniform(kh, (), minval=-cfg.hue, maxval=cfg.hue)
    ops = (
        lambda x: adjust_brightness(x, fb),
        lambda x: adjust_contrast(x, fc),
        lambda x: adjust_saturation(x, fs),
        lambda x: adjust_hue(x, fh),
    )
    return jax.lax.fori_loop(0, 4, lambda stage, x: jax.lax.switch(order[stage], ops, x), img)


def augment_view(img, key, cfg: AugmentConfig):
    """One uint8 (H, W, 3) view -> augmented uint8 (S, S, 3) (always augmented)."""
    kc, kr, kj = jax.random.split(key, 3)
    h, w = img.shape[:2]
    top, left, ch, cw = crop_params(kc, h, w, cfg.scale, cfg.ratio)
    x = crop_resize(
        img.astype(jnp.float32),
        top,
        left,
        ch,
        cw,
        cfg.size,
        _min_crop_side(h, w, cfg.scale, cfg.ratio),
    )
    angle = jax.random.uniform(kr, (), minval=-cfg.degrees, maxval=cfg.degrees)
    x = rotate(x, angle)
    x = color_jitter(x, kj, cfg)
    return x.astype(jnp.uint8)


def augment_images(
    images: jax.Array, rng: jax.Array, cfg: AugmentConfig = AugmentConfig()
) -> jax.Array:
    """uint8 (B, V, H, W, 3) -> uint8 (B, V, S, S, 3): each view augmented with probability cfg.p.

    cfg.enabled False -> plain Pillow-bicubic resize to S (identity at S x S).
    Jit-able; deterministic in rng.
    """
    images = jnp.asarray(images)
    if images.ndim != 5 or images.shape[-1] != 3 or images.dtype != jnp.uint8:
        raise ValueError(
            f"images: expected uint8 (B, V, H, W, 3), got {images.dtype} {images.shape}"
        )
    b, v, h, w, _ = images.shape
    s = cfg.size
    plain = (
        images
        if (h, w) == (s, s)
        else resize_images(images, (s, s), "pil_bicubic").astype(jnp.uint8)
    )
    if not cfg.enabled or cfg.p <= 0.0:
        return plain
    kp, ka = jax.random.split(rng)
    apply = jax.random.uniform(kp, (b, v)) < cfg.p
    keys = jax.random.split(ka, b * v)
    aug = jax.vmap(lambda im, k: augment_view(im, k, cfg))(images.reshape(b * v, h, w, 3), keys)
    aug = aug.reshape(b, v, s, s, 3)
    return jnp.where(apply[:, :, None, None, None], aug, plain)
