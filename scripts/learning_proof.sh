#!/usr/bin/env bash
# The learning proof (issue 8): scripted-expert demos -> train.py (configs/sim_scratch.py, the `small`
# preset from scratch) with and without IDEM -> eval.py on the seen tasks. Both trainings share one
# accelerator (run side by side). Everything is a knob so the same script runs on a GPU or, scaled
# down, on CPU:
#   LP_DIR LP_TASKS LP_EPISODES LP_STEPS LP_BATCH LP_EVAL_EPISODES LP_DTYPE LP_GEN_BATCH LP_ABLATION
#   LP_ACTION_NOISE (noise injection in the demos: the experts recover from perturbed motions)
#   LP_EXECUTE_STEPS (the K values evaluated: actions executed per sampled chunk)
#   LP_VARIANTS (unseen scene variants, evaluated after the seen tasks with the last K; "" skips them)
#   LP_TRAIN_FLAGS (extra train.py flags, e.g. "--config.model.preset=tiny --config.lr=1e-3")
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
DIR=${LP_DIR:-runs/learning_proof}
TASKS=${LP_TASKS:-"press_button place_orange_in_box ball_in_bucket"}
EPISODES=${LP_EPISODES:-200}
STEPS=${LP_STEPS:-8000}
BATCH=${LP_BATCH:-64}
EVAL_EPISODES=${LP_EVAL_EPISODES:-100}
DTYPE=${LP_DTYPE:-bfloat16}
ABLATION=${LP_ABLATION:-1}
ACTION_NOISE=${LP_ACTION_NOISE:-0.5}
EXECUTE_STEPS=${LP_EXECUTE_STEPS:-"4 8"}  # K = 4 first: its results are written first
VARIANTS=${LP_VARIANTS-"height shift table_color distractors"}
t0=$(date +%s)
mkdir -p "$DIR"

if [ ! -f "$DIR/data/dataset.yaml" ]; then
  echo "== demonstrations: $EPISODES per task ($TASKS)"
  $PY -m evojax.envs.generate --tasks $TASKS --episodes "$EPISODES" --batch "${LP_GEN_BATCH:-64}" \
    --image-size 112 --image-storage parquet --action-noise "$ACTION_NOISE" --out "$DIR/data"
fi
echo "demos done at $(( $(date +%s) - t0 )) s"

train() {  # name use_depth
  $PY train.py --config=sim_scratch --config.workdir="$DIR/$1" --config.num_steps="$STEPS" \
    --config.batch_size="$BATCH" --config.model.dtype="$DTYPE" --config.model.use_depth="$2" \
    --config.data.config_path="$DIR/data/dataset.yaml" --config.progress=False ${LP_TRAIN_FLAGS:-} \
    > "$DIR/$1.train.log" 2>&1
}
evaluate() {  # name: one eval.py per K in LP_EXECUTE_STEPS (XLA attention, as configs/sim_scratch.py)
  local k
  for k in $EXECUTE_STEPS; do
    $PY eval.py --checkpoint "$DIR/$1/final" --tasks $TASKS --episodes-per-task "$EVAL_EPISODES" \
      --num-envs "$EVAL_EPISODES" --execute-steps "$k" --image-size 112 --videos 1 --out "$DIR/$1.k$k.eval" \
      --attention xla > "$DIR/$1.k$k.eval.log" 2>&1
  done
  [ -n "$VARIANTS" ] || return 0
  $PY eval.py --checkpoint "$DIR/$1/final" --tasks $TASKS --variants $VARIANTS \
    --episodes-per-task "$EVAL_EPISODES" --num-envs "$EVAL_EPISODES" --execute-steps "$k" \
    --image-size 112 --videos 1 --out "$DIR/$1.k$k.variants.eval" --attention xla \
    > "$DIR/$1.k$k.variants.eval.log" 2>&1
}

if [ "$ABLATION" = 1 ]; then
  export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.45}
  train depth True & p1=$!
  train no_depth False & p2=$!
  wait $p1; wait $p2
else
  train depth True
fi
echo "training done at $(( $(date +%s) - t0 )) s"
if [ "$ABLATION" = 1 ]; then  # side by side too: most of an evaluation is compiling each task's rollout
  evaluate depth & p1=$!
  evaluate no_depth & p2=$!
  wait $p1; wait $p2
else
  evaluate depth
fi
echo "eval done at $(( $(date +%s) - t0 )) s"
for run in depth no_depth; do
  [ -f "$DIR/$run.train.log" ] || continue
  echo "== $run"; grep -E "loss" "$DIR/$run.train.log" | tail -2 || true
  for k in $EXECUTE_STEPS; do
    [ -f "$DIR/$run.k$k.eval/results.json" ] || continue
    echo "-- $run, K = $k"; tail -n 4 "$DIR/$run.k$k.eval.log"
  done
  [ -f "$DIR/$run.k$k.variants.eval/results.json" ] || continue
  echo "-- $run, K = $k, unseen variants"; tail -n 16 "$DIR/$run.k$k.variants.eval.log"
done
echo "learning proof finished in $(( $(date +%s) - t0 )) s"
