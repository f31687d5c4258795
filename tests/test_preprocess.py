"""On-device resizing and normalization against Pillow, OpenCV and the reference's torch math."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from PIL import Image

from evojax.models import preprocess as P

try:
    import cv2
except ImportError:  # pragma: no cover - opencv is a pinned test dependency
    cv2 = None
needs_cv2 = pytest.mark.skipif(cv2 is None, reason="opencv-python-headless not installed")


def natural_image(h, w, seed=0):
    """Smooth gradients, a sinusoid, checker edges, a saturated block and noise,
    as uint8 (h, w, 3)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack(
        [255 * xx / w, 255 * yy / h, 127 + 100 * np.sin(xx / 7.0) * np.cos(yy / 11.0)], -1
    )
    img[(xx // 32 + yy // 32) % 2 == 0] *= 0.6
    img[h // 3 : h // 2, w // 4 : w // 2] = [250, 10, 30]
    img[h // 2 : h // 2 + 3, :] = 255
    img += rng.normal(0, 12, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def ours(img, size, method):
    out = np.asarray(P.resize_images(img, size, method))
    assert out.dtype == np.float32 and np.all(out == np.round(out))
    return out.astype(np.int64)


def pillow_two_pass(img, size):
    """Pillow <= 12's order with Pillow's own arithmetic: a width-only resize,
    then a height-only one."""
    (oh, ow), (h, _) = size, img.shape[:2]
    im = Image.fromarray(img).resize((ow, h), Image.BICUBIC)
    return np.asarray(im.resize((ow, oh), Image.BICUBIC)).astype(np.int64)


def diff_stats(a, b):
    d = np.abs(a.astype(np.int64) - b.astype(np.int64))
    return int(d.max()), float((d > 0).mean())


@pytest.mark.parametrize("method", P.METHODS)
def test_identity_at_same_size(method):
    img = natural_image(37, 53)
    np.testing.assert_array_equal(ours(img, (37, 53), method), img)
    np.testing.assert_array_equal(
        np.asarray(P.resize_images(img, (37, 53), method, quantize=False)), img
    )
    for n in (5, 37, 53):
        np.testing.assert_allclose(P.resize_matrix(n, n, method), np.eye(n), atol=0)


@pytest.mark.parametrize(
    "src,dst",
    [
        ((480, 640), (448, 448)),
        ((256, 256), (448, 448)),
        ((256, 256), (504, 504)),
        ((448, 448), (224, 224)),
        ((600, 448), (448, 448)),
        ((448, 600), (448, 448)),
    ],
)
def test_pil_bicubic_is_bit_exact_to_pillow(src, dst):
    img = natural_image(*src, seed=src[0])
    got = ours(img, dst, "pil_bicubic")
    np.testing.assert_array_equal(
        got, np.asarray(Image.fromarray(img).resize(dst[::-1], Image.BICUBIC))
    )
    np.testing.assert_array_equal(got, pillow_two_pass(img, dst))


def test_pil_bicubic_keeps_pillow12_pass_order():
    # Height shrinks, width grows: Pillow 13 runs its vertical pass first
    # (python-pillow/Pillow#9549); the reference's Pillow (<= 12) and evojax run horizontal first.
    img = natural_image(448, 448, seed=3)
    np.testing.assert_array_equal(
        ours(img, (378, 504), "pil_bicubic"), pillow_two_pass(img, (378, 504))
    )


def test_pil_bicubic_matrix_is_antialiased_and_normalized():
    shrink, grow = (
        P.resize_matrix(640, 448, "pil_bicubic"),
        P.resize_matrix(256, 448, "pil_bicubic"),
    )
    taps = lambda m: (m != 0).sum(axis=1).max()
    assert taps(shrink) > taps(grow) == 4  # support widens by 640/448 when shrinking
    np.testing.assert_allclose(shrink.sum(axis=1), 1.0, atol=1e-5)
    assert shrink.dtype == np.float32 and not shrink.flags.writeable


@needs_cv2
@pytest.mark.parametrize(
    "src,dst",
    [
        ((448, 448), (504, 504)),
        ((256, 256), (504, 504)),
        ((480, 640), (378, 504)),
        ((300, 200), (504, 336)),
        ((448, 448), (448, 504)),
    ],
)
def test_cv2_cubic_matches_opencv(src, dst):
    if not cv2.ipp.useIPP():
        pytest.skip(
            "cv2_cubic follows OpenCV's IPP path (x86 opencv-python default); IPP is off here"
        )
    img = natural_image(*src, seed=1)
    got, want = (
        ours(img, dst, "cv2_cubic"),
        cv2.resize(img, dst[::-1], interpolation=cv2.INTER_CUBIC),
    )
    worst, frac = diff_stats(got, want)
    assert worst <= 1 and frac <= 1e-3, (worst, frac)
    # Every pixel that differs sits on a rounding tie (x.5 before quantizing): IPP breaks ties by
    # which SIMD path the CPU dispatches (69 of 677 376 pixels of the 448 -> 448x504 case on an AMD
    # EPYC host, under 1e-4 on earlier CI hosts); evojax rounds half to even. Off the ties the
    # outputs are identical.
    raw = np.asarray(P.resize_images(img, dst, "cv2_cubic", quantize=False))
    off_tie = np.abs(raw - np.floor(raw) - 0.5) > 1e-3
    np.testing.assert_array_equal(got[off_tie], want.astype(np.int64)[off_tie])


@needs_cv2
@pytest.mark.parametrize(
    "src,dst",
    [
        ((480, 640), (378, 504)),
        ((1000, 1200), (420, 504)),
        ((1008, 1008), (504, 504)),
        ((1008, 504), (504, 252)),
        ((720, 1280), (284, 504)),
        ((504, 1000), (504, 500)),
    ],
)
def test_cv2_area_matches_opencv(src, dst):
    img = natural_image(*src, seed=2)
    worst, frac = diff_stats(
        ours(img, dst, "cv2_area"), cv2.resize(img, dst[::-1], interpolation=cv2.INTER_AREA)
    )
    assert worst <= 1 and frac <= 1e-3, (worst, frac)


def test_cv2_kernels():
    up = P.resize_matrix(448, 504, "cv2_cubic")
    assert (up != 0).sum(axis=1).max() <= 4  # 4 taps, no antialias
    np.testing.assert_allclose(up.sum(axis=1), 1.0, atol=1e-6)
    # output 0 samples x = -0.056: taps -2, -1, 0, 1,
    # the first three folded onto pixel 0 (replicate)
    assert np.flatnonzero(up[0]).tolist() == [0, 1] and up[0, 0] > 1.0 > 0 > up[0, 1]
    down = P.resize_matrix(9, 3, "cv2_area")
    np.testing.assert_allclose(down, np.kron(np.eye(3), np.full((1, 3), 1 / 3)), rtol=1e-6)
    with pytest.raises(ValueError, match="only shrinks"):
        P.resize_matrix(3, 9, "cv2_area")


def _torch_normalize(uint8_hwc):
    """torchvision ToTensor + Normalize, written out in torch."""
    x = torch.from_numpy(np.array(uint8_hwc)).permute(2, 0, 1).float().div(255)
    mean, std = torch.tensor(P.IMAGENET_MEAN), torch.tensor(P.IMAGENET_STD)
    return x.sub(mean[:, None, None]).div(std[:, None, None]).permute(1, 2, 0).numpy()


def test_preprocess_internvl_matches_reference_math():
    views = np.stack(
        [natural_image(448, 448, seed=s) for s in range(3)]
    )  # the reference's 448 views
    got = np.asarray(P.preprocess_internvl(views[None]))
    assert got.shape == (1, 3, 448, 448, 3) and got.dtype == np.float32
    ref = np.stack([_torch_normalize(v) for v in views])
    np.testing.assert_allclose(got[0], ref, rtol=0, atol=1e-6)
    other = natural_image(480, 640, seed=7)
    resized = np.asarray(Image.fromarray(other).resize((448, 448), Image.BICUBIC))
    np.testing.assert_allclose(
        np.asarray(P.preprocess_internvl(other)), _torch_normalize(resized), atol=1e-6
    )
    assert np.asarray(P.preprocess_internvl(other, dtype=jnp.bfloat16)).dtype == jnp.bfloat16


def test_da3_resize_plan():
    assert P.da3_resize_plan(448, 448) == [((504, 504), "cv2_cubic")]
    assert P.da3_resize_plan(256, 256) == [((504, 504), "cv2_cubic")]
    assert P.da3_resize_plan(504, 504) == []
    assert P.da3_resize_plan(480, 640) == [((378, 504), "cv2_area")]
    assert P.da3_resize_plan(500, 700) == [((360, 504), "cv2_area"), ((364, 504), "cv2_cubic")]
    assert P.da3_resize_plan(504, 100) == [((504, 98), "cv2_area")]
    with pytest.raises(ValueError, match="height"):
        P.da3_resize_plan(0, 10)


def _da3_reference(img):
    """DA3 InputProcessor (upper_bound_resize, 504, patch 14) steps, with cv2 and torch."""
    h, w = img.shape[:2]
    scale = 504 / max(h, w)
    if max(h, w) != 504:
        size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
        img = cv2.resize(img, size, interpolation=cv2.INTER_CUBIC if scale > 1 else cv2.INTER_AREA)
    h, w = img.shape[:2]

    def near(x):
        down = x // 14 * 14
        return down + 14 if abs(down + 14 - x) <= abs(x - down) else down

    nh, nw = near(h), near(w)
    if (nh, nw) != (h, w):
        img = cv2.resize(
            img, (nw, nh), interpolation=cv2.INTER_CUBIC if nh > h or nw > w else cv2.INTER_AREA
        )
    return _torch_normalize(img)


@needs_cv2
@pytest.mark.parametrize("shape", [(448, 448), (480, 640), (500, 700)])
def test_preprocess_da3_matches_reference(shape):
    if not cv2.ipp.useIPP():
        pytest.skip("cv2_cubic follows OpenCV's IPP path; IPP is off here")
    img = natural_image(*shape, seed=5)
    got, ref = np.asarray(P.preprocess_da3(img)), _da3_reference(img)
    assert got.shape == ref.shape
    level = 1 / 255 / min(P.IMAGENET_STD)
    d = np.abs(got - ref)
    assert d.max() <= level + 1e-5 and (d > 1e-5).mean() <= 1e-4


def test_jit_and_batches():
    imgs = np.stack([natural_image(64, 80, seed=s) for s in range(4)]).reshape(2, 2, 64, 80, 3)
    for method in P.METHODS:
        f = jax.jit(functools.partial(P.resize_images, size=(48, 60), method=method))
        eager = np.asarray(P.resize_images(imgs, (48, 60), method))
        np.testing.assert_array_equal(np.asarray(f(imgs)), eager)
        np.testing.assert_array_equal(eager[1, 0], ours(imgs[1, 0], (48, 60), method))
    # XLA may fuse the normalization differently under jit (x/255 becomes x * (1/255)): 1 ulp.
    for f in (P.preprocess_internvl, P.preprocess_da3):
        np.testing.assert_allclose(
            np.asarray(jax.jit(f)(imgs)), np.asarray(f(imgs)), rtol=0, atol=1e-6
        )


def test_unquantized_resize_skips_rounding_and_clipping():
    img = natural_image(100, 120, seed=4)
    # one Pillow pass (width only), so the only difference is the final round + clip
    for method, size in (
        ("pil_bicubic", (100, 150)),
        ("cv2_cubic", (130, 150)),
        ("cv2_area", (70, 90)),
    ):
        raw = np.asarray(P.resize_images(img, size, method, quantize=False))
        assert not np.all(raw == np.round(raw))
        assert np.abs(np.clip(raw, 0, 255) - ours(img, size, method)).max() <= 0.5 + 1e-3
        if method != "cv2_area":  # cubic kernels overshoot at the hard edges
            assert raw.min() < 0 or raw.max() > 255


def test_unit_float_to_uint8_is_exact_for_k_over_255():
    k = np.arange(256, dtype=np.uint8)
    x = torch.from_numpy(k).float().div(255).numpy()  # the dataset's [0, 1] floats
    np.testing.assert_array_equal(np.asarray(P.unit_float_to_uint8(x)), k)
    np.testing.assert_array_equal(
        np.asarray(P.unit_float_to_uint8(np.array([-0.2, 1.7], np.float32))), [0, 255]
    )
    with pytest.raises(ValueError, match="floating"):
        P.unit_float_to_uint8(k)


def test_bad_inputs_raise():
    img = natural_image(8, 8)
    for bad, match in (
        (img[..., 0], r"\(\.\.\., H, W, 3\)"),
        (img[..., :2], r"\(\.\.\., H, W, 3\)"),
        (img.astype(np.float32), "uint8"),
        (img[None, :, :0], "non-empty"),
    ):
        with pytest.raises(ValueError, match=match):
            P.resize_images(bad, 4, "pil_bicubic")
    with pytest.raises(ValueError, match="method"):
        P.resize_images(img, 4, "bilinear")
    with pytest.raises(ValueError, match="size"):
        P.resize_images(img, (4, 0), "cv2_cubic")
    with pytest.raises(ValueError, match="size"):
        P.resize_images(img, (4, 4, 4), "cv2_cubic")
    with pytest.raises(ValueError, match="only shrinks"):
        P.resize_images(img, (16, 16), "cv2_area")
    with pytest.raises(ValueError, match="uint8"):
        P.preprocess_da3(img.astype(np.float32))
    with pytest.raises(ValueError, match="uint8"):
        P.preprocess_internvl(img.astype(np.int32))


DA3_CUBIC_TIE_WINDOW = 1e-4  # |exact resample - (k + 0.5)| where evojax and OpenCV differ
DA3_CUBIC_MAX_FRACTION = 1e-4  # of values that differ (by one level), 448 -> 504
DA3_CUBIC_MAX_RELATIVE = 1e-4  # ||normalized difference|| / ||normalized OpenCV input||


@needs_cv2
def test_da3_cubic_resize_bound_against_opencv():
    """The DA3 448 -> 504 cubic resize (docs/preprocessing.md states these bounds): evojax and
    cv2.resize(INTER_CUBIC) differ by at most one level, only on pixels whose exact resample
    (float64) lies on a half-level tie, which IPP's float arithmetic breaks either way; the
    normalized DA3 input then differs by under 1e-4 relative."""
    if not cv2.ipp.useIPP():
        pytest.skip("cv2_cubic follows OpenCV's IPP path; IPP is off here")
    ry = P.resize_matrix(448, 504, "cv2_cubic").astype(np.float64)
    ry64 = P._cv2_cubic_matrix(448, 504)
    assert np.abs(ry - ry64).max() < 1e-7
    for seed in range(3):
        img = natural_image(448, 448, seed=seed)
        got = ours(img, (504, 504), "cv2_cubic")
        want = cv2.resize(img, (504, 504), interpolation=cv2.INTER_CUBIC).astype(np.int64)
        worst, frac = diff_stats(got, want)
        assert worst <= 1 and frac <= DA3_CUBIC_MAX_FRACTION, (seed, worst, frac)
        exact = np.einsum("uh,hwc,vw->uvc", ry64, img.astype(np.float64), ry64, optimize=True)
        off = got != want
        tie_distance = np.abs(exact[off] - np.floor(exact[off]) - 0.5)
        assert np.all(tie_distance < DA3_CUBIC_TIE_WINDOW), exact[off]
        a = np.asarray(P.preprocess_da3(img), np.float64)
        b = _torch_normalize(want.astype(np.uint8))
        rel = np.linalg.norm(a - b) / np.linalg.norm(b)
        assert rel <= DA3_CUBIC_MAX_RELATIVE, (seed, rel)
        print(f"seed {seed}: {int(off.sum())} of {off.size} values differ, relative {rel:.2e}")
