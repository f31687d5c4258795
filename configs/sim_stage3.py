"""Stage 3 of the paper's three-stage recipe for the `small` preset on the MJX demonstrations:
starts from runs/sim_stage2's final/ weights (configs/sim_stage1.py's docstring gives the paper's
values and how they are scaled here) and trains everything but the token embedding.

    python train.py --config=sim_stage3

The paper's stage 3: 120 000 steps at batch 16 (the reference's train.sh: 80 000), lr 1e-5 with
1 000 warm-up steps, every module trained. Here: 6 250 steps at batch 64, the rest of
sim_scratch's 10 000 steps after stages 1 and 2 (the paper's samples would be 30 000 steps);
lr 3e-4 with 250 warm-up steps; freeze table 'stage3_scratch_lm' (= 'scratch'): everything trained
but the random token embedding.
"""

from configs.sim_stage1 import sim_stage_config


def get_config():
    c = sim_stage_config("stage3")
    c.init_from = "runs/sim_stage2"
    return c
