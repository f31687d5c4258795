"""Stage 3 of Progressive Alignment Training: trains everything, 80000 steps."""

from configs.common import base_config


def get_config():
    c = base_config("stage3", num_steps=80000)
    c.mfu_estimate = True  # the GPU recipe: log MFU
    c.init_from = "runs/stage2"
    return c
