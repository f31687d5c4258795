"""Stage 2 of the paper's three-stage recipe for the `small` preset on the MJX demonstrations:
starts from runs/sim_stage1's final/ weights (configs/sim_stage1.py, whose docstring gives the
paper's values and how they are scaled here) and trains IDEM too.

    python train.py --config=sim_stage2

The paper's stage 2: 10 000 steps at batch 16, lr 1e-5 with 1 000 warm-up steps, IDEM + SEM + the
action expert trained, the vision-language backbone frozen. Here: 2 500 steps at batch 64 (the same
number of samples), lr 3e-4 with 250 warm-up steps (the paper's warm-up samples), freeze table
'stage2_scratch_lm': IDEM, SEM, the action expert and the random-init LLM trained; the vision
tower and the token embedding frozen.
"""

from configs.sim_stage1 import sim_stage_config


def get_config():
    c = sim_stage_config("stage2")
    c.init_from = "runs/sim_stage1"
    return c
