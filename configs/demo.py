"""`make demo`'s training run: `configs/sim_scratch.py` scaled to 2 CPU cores.

    python train.py --config=demo --config.data.config_path=demo_out/data/dataset.yaml

The `tiny` preset (about 5 M parameters, 56 px: 4 LLM tokens per view) in float32, trained from
scratch on one task's scripted-expert demonstrations for 2 700 steps at batch 32, lr 1e-3 with 200
warm-up steps. Data mattered more than steps in the runs of benchmarks/RESULTS.md (press_button,
3 000 steps, K = 8): 64 noise-injected demos gave 24/32 and 51/64, 128 gave 31/32 and 64/64;
`scripts/demo.sh` makes 128. Everything else as sim_scratch: SEM's FiLM as h·(1+γ)+β with
zero-initialised modulation, no image augmentation, frames decoded once and cached.
`configs/demo_full.py` adds the augmentation that unseen table colours need.
"""

from configs.sim_scratch import get_config as sim_scratch_config


def get_config():
    c = sim_scratch_config()
    c.model.preset = "tiny"
    c.model.dtype = "float32"
    c.workdir = "demo_out/train"
    c.num_steps = 2700
    c.batch_size = 32
    c.lr = 1e-3
    c.warmup_steps = 200
    c.log_every = 200
    c.ckpt_every = 1000
    c.data.seq_len = 48  # press_button's prompt is 40 tokens
    c.model.horizon = 50  # the chunk length the demo's timings and successes were measured with
    return c
