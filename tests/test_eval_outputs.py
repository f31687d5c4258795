"""eval.py's outputs a person looks at: the episode GIF (camera labels, step counter, outcome
marker, cut a few frames after the episode ends) and success.png (points with CI bars on a 0-100%
axis)."""

import numpy as np
from PIL import Image, ImageSequence


def _frames(n_chunks=10, views=2, size=8):
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (n_chunks, views, size, size, 3), dtype=np.uint8)


def _gif(path):
    return [f.convert("RGB") for f in ImageSequence.Iterator(Image.open(path))]


def test_episode_gif_marks_the_outcome_after_the_episode_ends(tmp_path):
    import eval as eval_cli

    frames, cams = _frames(), ("external_cam", "wrist_cam")
    ok = eval_cli._episode_gif(
        frames, cams, "press the button", 4, True, 17, str(tmp_path / "s.gif")
    )
    bad = eval_cli._episode_gif(
        frames, cams, "press the button", 4, False, 17, str(tmp_path / "f.gif")
    )
    s, f = _gif(ok), _gif(bad)
    assert len(s) == len(f) == 7  # 10 recorded; ends at step 17 (chunk 5 of K=4), then 2 more
    assert s[0].size == (2 * 192, 192 + 30)  # two views side by side under a text strip
    marker = (slice(16, 30), slice(2 * 192 - 70, 2 * 192))  # where SUCCESS / FAILURE is written
    pix = lambda im: np.asarray(im)[marker]
    assert not pix(s[0]).any() and pix(s[-1]).any()  # no marker while the episode runs
    green = pix(s[-1])[..., 1].astype(int) - pix(s[-1])[..., 0]
    red = pix(f[-1])[..., 0].astype(int) - pix(f[-1])[..., 1]
    assert green.max() > 100 and red.max() > 100
    label = np.asarray(s[0])[30:43, 192 : 192 + 60]  # the second view's camera label
    assert (label > 200).all(axis=-1).any()


def test_success_plot_draws_points_on_a_full_axis(tmp_path):
    import eval as eval_cli

    rows = [
        dict(name="a/default", successes=0, episodes=4, success_rate=0.0, ci95=(0.0, 0.49)),
        dict(name="b/default", successes=9, episodes=10, success_rate=0.9, ci95=(0.6, 0.98)),
    ]
    path = str(tmp_path / "success.png")
    eval_cli._plot(rows, path)
    im = np.asarray(Image.open(path).convert("RGB")).astype(int)
    blue = (abs(im[..., 0] - 70) < 10) & (abs(im[..., 1] - 130) < 10) & (abs(im[..., 2] - 180) < 10)
    ys, xs = np.nonzero(blue)
    x0, x1 = 250, 600  # the 0% and 100% positions
    first = xs[ys < 34 + 26]
    second = xs[(ys >= 34 + 26) & (ys < 34 + 52)]
    # a 0% rate is a small dot at 0%, not a bar; 90% sits at 90% of the axis
    assert first.max() - first.min() <= 10 and abs(first.mean() - x0) <= 2
    assert abs(second.mean() - (x0 + 0.9 * (x1 - x0))) <= 2
