#!/usr/bin/env bash
# The learning proof: scripted-expert demonstrations -> train.py (configs/sim_scratch.py, the `small`
# preset from scratch), several runs side by side on one accelerator -> eval.py on the seen tasks and
# on unseen scene variants, with where each failed episode stopped (eval.py's stages). Everything is a
# knob, so the same script runs on a GPU or, scaled down, on the CPU:
#   LP_DIR LP_TASKS LP_EPISODES LP_STEPS LP_BATCH LP_EVAL_EPISODES LP_DTYPE LP_GEN_BATCH
#   LP_ACTION_NOISE   noise injection in the demonstrations (std of N(0, s^2) on the executed motion)
#   LP_EXECUTE_STEPS  the K values evaluated (actions executed per sampled chunk)
#   LP_VARIANTS       unseen scene variants, each its own eval.py with the last K ("" skips them; a task without
#                     a variant, e.g. press_button's `height`, is skipped by eval.py)
#   LP_EVAL_MEM_FRACTION  each eval.py's share of the accelerator's memory (default: 0.9 over all
#                     of them, which run at once)
#   LP_HOLDOUT        demonstrations per task held out of training for the held-out metric, logged
#                     every LP_HOLDOUT_EVERY steps (default 10 and STEPS/4; 0: none)
#   LP_TRAIN_FLAGS    train.py flags of every run
#   LP_RUNS           the runs, by name (default "depth no_depth"); per run NAME:
#     LP_FLAGS_NAME   its own train.py flags (default: depth -> use_depth=True, no_depth -> False)
#     LP_DATA_NAME    its dataset, a name of LP_DATASETS (default: the first)
#     LP_EVAL_NAME    its own eval.py flags (e.g. --privileged-state)
#     LP_VARIANTS_NAME  its own variants, when set (set and empty: none)
#     LP_CHAIN_NAME   its train.py configs in order (default: sim_scratch), e.g. "sim_stage1
#                     sim_stage2 sim_stage3": each stage starts from the previous one's final/
#                     (workdirs LP_DIR/NAME.CONFIG, the last one LP_DIR/NAME); LP_STEPS sets the
#                     steps of a one-config run only, a chain keeps its configs' own unless
#                     LP_CHAIN_STEPS lists one count per stage
#     LP_TOWERS_NAME  the pretrained towers its first stage loads (default "vision idem"; "" none)
#   LP_DATASETS       the datasets, by name (default "demos"); LP_GEN_NAME: its own generate flags
#   LP_PRETRAIN       pretraining configs run side by side before the policies (e.g.
#                     "pretrain_depth pretrain_vision"; workdirs LP_DIR/CONFIG, kept across reruns),
#                     with LP_PRETRAIN_FLAGS; a run's first stage then loads the towers
#                     (--config.init_towers: vision from pretrain_vision, idem from pretrain_depth)
# Each dataset is generated once (kept across reruns of the same LP_DIR), every run trains and
# evaluates side by side. The summary at the end lists each run's results.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
DIR=${LP_DIR:-runs/learning_proof}
TASKS=${LP_TASKS:-"press_button place_orange_in_box ball_in_bucket"}
EPISODES=${LP_EPISODES:-400}
STEPS=${LP_STEPS:-10000}
BATCH=${LP_BATCH:-64}
EVAL_EPISODES=${LP_EVAL_EPISODES:-100}
DTYPE=${LP_DTYPE:-bfloat16}
ACTION_NOISE=${LP_ACTION_NOISE:-0.2}
EXECUTE_STEPS=${LP_EXECUTE_STEPS:-"8"}
VARIANTS=${LP_VARIANTS-"shift table_color distractors height"}
RUNS=${LP_RUNS:-"depth no_depth"}
DATASETS=${LP_DATASETS:-"demos"}
HOLDOUT=${LP_HOLDOUT:-10}
HOLDOUT_EVERY=${LP_HOLDOUT_EVERY:-$(( STEPS / 4 > 0 ? STEPS / 4 : 1 ))}
HOLDOUT_FLAGS=""
[ "$HOLDOUT" -gt 0 ] && HOLDOUT_FLAGS="--config.data.holdout_episodes=$HOLDOUT --config.holdout_every=$HOLDOUT_EVERY"
t0=$(date +%s)
mkdir -p "$DIR"

