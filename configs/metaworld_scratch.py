"""From-scratch training on Meta-World scripted demonstrations: `configs/demo.py` on the real envs.

    python -m evojax.evaluation.metaworld_demos --tasks button-press,drawer-close,window-close \\
        --episodes 100 --action-noise 0.5 --render-size 112 --image-size 112 --shadow-size 0 \\
        --multisamples 0 --image-storage parquet --workers 2 --out runs/mw_data
    python train.py --config=metaworld_scratch
    python eval.py --suite=metaworld --checkpoint runs/mw_tiny/final \\
        --tasks button-press,drawer-close,window-close --episodes 50 --workers 2 \\
        --render-size 112 --image-size 112 --shadow-size 0 --multisamples 0 \\
        --no-pad-state-before-norm --out eval_out/mw_tiny/results.json

The `tiny` preset (about 5 M parameters, 56 px) in float32, batch 32, lr 1e-3 with 200 warm-up
steps, as `configs/demo.py`; the data are those of `evojax.evaluation.metaworld_demos` (one view,
`corner2`; state obs[:8]; 4-dim actions). Evaluation renders and sends the pictures as the
demonstrations stored them (--render-size, --image-size and the render flags --shadow-size /
--multisamples must match the demonstrations'); its goal variations (MT1 seed 0) are not among
the demonstrations' (seed 1000 on); --no-pad-state-before-norm serves the state as training
normalized it. Measured on the idle 2-core box (benchmarks/RESULTS.md, "Meta-World (CPU)"):
82.7% mean success (drawer-close 98%, window-close 90%, button-press 60%) after 10 000 steps;
5 000 steps gave 74.0%.

State layout (`--state-layout`, metaworld_client.STATE_LAYOUTS; scripts/metaworld_proof.sh:
MW_STATE_LAYOUT): `reference` (the default) records and serves obs[:8] (hand xyz, gripper opening,
object xyz, the object quaternion's first entry), as the reference client; `goal` appends
Meta-World's observed goal obs[36:39] (the env's `_target_pos`, 11 values), which pick-place and
push need: their goal is neither in obs[:8] nor visible at 112 px. Pass the same layout to
metaworld_demos and to eval.py --suite=metaworld; the demonstrations' info.json names the state's
values, and eval.py refuses a --checkpoint whose norm stats cover another width than the layout's.
Nothing in this config changes with the layout (the model's state input is 24 wide, zero-padded).
"""

from configs.demo import get_config as demo_config


def get_config():
    c = demo_config()
    c.workdir = "runs/mw_tiny"
    c.num_steps = 10000
    c.ckpt_every = 500
    c.data.config_path = "runs/mw_data/dataset.yaml"
    c.data.norm_stats_path = "runs/mw_data/norm_stats.json"
    return c
