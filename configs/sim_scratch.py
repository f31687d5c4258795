"""From-scratch training of the `small` preset on MJX scripted-expert demonstrations
(the learning proof).

    python -m evojax.envs.generate --tasks press_button place_orange_in_box ball_in_bucket \\
        --episodes 200 --image-size 112 --image-storage parquet --out runs/sim_data
    python train.py --config=sim_scratch --config.data.config_path=runs/sim_data/dataset.yaml

Everything is trained except the random token embedding (freeze table 'scratch'); SEM's FiLM as
h·(1+γ)+β with zero-initialised modulation (the depth model starts as Evo-1 and learns what depth
adds; the reference's h·γ+β would scale every token by a random γ at step 0); a larger learning rate
than the fine-tuning recipe, no image augmentation (evaluation renders the same scenes), frames
decoded once and cached (the dataset is small). scripts/learning_proof.sh runs the whole proof.

Chunks of 16 actions (the reference predicts 50): eval executes 8 of them, and on the H100 run of
2026-12-25 (benchmarks/RESULTS.md) H = 16 solved more grasps than H = 50 at the same steps
(place_orange_in_box 21 vs 11, ball_in_bucket 18 vs 15 of 100) for less compute.
"""

from configs.common import base_config


def get_config():
    c = base_config("scratch", num_steps=8000)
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
