"""Stage 2 of Progressive Alignment Training: trains SEM + action expert + IDEM, 10000 steps."""

from configs.common import base_config


def get_config():
    c = base_config("stage2", num_steps=10000)
    c.mfu_estimate = True  # the GPU recipe: log MFU
    c.init_from = "runs/stage1"
    return c
