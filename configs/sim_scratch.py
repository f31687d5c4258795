"""From-scratch training of the `small` preset on MJX scripted-expert demonstrations
(the learning proof).

    python -m evojax.envs.generate --tasks press_button place_orange_in_box ball_in_bucket \\
        --episodes 400 --image-size 112 --image-storage parquet --action-noise 0.2 \\
        --out runs/sim_data
    python train.py --config=sim_scratch --config.data.config_path=runs/sim_data/dataset.yaml

Everything is trained except the random token embedding (freeze table 'scratch'); SEM's FiLM as
h·(1+γ)+β with zero-initialised modulation (the depth model starts as Evo-1 and learns what depth
adds; the reference's h·γ+β would scale every token by a random γ at step 0); a larger learning rate
than the fine-tuning recipe; frames decoded once and cached (the dataset is small).
scripts/learning_proof.sh runs the whole proof.

Measured (benchmarks/RESULTS.md, H200, 2026-12-25, use_depth False, 400 demonstrations per task,
10 000 steps, eval K = 8 on unseen layouts): press_button 100, place_orange_in_box 96,
ball_in_bucket 93 of 100 (96.3%).
- No image augmentation: with the camera fixed, a crop or rotation moves the 7-pixel orange by
  several pixels, and even colour jitter alone (hue 0.5) cut the grasping tasks to 62 and 53 at the
  same steps. The price: an unseen table colour (variant `table_color`) fails without colour
  jitter (press_button 0 of 100; 99 with it).
- Chunks of 16 actions (the reference predicts 50): eval executes 8 of them; H = 16 solved more
  grasps than H = 50 at equal steps (21 vs 11, 18 vs 15 of 100, H100 run of the same day).
- 16 LLM tokens a view (pixel shuffle 0.5): `model.downsample_ratio = 1.0` (64 a view) measured
  the same (93 and 97).
"""

from configs.common import base_config


def get_config():
    c = base_config("scratch", num_steps=10000)
    c.model.preset = "small"
    c.model.remat = "none"  # ~50M params at 112 px: activations fit without recompute
    c.workdir = "runs/sim_scratch"
    c.batch_size = 64
    c.lr = 3e-4
    c.warmup_steps = 300
    c.weight_decay = 1e-3
    c.frozen_dtype = ""
    c.log_every = 100
    c.ckpt_every = 2000
    c.use_augmentation = False
    c.model.drop_path_rate = 0.0
    c.model.num_inference_steps = 10
    c.model.horizon = 16
    c.model.film_mode = "one_plus"
    c.model.attention_impl = "xla"  # the learning proof's measured path (benchmarks/RESULTS.md)
    c.data.source = "lerobot"
    c.data.seq_len = 96
    c.data.num_workers = 0
    c.data.num_threads = 8
    c.data.cache_frames = True
    return c
