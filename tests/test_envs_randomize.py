"""Table-colour randomization of demonstrations (`evojax.envs.randomize`, `randomize_table`)."""

import colorsys

import jax
import numpy as np

from evojax import envs
from evojax.envs import randomize
from evojax.envs.render import Renderer


def test_hsv_to_rgb_is_colorsys():
    rng = np.random.default_rng(0)
    hsv = rng.uniform(size=(200, 3)).astype(np.float32)
    got = np.asarray(randomize.hsv_to_rgb(*(hsv[:, i] for i in range(3))))
    want = np.array([colorsys.hsv_to_rgb(*x) for x in hsv])
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_table_colours_spread_but_never_near_the_unseen_variant():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    rgb = np.asarray(jax.vmap(randomize.sample_table_rgb)(keys))
    hsv = np.array([colorsys.rgb_to_hsv(*x) for x in rgb])
    gap = np.asarray(randomize.hue_distance(hsv[:, 0], randomize.UNSEEN_TABLE_HUE))
    assert gap.min() >= randomize.TABLE_HUE_GAP - 1e-4
    assert gap.max() > 0.49  # the far side of the hue circle is drawn too
    lo, hi = randomize.TABLE_SATURATION
    assert lo - 1e-4 <= hsv[:, 1].min() and hsv[:, 1].max() <= hi + 1e-4
    lo, hi = randomize.TABLE_VALUE
    assert lo - 1e-4 <= hsv[:, 2].min() and hsv[:, 2].max() <= hi + 1e-4
    # the variant's own colour is outside the drawn set; the default table's is inside it
    variant = colorsys.rgb_to_hsv(*envs.tasks.TABLE_COLOR_VARIANT_RGBA[:3])
    assert float(randomize.hue_distance(variant[0], randomize.UNSEEN_TABLE_HUE)) == 0.0
    default = colorsys.rgb_to_hsv(0.55, 0.42, 0.30)
    assert float(randomize.hue_distance(default[0], randomize.UNSEEN_TABLE_HUE)) > 0.15


def test_a_randomized_table_renders_as_a_model_of_that_colour():
    """The randomized env's picture equals the renderer of a model whose table has the episode's
    colour, bit for bit; the layout is the unrandomized env's for the same key, and only the
    table's pixels change."""
    plain = envs.make("press_button", image_size=32)
    rand = envs.make("press_button", image_size=32, randomize_table=True)
    key = jax.random.PRNGKey(3)
    s0, s1 = plain.reset(key), rand.reset(key)
    np.testing.assert_array_equal(np.asarray(s0.data.qpos), np.asarray(s1.data.qpos))
    assert "table_rgb" not in s0.params
    rgba = plain.mj_model.geom_rgba.copy()
    rgba[plain.table_geom, :3] = np.asarray(s1.params["table_rgb"])
    want = Renderer(plain.mj_model, 32, 32, geom_rgba=rgba).render_cameras(s1.data, rand.cam_ids)
    got = rand.observe(s1)["images"]
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    img0, seg = plain.render(s0.data, segmentation=True)
    changed = np.any(np.asarray(got) != np.asarray(img0), axis=-1)
    assert changed.any() and not changed[np.asarray(seg) != plain.table_geom].any()


def test_generated_demonstrations_vary_only_the_table():
    """collect() on a randomized env: the same trajectories as without randomization (the colour
    does not touch the physics), each episode's frames drawn with its own table colour."""
    from evojax.envs import generate
    from evojax.envs.core import rollout_expert

    plain = envs.make("press_button", image_size=32)
    rand = envs.make("press_button", image_size=32, randomize_table=True)
    eps0, _ = generate.collect(plain, 2, seed=5, batch=2, render_batch=8, progress=False)
    eps1, _ = generate.collect(rand, 2, seed=5, batch=2, render_batch=8, progress=False)
    for a, b in zip(eps0, eps1):
        np.testing.assert_array_equal(a["action"], b["action"])
        np.testing.assert_array_equal(a["observation.state"], b["observation.state"])
    views = list(generate.VIEW_KEYS.values())
    ext = views[0]
    assert not np.array_equal(eps0[0][ext], eps1[0][ext])
    assert not np.array_equal(eps1[0][ext][0], eps1[1][ext][0])  # two tables, two colours
    # frame 0 of each episode: the env's own render of that episode's reset state
    key = jax.random.fold_in(jax.random.PRNGKey(5), 0)  # collect's first rollout
    final, ok, first, traj = rollout_expert(rand, key, 2, record=True)
    assert np.asarray(ok).all()  # both episodes kept, in env order
    data0 = jax.tree.map(lambda x: x[0], traj)
    for b in range(2):
        params = {"table_rgb": final.params["table_rgb"][b]}
        want = rand.renderer.render(
            *(data0[k][b] for k in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")),
            rand.cam_ids,
            rgb=rand.geom_rgb(params),
        )
        for v, key in enumerate(views):
            np.testing.assert_array_equal(eps1[b][key][0], np.asarray(want[v]))
