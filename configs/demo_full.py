"""`make demo-full`'s training run: `configs/demo.py` with image augmentation that reaches unseen
table colours, and more steps.

    python train.py --config=demo_full --config.data.config_path=demo_out/data/dataset.yaml

The reference's augmentation (p = 0.5 per view: crop, rotation, colour jitter) with the hue jitter
widened from the reference's +-0.08 to the whole hue circle (+-0.5). The reference's range cannot
reach the `table_color` variant: its table (RGB 0.2, 0.45, 0.55; hue 197 deg) is 168 deg of hue away
from the default table (0.55, 0.42, 0.30; hue 29 deg), and +-0.08 turns hues by at most 29 deg.
Trained on `press_button` only: on two tasks (with `place_orange_in_box`) 6 000 steps of the tiny
preset learned neither (benchmarks/RESULTS.md, "make demo-full").
"""

from configs.demo import get_config as demo_config


def get_config():
    c = demo_config()
    c.workdir = "demo_out/train"
    c.num_steps = 6000
    c.use_augmentation = True
    c.augment.hue = 0.5
    return c
