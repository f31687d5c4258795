"""On-device augmentation: each op against Pillow (the reference's PIL-image semantics), the random
parameter laws, determinism in the key, the switch, and per-view application."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image, ImageEnhance

from evojax.data import augment as A

RNG = np.random.default_rng(0)
IMG = RNG.integers(0, 256, (40, 52, 3), dtype=np.uint8)
_yy, _xx = np.mgrid[:40, :52]
SMOOTH = np.stack([(_xx * 5) % 256, (_yy * 6) % 256, ((_xx + _yy) * 3) % 256], -1).astype(np.uint8)


def _f(img):
    return jnp.asarray(img, jnp.float32)


@pytest.mark.parametrize("img", [IMG, SMOOTH], ids=["noise", "smooth"])
@pytest.mark.parametrize("box", [(0, 0, 40, 52), (2, 3, 37, 49), (1, 0, 39, 50)])
def test_crop_resize_is_pillow_bicubic(img, box):
    top, left, h, w = box
    ref = np.asarray(
        Image.fromarray(img).crop((left, top, left + w, top + h)).resize((48, 48), Image.BICUBIC)
    )
    out = A.crop_resize(_f(img), *(jnp.int32(v) for v in box), 48, min_side=(30, 30))
    np.testing.assert_array_equal(np.asarray(out).astype(np.uint8), ref)


@pytest.mark.parametrize("angle", [3.7, -4.9, 0.6])
def test_rotation_is_pillow_bicubic_fill_0(angle):
    for img in (IMG, SMOOTH):
        ref = np.asarray(
            Image.fromarray(img).rotate(angle, resample=Image.BICUBIC, fillcolor=(0, 0, 0))
        ).astype(int)
        out = np.asarray(A.rotate(_f(img), jnp.float32(angle))).astype(int)
        diff = np.abs(ref - out)
        assert (
            diff.max() <= 1 and (diff > 0).mean() < 1e-3
        )  # fp32 vs Pillow's double: rare off-by-one
        assert (out[0, 0] == 0).all() if abs(angle) > 2 else True  # corners are filled with 0


@pytest.mark.parametrize("factor", [0.55, 0.93, 1.41])
def test_enhance_ops_are_pillow(factor):
    for img in (IMG, SMOOTH):
        pil = Image.fromarray(img)
        for fn, enh in (
            (A.adjust_brightness, ImageEnhance.Brightness),
            (A.adjust_contrast, ImageEnhance.Contrast),
            (A.adjust_saturation, ImageEnhance.Color),
        ):
            ref = np.asarray(enh(pil).enhance(factor))
            np.testing.assert_array_equal(
                np.asarray(fn(_f(img), jnp.float32(factor))).astype(np.uint8), ref
            )


@pytest.mark.parametrize("hue", [0.07, -0.05, 0.0])
def test_hue_is_torchvision_pil(hue):
    for img in (IMG, SMOOTH):
        # torchvision's PIL adjust_hue: H (Pillow HSV) += uint8(hue * 255), wrapping.
        h, s, v = Image.fromarray(img).convert("HSV").split()
        np_h = np.asarray(h, np.uint8) + np.uint8(int(hue * 255) % 256)
        ref = np.asarray(
            Image.merge("HSV", (Image.fromarray(np_h, "L"), s, v)).convert("RGB")
        ).astype(int)
        out = np.asarray(A.adjust_hue(_f(img), jnp.float32(hue))).astype(int)
        # Pillow's HSV is computed in float32 C code:
        # our hue index can differ by 1 on ~0.2% of pixels
        assert (np.abs(ref - out) > 0).mean() < 5e-3
    # pure red, hue +0.2: H = 0 + 51 -> 51 * 6 / 255 = 1.2, sector 1,
    # f = 0.2 -> (q, v, p) = (204, 255, 0)
    red = jnp.full((1, 1, 3), 0.0).at[..., 0].set(255.0)
    np.testing.assert_array_equal(
        np.asarray(A.adjust_hue(red, jnp.float32(0.2))).ravel(), [204, 255, 0]
    )


def test_crop_params_follow_torchvision():
    keys = jax.random.split(jax.random.key(1), 256)
    top, left, h, w = jax.jit(
        jax.vmap(lambda k: A.crop_params(k, 448, 448, (0.95, 1.0), (3 / 4, 4 / 3)))
    )(keys)
    top, left, h, w = (np.asarray(x) for x in (top, left, h, w))
    area = h * w / 448**2
    assert (area >= 0.945).all() and (area <= 1.0).all()  # rounding of sqrt(area * ratio)
    assert (
        (top >= 0).all()
        and (top + h <= 448).all()
        and (left >= 0).all()
        and (left + w <= 448).all()
    )
    assert ((h / w >= 0.74) & (h / w <= 1.34)).all() and len(set(zip(h.tolist(), w.tolist()))) > 20
    assert (
        (h == 448) & (w == 448)
    ).mean() > 0.05  # the fallback (or a full crop) happens often at scale >= 0.95


@pytest.fixture(scope="module")
def aug():
    return jax.jit(A.augment_images, static_argnums=2)


def test_augment_images_per_view_deterministic_switchable(aug):
    imgs = jnp.asarray(RNG.integers(0, 256, (2, 3, 32, 32, 3), dtype=np.uint8))
    cfg = A.AugmentConfig(size=32)
    out = aug(imgs, jax.random.key(0), cfg)
    assert out.shape == (2, 3, 32, 32, 3) and out.dtype == jnp.uint8
    np.testing.assert_array_equal(
        out, aug(imgs, jax.random.key(0), cfg)
    )  # deterministic in the key
    assert not np.array_equal(out, aug(imgs, jax.random.key(1), cfg))
    same = [bool(np.array_equal(out[b, v], imgs[b, v])) for b in range(2) for v in range(3)]
    assert (
        0 < sum(same) < 6
    )  # each view independently (p = 0.5): this key augments some views, not all
    # p = 1: every real view changes; black dummy views stay black under every op
    mixed = imgs.at[1, 2].set(0)
    all_on = aug(mixed, jax.random.key(0), A.AugmentConfig(size=32, p=1.0))
    assert not any(
        np.array_equal(all_on[b, v], mixed[b, v])
        for b, v in [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)]
    )
    assert not np.asarray(all_on[1, 2]).any()
    np.testing.assert_array_equal(
        aug(imgs, jax.random.key(0), A.AugmentConfig(size=32, enabled=False)), imgs
    )
    # off, frames of another size are resized to S with Pillow bicubic (the reference's Resize)
    small = np.asarray(imgs[:1, :1, :24, :20])
    ref = np.asarray(Image.fromarray(small[0, 0]).resize((32, 32), Image.BICUBIC))
    np.testing.assert_array_equal(
        A.augment_images(small, jax.random.key(0), A.AugmentConfig(size=32, enabled=False))[0, 0],
        ref,
    )