var() { local v="$1"; echo "${!v:-}"; }  # the value of the variable named $1, or ""
run_flags() {
  local f; f=$(var "LP_FLAGS_$1")
  if [ -z "$f" ]; then
    case $1 in depth) f="--config.model.use_depth=True" ;; no_depth) f="--config.model.use_depth=False" ;; esac
  fi
  echo "$f"
}
run_variants() { local v="LP_VARIANTS_$1"; [ -n "${!v+set}" ] && echo "${!v}" || echo "$VARIANTS"; }
run_data() { local d; d=$(var "LP_DATA_$1"); echo "${d:-${DATASETS%% *}}"; }

generate() {  # dataset name
  [ -f "$DIR/data_$1/dataset.yaml" ] && return 0
  echo "== demonstrations $1: $EPISODES per task ($TASKS), $(var "LP_GEN_$1")"
  $PY -m evojax.envs.generate --tasks $TASKS --episodes "$EPISODES" --batch "${LP_GEN_BATCH:-64}" \
    --image-size 112 --image-storage parquet --action-noise "$ACTION_NOISE" $(var "LP_GEN_$1") \
    --out "$DIR/data_$1" > "$DIR/data_$1.log" 2>&1
  tail -n "$(echo $TASKS | wc -w)" "$DIR/data_$1.log"
}
PRETRAIN=${LP_PRETRAIN:-}
declare -A TOWER_RUN=([vision]=pretrain_vision [idem]=pretrain_depth)  # tower -> its pretraining
pretrain() {  # pretraining config name
  [ -d "$DIR/$1/final" ] && return 0
  $PY train.py --config="$1" --config.workdir="$DIR/$1" --config.model.dtype="$DTYPE" \
    ${LP_PRETRAIN_FLAGS:-} > "$DIR/$1.log" 2>&1
}
tower_flags() {  # run name: the first stage's --config.init_towers flags
  [ -n "$PRETRAIN" ] || return 0
  local want v="LP_TOWERS_$1" t out=""
  want="vision idem"; [ -n "${!v+set}" ] && want=${!v}
  for t in vision idem; do
    if [[ " $want " == *" $t "* ]]; then out="$out --config.init_towers.$t=$DIR/${TOWER_RUN[$t]}"
    else out="$out --config.init_towers.$t="; fi
  done
  echo "$out"
}
train() {  # run name: its chain of configs, each stage from the previous stage's final/
  local chain cfg wd prev="" i=0 n extra steps
  chain=$(var "LP_CHAIN_$1"); chain=${chain:-sim_scratch}
  n=$(echo $chain | wc -w)
  read -r -a steps <<< "${LP_CHAIN_STEPS:-}"
  : > "$DIR/$1.train.log"
  for cfg in $chain; do
    i=$((i + 1))
    wd="$DIR/$1"; [ "$i" -lt "$n" ] && wd="$DIR/$1.$cfg"
    extra=""
    [ "$n" -eq 1 ] && extra="--config.num_steps=$STEPS"
    [ "$n" -gt 1 ] && [ -n "${steps[$((i - 1))]:-}" ] && extra="--config.num_steps=${steps[$((i - 1))]}"
    [ -n "$prev" ] && extra="$extra --config.init_from=$prev"
    [ "$i" -eq 1 ] && extra="$extra $(tower_flags "$1")"
    echo "== stage $i/$n: $cfg -> $wd" >> "$DIR/$1.train.log"
    $PY train.py --config="$cfg" --config.workdir="$wd" \
      --config.batch_size="$BATCH" --config.model.dtype="$DTYPE" \
      --config.data.config_path="$DIR/data_$(run_data "$1")/dataset.yaml" --config.progress=False \
      $HOLDOUT_FLAGS ${LP_TRAIN_FLAGS:-} $(run_flags "$1") $extra >> "$DIR/$1.train.log" 2>&1
    prev=$wd
  done
}
evaluate() {  # run name: one eval.py per K and one per variant (with the last K), all at once
  local k pids=() rc=0 v
  for k in $EXECUTE_STEPS; do
    $PY eval.py --checkpoint "$DIR/$1/final" --tasks $TASKS --episodes-per-task "$EVAL_EPISODES" \
      --num-envs "$EVAL_EPISODES" --execute-steps "$k" --image-size 112 --videos 1 --seed 1 \
      --out "$DIR/$1.k$k.eval" --attention xla $(var "LP_EVAL_$1") > "$DIR/$1.k$k.eval.log" 2>&1 &
    pids+=($!)
  done
  for v in $(run_variants "$1"); do
    $PY eval.py --checkpoint "$DIR/$1/final" --tasks $TASKS --variants "$v" \
      --episodes-per-task "$EVAL_EPISODES" --num-envs "$EVAL_EPISODES" --execute-steps "$k" \
      --image-size 112 --videos 1 --seed 1 --out "$DIR/$1.k$k.$v.eval" --attention xla \
      $(var "LP_EVAL_$1") > "$DIR/$1.k$k.$v.eval.log" 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p" || rc=1; done
  return $rc
}
side_by_side() {  # function: runs it for every run at once, fails if any failed
  local pids=() r rc=0
  for r in $RUNS; do "$1" "$r" & pids+=($!); done
  for p in "${pids[@]}"; do wait "$p" || rc=1; done
  return $rc
}

