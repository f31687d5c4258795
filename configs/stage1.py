"""Stage 1 of Progressive Alignment Training: trains SEM + action expert, 5000 steps."""

from configs.common import base_config


def get_config():
    c = base_config("stage1", num_steps=5000)
    c.mfu_estimate = True  # the GPU recipe: log MFU
    return c
