"""Pictures for the docs: every task (both cameras) and the evaluation variants,
from the pure-JAX renderer.

python -m evojax.envs.gallery docs/img --size 160
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np
from PIL import Image

from evojax import envs


def views(env, seed: int = 0) -> np.ndarray:
    """(H, V*W, 3) uint8: the cameras side by side for the layout `env.reset(PRNGKey(seed))`
    makes."""
    d = env.reset_mj(jax.random.PRNGKey(seed))
    imgs = jax.jit(lambda *a: env.renderer.render(*a, env.cam_ids))(
        d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3), d.cam_xpos, d.cam_xmat.reshape(-1, 3, 3)
    )
    return np.concatenate(list(np.asarray(imgs)), axis=1)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--size", type=int, default=160)
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in envs.TASKS:
        Image.fromarray(views(envs.make(name, image_size=a.size))).save(
            out / f"envs_{name}.png", optimize=True
        )
    for v in envs.VARIANTS[1:]:
        Image.fromarray(views(envs.make("place_orange_in_box", variant=v, image_size=a.size))).save(
            out / f"envs_variant_{v}.png", optimize=True
        )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