for d in $DATASETS; do generate "$d" & done
for p in $PRETRAIN; do pretrain "$p" & done
wait
echo "demos (and pretraining) done at $(( $(date +%s) - t0 )) s"
for p in $PRETRAIN; do
  [ -d "$DIR/$p/final" ] || { echo "pretraining $p failed: see $DIR/$p.log"; exit 1; }
  echo "== $p: $(grep -E "held out" "$DIR/$p.log" | tail -1)"
done
n_runs=$(echo $RUNS | wc -w)
# each run's share of the accelerator's memory (JAX preallocates 75% otherwise)
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-$(awk "BEGIN {print 0.9 / $n_runs}")}
side_by_side train || echo "a training failed: see $DIR/*.train.log"
echo "training done at $(( $(date +%s) - t0 )) s"
# every eval.py of every run at once: each K and each variant is its own process
n_evals=$(( $(echo $EXECUTE_STEPS | wc -w) + $(echo $VARIANTS | wc -w) ))
export XLA_PYTHON_CLIENT_MEM_FRACTION=${LP_EVAL_MEM_FRACTION:-$(awk "BEGIN {print 0.9 / $n_runs / $n_evals}")}
side_by_side evaluate || echo "an evaluation failed: see $DIR/*.eval.log"
echo "eval done at $(( $(date +%s) - t0 )) s"
for run in $RUNS; do
  [ -f "$DIR/$run.train.log" ] || continue
  echo "== $run: $(run_flags "$run") (data $(run_data "$run"))"; grep -E "loss" "$DIR/$run.train.log" | tail -1 || true
  grep -E "holdout" "$DIR/$run.train.log" | tail -1 || true
  for k in $EXECUTE_STEPS; do
    [ -f "$DIR/$run.k$k.eval/results.json" ] || continue
    echo "-- $run, K = $k"; grep -E "/default|mean success" "$DIR/$run.k$k.eval.log"
  done
  for v in $(run_variants "$run"); do
    [ -f "$DIR/$run.k$k.$v.eval/results.json" ] || continue
    echo "-- $run, K = $k, unseen variant $v"; grep -E "/$v|mean success" "$DIR/$run.k$k.$v.eval.log"
  done
done
echo "learning proof finished in $(( $(date +%s) - t0 )) s"
