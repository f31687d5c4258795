"""Stage 1 of the paper's three-stage recipe, for the `small` preset on the MJX scripted-expert
demonstrations, starting from separately pretrained towers (stage 1 -> sim_stage2 -> sim_stage3).

    python -m evojax.envs.generate --tasks press_button place_orange_in_box ball_in_bucket \\
        --episodes 400 --image-size 112 --image-storage parquet --action-noise 0.2 \\
        --out runs/sim_data
    python train.py --config=sim_stage1    # init_towers: runs/pretrain_vision, runs/pretrain_depth
    python train.py --config=sim_stage2    # init_from runs/sim_stage1
    python train.py --config=sim_stage3    # init_from runs/sim_stage2

The data and model as configs/sim_scratch.py (112 px, chunks of 16 actions, SEM's FiLM as
h·(1+γ)+β with zero-initialised modulation, no image augmentation, use_depth True, batch 64, frames
decoded once and cached). The vision tower (vlm/vision/: InternViT and its mlp1 projector) comes
from the final/ of the vision pretraining run (runs/pretrain_vision), the depth tower (idem/) from
the depth pretraining run's (runs/pretrain_depth): `config.init_towers`; everything else starts at
its random init.

The paper's recipe (its Meta-World table; the reference's train.sh has the same values but 80 000
stage-3 steps): batch 16, AdamW at lr 1e-5 in every stage, a linear warm-up of 1 000 steps and a
cosine decay restarted in every stage, weight decay 1e-3, clip norm 1.0; stage 1: 5 000 steps (SEM
and the action expert trained, IDEM and the vision-language backbone frozen); stage 2: 10 000
(+ IDEM); stage 3: 120 000 (everything); each stage starts from the previous stage's final
checkpoint, weights only.

Scaled here to batch 64 and sim_scratch's learning rate:
- Steps: stages 1 and 2 see the paper's number of samples (5 000 x 16 = 1 250 x 64,
  10 000 x 16 = 2 500 x 64); stage 3 gets the rest of sim_scratch's 10 000 steps, 6 250 (the
  paper's 120 000 x 16 samples would be 30 000 steps at batch 64, three times sim_scratch's whole
  run, which reached 96% from random weights). 10 000 steps in all.
- Warm-up: 250 steps in every stage (the paper's 1 000 x 16 samples at batch 64).
- Learning rate: 3e-4 in every stage, sim_scratch's, as the paper keeps one rate across the stages;
  the paper's 1e-5 fine-tunes a pretrained 1B model, where most of ours starts at random init.
  Weight decay 1e-3 and clip norm 1.0 as the paper.

The language model: the paper's is pretrained (InternVL3's Qwen2.5 layers) and frozen until stage 3;
the small preset's is not pretrained, it starts at random init. Frozen, stages 1 and 2 would train
SEM and the action expert on the features of a random 4-layer transformer (the vision tokens and
the prompt mixed by random attention), which stage 3 then changes under them. So the stages here
use freeze tables for a random LLM (evojax.training.freeze.STAGE_TABLES 'stage1_scratch_lm' ..
'stage3_scratch_lm'): the LLM (vlm/language_model/) trains from stage 1 on, with SEM and the action
expert; the pretrained towers are frozen as the paper freezes them (vision until stage 3, IDEM in
stage 1); the random token embedding (vlm/embed_tokens/, 39 M of the ~50 M parameters) stays frozen
in every stage, as in sim_scratch (freeze table 'scratch', which is stage 3's table).
"""

from configs.sim_scratch import get_config as sim_scratch_config

STEPS = {"stage1": 1250, "stage2": 2500, "stage3": 6250}  # 10 000 in all, sim_scratch's
WARMUP_STEPS = 250  # every stage
LR = 3e-4  # every stage


def sim_stage_config(stage: str):
    """The config of `stage` ('stage1' | 'stage2' | 'stage3') of the chain."""
    c = sim_scratch_config()
    c.stage = f"{stage}_scratch_lm"
    c.workdir = f"runs/sim_{stage}"
    c.num_steps = STEPS[stage]
    c.lr = LR
    c.warmup_steps = WARMUP_STEPS
    c.weight_decay = 1e-3
    c.clip_norm = 1.0
    c.ckpt_every = 1000
    c.frozen_dtype = ""  # frozen towers kept in float32: handed on to the next stage bit for bit
    c.use_augmentation = False
    c.model.preset = "small"  # 112 px (the preset's image size), 16 LLM tokens a view
    c.model.use_depth = True
    c.model.horizon = 16
    c.model.film_mode = "one_plus"
    c.data.config_path = "runs/sim_data/dataset.yaml"
    return c


def get_config():
    c = sim_stage_config("stage1")
    c.init_towers.vision = "runs/pretrain_vision"
    c.init_towers.idem = "runs/pretrain_depth"
    return c
