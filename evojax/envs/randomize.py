"""Scene randomization for demonstrations: the table's colour drawn per episode.

A policy trained from scratch on one table colour fails on an unseen one (variant 'table_color');
demonstrations whose table colour varies teach it that the colour does not matter. The colours
are drawn in HSV: the hue uniform outside a band of ±TABLE_HUE_GAP (a fraction of the hue circle)
around the 'table_color' variant's hue, so that variant's colour stays unseen; saturation uniform
in TABLE_SATURATION, value in TABLE_VALUE. The default table's colour lies inside the drawn range.
"""

from __future__ import annotations

import colorsys

import jax
import jax.numpy as jnp

from evojax.envs.tasks import TABLE_COLOR_VARIANT_RGBA

TABLE_HUE_GAP = 0.15  # ±54° of hue around the unseen variant's colour are never drawn
TABLE_SATURATION = (0.2, 0.8)
TABLE_VALUE = (0.3, 0.8)
UNSEEN_TABLE_HUE = colorsys.rgb_to_hsv(*TABLE_COLOR_VARIANT_RGBA[:3])[0]


def hsv_to_rgb(h: jax.Array, s: jax.Array, v: jax.Array) -> jax.Array:
    """HSV in [0, 1] (hue in turns) -> RGB (..., 3) in [0, 1], as `colorsys.hsv_to_rgb`."""
    h6 = (h % 1.0) * 6.0
    k = (jnp.array([5.0, 3.0, 1.0]) + h6[..., None]) % 6.0
    f = jnp.clip(jnp.minimum(k, 4.0 - k), 0.0, 1.0)
    return v[..., None] * (1.0 - s[..., None] * f)


def hue_distance(a, b):
    """Circular distance between hues (turns), in [0, 0.5]."""
    d = jnp.abs(a - b) % 1.0
    return jnp.minimum(d, 1.0 - d)


def sample_table_rgb(key: jax.Array) -> jax.Array:
    """One table colour (3,) float32 RGB in [0, 1]."""
    kh, ks, kv = jax.random.split(key, 3)
    span = 1.0 - 2.0 * TABLE_HUE_GAP
    h = (UNSEEN_TABLE_HUE + TABLE_HUE_GAP + span * jax.random.uniform(kh)) % 1.0
    s = jax.random.uniform(ks, minval=TABLE_SATURATION[0], maxval=TABLE_SATURATION[1])
    v = jax.random.uniform(kv, minval=TABLE_VALUE[0], maxval=TABLE_VALUE[1])
    return hsv_to_rgb(h, s, v).astype(jnp.float32)
