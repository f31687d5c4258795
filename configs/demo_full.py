"""`make demo-full`'s training run: `configs/demo.py` on two tasks, with the reference's image
augmentation (p = 0.5 per view, on device) so that unseen scene variants such as
`press_button/table_color` are in reach, and twice the steps.

    python train.py --config=demo_full --config.data.config_path=demo_out/data/dataset.yaml
"""

from configs.demo import get_config as demo_config


def get_config():
    c = demo_config()
    c.workdir = "demo_out/train"
    c.num_steps = 6000
    c.use_augmentation = True
    return c
