#!/usr/bin/env bash
# The Meta-World learning proof on the CPU: Meta-World's scripted policies -> demonstrations
# (evojax.evaluation.metaworld_demos) -> train.py --config=metaworld_scratch (the tiny preset from
# scratch) -> eval.py --suite=metaworld on goal variations the demonstrations never used (MT1 seed
# 0; demonstrations use seed 1000 on). Prints the timestamp and the load average before each phase.
#
# Variables: MW_OUT (output root, default runs/mw_proof), MW_TASKS, MW_DEMOS (successful demos per
# task), MW_NOISE (std of the noise on the demonstrations' executed motion actions), MW_STEPS (train
# steps), MW_EVAL_EPISODES (per task), MW_WORKERS, MW_SIZE (render and image size), MW_RENDER (render flags shared by demonstrations and evaluation, e.g. "--shadow-size 0";
# empty: the scene's own, as the reference), MW_STATE_LAYOUT (the state recorded and served:
# reference = obs[:8], as the reference client, the default; goal = obs[:8] + Meta-World's observed
# goal obs[36:39]), MW_DATA (an existing demonstrations dir: skips step 1; it must have been recorded
# with MW_STATE_LAYOUT, which evaluation checks against the checkpoint's norm stats).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${MW_OUT:-runs/mw_proof}
TASKS=${MW_TASKS:-button-press,drawer-close,window-close}
DEMOS=${MW_DEMOS:-100}
NOISE=${MW_NOISE:-0.5}
STEPS=${MW_STEPS:-10000}
EVAL_EPISODES=${MW_EVAL_EPISODES:-50}
WORKERS=${MW_WORKERS:-2}
SIZE=${MW_SIZE:-112}
LAYOUT=${MW_STATE_LAYOUT:-reference}
read -r -a RENDER <<< "${MW_RENDER:-}"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_use_fusion_emitters=false"
mkdir -p "$OUT"
t0=$(date +%s)
phase() { echo; echo "== $*  [$(date -u +%H:%M:%S) UTC, +$(( $(date +%s) - t0 )) s, load $(cut -d' ' -f1-3 /proc/loadavg)]"; }

DATA=${MW_DATA:-$OUT/data}
if [ -n "${MW_DATA:-}" ]; then
  phase "1/3 demonstrations: reusing $DATA"
else
  phase "1/3 demonstrations: $TASKS, $DEMOS successful scripted episodes per task," \
        "action noise $NOISE, state layout $LAYOUT"
  $PY -m evojax.evaluation.metaworld_demos --tasks "$TASKS" --episodes "$DEMOS" \
    --action-noise "$NOISE" --state-layout "$LAYOUT" \
    --render-size "$SIZE" --image-size "$SIZE" --image-storage parquet --workers "$WORKERS" \
    "${RENDER[@]}" --out "$DATA"
fi

phase "2/3 train.py --config=metaworld_scratch, $STEPS steps"
$PY train.py --config=metaworld_scratch --config.num_steps="$STEPS" \
  --config.data.config_path="$DATA/dataset.yaml" \
  --config.data.norm_stats_path="$DATA/norm_stats.json" \
  --config.workdir="$OUT/train" --config.progress=False

# --no-pad-state-before-norm: the state as training normalized it (docs/serving.md, the quirks)
phase "3/3 eval.py --suite=metaworld: $EVAL_EPISODES episodes per task, unseen goal variations"
$PY eval.py --suite=metaworld --checkpoint "$OUT/train/final" --tasks "$TASKS" \
  --episodes "$EVAL_EPISODES" --workers "$WORKERS" --render-size "$SIZE" --image-size "$SIZE" \
  "${RENDER[@]}" --state-layout "$LAYOUT" --no-pad-state-before-norm --no-progress \
  --out "$OUT/eval/results.json"
phase "done"
