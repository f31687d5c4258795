#!/usr/bin/env bash
# `make demo`: a policy trained on 2 CPU cores that succeeds. Scripted-expert demonstrations in
# MJX (evojax.envs.generate) -> train.py from scratch (configs/demo.py) -> eval.py (batched MJX
# rollouts, the policy in the loop); with DEMO_STAGES=1, then the stage 1 -> 2 -> 3 recipe for a few
# steps each (off by default: its three compiles cost about 3.5 minutes; tests/test_training.py
# checks the stage hand-off).
# Output under ${DEMO_DIR:-demo_out}/; an earlier run there is moved to ${DEMO_DIR}.prev/ (replacing
# an older one).
#
# Variables: DEMO_CONFIG (demo | demo_full), DEMO_TASKS, DEMO_EPISODES (demos per task),
# DEMO_DATA (an existing demonstrations dir to reuse: skips step 1), DEMO_EVAL_EPISODES,
# DEMO_VARIANTS (evaluated scene variants), DEMO_STAGES (1: run the stage chain), DEMO_STEPS
# (overrides the config's num_steps). `make demo-full` sets them for the longer run.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${DEMO_DIR:-demo_out}
CONFIG=${DEMO_CONFIG:-demo}
TASKS=${DEMO_TASKS:-press_button}
EPISODES=${DEMO_EPISODES:-128}
EVAL_EPISODES=${DEMO_EVAL_EPISODES:-32}
VARIANTS=${DEMO_VARIANTS:-default}
STAGES=${DEMO_STAGES:-0}
N=3; [ "$STAGES" != 0 ] && N=4
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_use_fusion_emitters=false"
if [ -e "$OUT" ]; then
  rm -rf "$OUT.prev"; mv "$OUT" "$OUT.prev"
  echo "(the previous run in $OUT/ is now in $OUT.prev/)"
fi
mkdir -p "$OUT"
t0=$(date +%s)
load() { cut -d' ' -f1-3 /proc/loadavg; }
phase() { echo; echo "== $*  [$(( $(date +%s) - t0 )) s, load $(load)]"; }

DATA=${DEMO_DATA:-$OUT/data}
if [ -n "${DEMO_DATA:-}" ]; then
  phase "1/$N demonstrations: reusing $DATA"
else
  phase "1/$N demonstrations: scripted experts in MJX -> LeRobot v3.0 ($TASKS, $EPISODES per task," \
        "noise-injected)"
  $PY -m evojax.envs.generate --tasks $TASKS --episodes "$EPISODES" --batch 32 --image-size 112 \
    --image-storage parquet --action-noise 0.5 --out "$DATA"
fi

steps=(); [ -n "${DEMO_STEPS:-}" ] && steps=(--config.num_steps="$DEMO_STEPS")
phase "2/$N train.py --config=$CONFIG: the tiny preset trained from scratch (configs/$CONFIG.py)"
$PY train.py --config="$CONFIG" --config.data.config_path="$DATA/dataset.yaml" \
  --config.workdir="$OUT/train" --config.progress=False "${steps[@]}"

phase "3/$N eval.py: $EVAL_EPISODES episodes per task and variant, batched MJX rollouts," \
      "the policy in the loop"
$PY eval.py --checkpoint "$OUT/train/final" --tasks $TASKS --variants $VARIANTS \
  --episodes-per-task "$EVAL_EPISODES" --num-envs "$EVAL_EPISODES" --videos "$EVAL_EPISODES" \
  --execute-steps 8 --image-size 112 --out "$OUT/eval"

if [ "$STAGES" != 0 ]; then
  # The paper's recipe starts from pretrained towers: stage 1 freezes them, so from random weights
  # it cannot learn in minutes. Here it runs 5 steps per stage on the same data to show the hand-off
  # (each stage starts from the previous stage's final/ weights); tests/test_training.py checks it.
  chain=(--config.model.preset=tiny --config.model.dtype=float32 --config.batch_size=8
         --config.num_steps=5 --config.warmup_steps=1 --config.log_every=5 --config.progress=False
         --config.data.source=lerobot --config.data.config_path="$DATA/dataset.yaml"
         --config.data.seq_len=64 --config.data.num_workers=0 --config.ckpt_every=1000)
  phase "4/$N the three-stage recipe, 5 steps per stage (shows the stage 1 -> 2 -> 3 hand-off," \
        "not learning)"
  $PY train.py --config=stage1 "${chain[@]}" --config.workdir="$OUT/stages/stage1"
  $PY train.py --config=stage2 "${chain[@]}" --config.workdir="$OUT/stages/stage2" \
    --config.init_from="$OUT/stages/stage1"
  $PY train.py --config=stage3 "${chain[@]}" --config.workdir="$OUT/stages/stage3" \
    --config.init_from="$OUT/stages/stage2"
fi

echo
echo "demo finished in $(( $(date +%s) - t0 )) s (load $(load); setup not included)"
$PY - "$OUT/eval/results.json" "configs/$CONFIG.py" <<'PYEOF'
import json, sys
res = json.load(open(sys.argv[1]))
print(f"policy trained with {sys.argv[2]} (from scratch), evaluated with eval.py:")
for r in res["rows"]:
    lo, hi = r["ci95"]
    print(f"  {r['name']:<28} {r['successes']}/{r['episodes']} = {r['success_rate']:.0%} "
          f"(95% CI {lo:.0%}-{hi:.0%})")
    for outcome, path in r.get("videos", {}).items():
        print(f"    first {outcome}: {path}")
PYEOF
echo "  data:        $DATA (dataset.yaml + LeRobot v3.0 datasets)"
echo "  checkpoint:  $OUT/train/final   TensorBoard: $OUT/train/tb (pip install tensorboard;"
echo "               tensorboard --logdir $OUT)"
echo "  results:     $OUT/eval/results.json, $OUT/eval/success.png"
if [ "$STAGES" != 0 ]; then
  echo "  stage chain: $OUT/stages/stage{1,2,3}/final"
else
  echo "  the paper's stage 1 -> 2 -> 3 recipe (pretrained towers) is not run here:"
  echo "               DEMO_STAGES=1 make demo adds it (5 steps a stage); tests/test_training.py"
  echo "               checks the hand-off"
fi
