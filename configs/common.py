"""The reference recipe shared by the three stages; stage files override what differs."""

import ml_collections

from evojax.data.augment import augment_params
from evojax.training.model_config import model_section


def base_config(stage: str, num_steps: int) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.stage = stage  # freeze table: evojax.training.freeze.STAGE_TABLES[stage]
    # the model settings, declared on its config dataclasses (evojax/training/model_config.py)
    c.model = model_section("full")
    # Full preset, batch 16, one 80 GB GPU: without remat the stage-3 step needs ~345 GB
    # (measured on an H100, XLA attention), so the stages recompute each layer's forward in the
    # backward pass.
    c.model.remat = "full"
    c.workdir = f"runs/{stage}"
    c.init_from = ""  # previous stage's workdir (weights only) or an evojax params dir
    # separately pretrained towers (evojax.training.towers.TOWERS: vision = vlm/vision/, idem =
    # idem/): each non-empty entry, an evojax checkpoint dir or a run's workdir (its final/) holding
    # the tower at the same param path, replaces that subtree after the init (and init_from)
    c.init_towers = ml_collections.ConfigDict({"vision": "", "idem": ""})
    c.resume = False  # continue an interrupted run of this stage from workdir
    c.overwrite = False  # a fresh run in a workdir with checkpoints: delete them first
    c.seed = 0
    c.host_init = True  # random init drawn on the host CPU, then sharded (False: jitted on device)
    c.batch_size = 16  # global batch
    c.num_steps = num_steps
    c.lr = 1e-5
    c.warmup_steps = 1000
    c.weight_decay = 1e-3
    c.clip_norm = 1.0
    c.b1, c.b2, c.eps = 0.9, 0.999, 1e-8
    c.frozen_dtype = "bfloat16"  # frozen params are stored in this dtype ('' keeps param_dtype)
    c.mesh_shape = (-1, 1, 1)  # (data, fsdp, tensor); -1 = the remaining devices
    c.distributed = (
        "auto"  # 'auto' | 'on' | 'off': jax.distributed process group (evojax/distributed.py)
    )
    c.distributed_init_timeout_s = (
        300  # coordinator unreachable / a process missing: fail after this
    )
    c.distributed_heartbeat_timeout_s = (
        100  # a process silent this long is declared dead; the others stop
    )
    c.distributed_shutdown_timeout_s = (
        300  # how long a finished process waits for the others at exit
    )
    c.log_every = 50
    c.ckpt_every = 2500
    c.keep_checkpoints = 2
    c.async_checkpoints = True
    c.max_bad_steps = 20  # this many non-finite steps in a row stop the run
    c.peak_tflops_per_device = 989.0  # H100 bf16 dense, for the MFU estimate
    c.mfu_estimate = False  # True: log MFU (lowers a second train step at start to count FLOPs)
    c.progress = True
    c.compilation_cache_dir = ""  # evojax.compile_cache: a second start loads compiled programs
    c.wandb_project = ""  # set: also log to Weights & Biases (process 0; needs `pip install wandb`)
    c.wandb_entity = ""  # '' = wandb's default entity
    c.wandb_run_name = ""  # '' = wandb picks one
    c.wandb_mode = ""  # '' (wandb's default / WANDB_MODE) | 'online' | 'offline' | 'disabled'
    c.use_augmentation = True  # the reference's image augmentation (p = 0.5 per view), on device
    # its parameters (p, crop scale and ratio, rotation degrees, colour jitter), the reference's
    # by default: evojax.data.augment.AugmentConfig
    c.augment = ml_collections.ConfigDict(augment_params())
    # in-training evaluation (batched MJX rollouts, evojax.evaluation.mjx_eval as eval.py's)
    c.eval = ml_collections.ConfigDict()
    c.eval.every = 0  # > 0: every N steps, success and stages reached to TensorBoard
    c.eval.tasks = "place_orange_in_box"  # MJX task names, space- or comma-separated
    c.eval.episodes = 16  # per task
    c.eval.num_envs = 16  # envs per rollout call (episodes run in calls of this many)
    c.eval.execute_steps = 8  # actions executed per sampled chunk (also the held-out metric's)
    c.eval.max_steps = 0  # 0: the task's own limit
    c.eval.image_size = 64
    c.holdout_every = 0  # > 0: every N steps, sampled chunks' MSE on held-out demos to TensorBoard
    c.holdout_samples = 256  # held-out windows measured (fixed, spread over the held-out episodes)
    c.data = ml_collections.ConfigDict()
    c.data.source = "synthetic"  # 'synthetic' | 'lerobot'
    c.data.config_path = ""  # the reference's dataset YAML (source 'lerobot')
    c.data.num_views = 3
    c.data.seq_len = 1024
    c.data.action_dims = 7  # synthetic: native action dims (rest padded and masked)
    c.data.num_workers = 4
    c.data.num_threads = 8
    c.data.norm_stats_path = (
        ""  # '' computes them from parquet (written to WORKDIR/norm_stats.json)
    )
    c.data.skip_bad_episodes = False
    c.data.cache_frames = False  # decode each episode's video once and keep the frames in memory
    c.data.allow_missing_cameras = False  # True: skip view_map cameras a dataset lacks (reference)
    c.data.strict_prompts = (
        False  # True: a task_index without a task fails (reference: empty prompt)
    )
    c.data.holdout_episodes = 0  # the last N episodes of each dataset: not trained on, held out
    return c
