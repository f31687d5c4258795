#!/usr/bin/env bash
# The GPU benchmark suite, in phases; each phase fits a 10-minute command. Run them in order, e.g.
#   bash benchmarks/gpu_suite.sh setup lp_start lp_wait     # the learning proof, in its own process session
#   bash benchmarks/gpu_suite.sh lp_wait rollout            # collect it, then the rollout benchmark
#                                                           # (skipped while the proof still runs)
#   bash benchmarks/gpu_suite.sh setup train train1         # stage-3 (remat full, vision=dots; traced) and stage-1 steps
#   bash benchmarks/gpu_suite.sh setup train_dots           # stage 3 with remat dots (out of memory on 80 GB)
#   bash benchmarks/gpu_suite.sh setup infer                # inference cases, traced
#   bash benchmarks/gpu_suite.sh setup rollout infer_graphs # rollout; sampler variants (graphs, XLA attn)
#   bash benchmarks/gpu_suite.sh loader                     # the data loader (needs .whl/data: av, grain)
#   bash benchmarks/gpu_suite.sh train_loader               # `train` with the loader beside it
#   bash benchmarks/gpu_suite.sh setup envs                 # MJX physics / rendering
# Results: benchmarks/RESULTS.md. Logs and JSON lines go to $OUT (or benchmarks/out). `setup` installs
# the wheels in .whl/mj (mujoco, mujoco-mjx, ml-collections, ...) where the image lacks them. Knobs:
# SUITE_SCALE=tiny runs every phase at tiny sizes (CPU smoke test), LP_WAIT_S bounds lp_wait, LP_* set
# scripts/learning_proof.sh's knobs (LP_STEPS, LP_EXECUTE_STEPS, LP_ABLATION, ...), SUITE_T_* bound each
# benchmark, SUITE_ROLLOUT_B lists the rollout's batch sizes (default "64 16").
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=$(realpath -m "${OUT:-benchmarks/out}")
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/evojax-jax-cache}
PY=${PY:-python3}
LP_DIR=${LP_DIR:-/tmp/lp}
export PYTHONPATH=$PWD:/tmp/site:/tmp/site_data${PYTHONPATH:+:$PYTHONPATH}
tiny=0; [ "${SUITE_SCALE:-full}" = tiny ] && tiny=1

log() { echo "[$(date +%H:%M:%S)] $*" | tee -a "$OUT/suite.log"; }
bench() {  # name seconds command...; skipped while a learning proof shares the GPU (its timings would mix)
  local name=$1 t=$2; shift 2
  if pgrep -f "[l]earning_proof.sh" > /dev/null; then
    log "skip $name: the learning proof is still running on this machine"
    return
  fi
  log "start $name (limit ${t}s)"
  timeout --signal=KILL "$t" "$@" > "$OUT/$name.log" 2>&1
  log "end $name rc=$?"
  tail -n 25 "$OUT/$name.log"
}

wheels() {  # DIR TARGET MODULES: pip-install DIR's wheels into TARGET unless `import MODULES` works already
  if [ -d "$1" ] && ! $PY -c "import $3" 2>/dev/null; then
    $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
      --target "$2" "$1"/*.whl || exit 1
  fi
}
gpu_info() {
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | tee -a "$OUT/suite.log"
}
loader_bench() {  # DECODE_S LOADER_S COUNTS: 448² 3-view mp4 samples, decode in 1 + COUNTS processes, loader 0 + COUNTS workers
  bench data_loader_decode "$1" $PY benchmarks/data_loader.py --decode-only --data /tmp/loader_bench --procs 1 $3
  bench data_loader "$2" $PY benchmarks/data_loader.py --data /tmp/loader_bench --batch 16 --batches 20 \
    --workers 0 $3
}

train_traces() {  # the op summary and the traces of train_step.py --trace /tmp/evojax-train-traces
  $PY benchmarks/trace_summary.py /tmp/evojax-train-traces --chunks 2 > "$OUT/train_trace_summary.log" 2>&1
  (cd /tmp/evojax-train-traces 2>/dev/null && find . -name '*.trace.json.gz' | tar czf "$OUT/train_traces.tgz" -T -)
}

for phase in "$@"; do
  case $phase in
    setup)
      wheels .whl/mj /tmp/site "mujoco, ml_collections"
      gpu_info
      $PY -c 'import jax; print("jax", jax.__version__, jax.devices())' | tee -a "$OUT/suite.log"
      ;;
    infer)
      rm -rf /tmp/evojax-traces
      if [ $tiny = 1 ]; then
        bench inference 300 $PY benchmarks/inference.py --preset tiny --dtype float32 --iters 3 \
          --steps 5 --cases 1x2e,1x2ep --trace /tmp/evojax-traces --out "$OUT/inference.jsonl"
      else  # medians of 50: 1x3e = eval.py's default (towers cuDNN, expert XLA), p = the expert's
        # context also padded to a multiple of 8 (else XLA pads the 1 025 keys in every GEMM), and
        # batch 16 with the expert on XLA and on cuDNN
        bench inference "${SUITE_T_INFER:-420}" $PY benchmarks/inference.py --preset full \
          --dtype bfloat16 --attention cudnn --cases 1x3e,1x3ep,16x3e,16x3 --iters 50 \
          --trace /tmp/evojax-traces --out "$OUT/inference.jsonl"
      fi
      $PY benchmarks/trace_summary.py /tmp/evojax-traces > "$OUT/trace_summary.log" 2>&1
      (cd /tmp/evojax-traces 2>/dev/null && find . -name '*.trace.json.gz' | tar czf "$OUT/traces.tgz" -T -)
      ;;
    infer_graphs)  # CUDA graphs around the Euler loop (case suffix g); the expert on XLA attention (e)
      if [ $tiny = 1 ]; then
        bench inference_graphs 300 $PY benchmarks/inference.py --preset tiny --dtype float32 --iters 3 \
          --steps 5 --cases 1x2g,1x2e --out "$OUT/inference_graphs.jsonl"
      else
        bench inference_graphs "${SUITE_T_INFER_GRAPHS:-300}" $PY benchmarks/inference.py --preset full \
          --dtype bfloat16 --attention cudnn --cases 1x3g,1x3u50g,1x3e --iters 50 --out "$OUT/inference_graphs.jsonl"
      fi
      ;;
    train)
      if [ $tiny = 1 ]; then
        rm -rf /tmp/evojax-train-traces
        bench train_step 300 $PY benchmarks/train_step.py --preset tiny --batch 2 --steps 2 \
          --stages stage3 --remat full,dots --scan --trace /tmp/evojax-train-traces --out "$OUT/train_step.jsonl"
      else
        # everything recomputed, then InternViT's matmul outputs saved (`dots` everywhere needs 47 GB
        # of XLA temp beside the state); a policy that cannot fit stops after its compile; both traced
        rm -rf /tmp/evojax-train-traces
        bench train_step "${SUITE_T_TRAIN:-420}" $PY benchmarks/train_step.py --preset full \
          --batch 16 --stages stage3 --remat full,vision=dots+idem=full+lm=full+expert=full --scan \
          --attention cudnn --steps 6 \
          --trace /tmp/evojax-train-traces --out "$OUT/train_step.jsonl"
      fi
      train_traces
      ;;
    train_dots)
      rm -rf /tmp/evojax-train-traces
      bench train_step_dots "${SUITE_T_TRAIN_DOTS:-300}" $PY benchmarks/train_step.py --preset full \
        --batch 16 --stages stage3 --remat dots --scan --attention cudnn --steps 6 \
        --trace /tmp/evojax-train-traces --out "$OUT/train_step_dots.jsonl"
      train_traces
      ;;
    train1)
      if [ $tiny = 1 ]; then
        bench train_step1 300 $PY benchmarks/train_step.py --preset tiny --batch 2 --steps 2 \
          --stages stage1 --remat full --scan --out "$OUT/train_step1.jsonl"
      else
        bench train_step1 "${SUITE_T_TRAIN1:-150}" $PY benchmarks/train_step.py --preset full \
          --batch 16 --stages stage1 --remat full --scan --attention cudnn --steps 6 \
          --out "$OUT/train_step1.jsonl"
      fi
      ;;
    envs)
      if [ $tiny = 1 ]; then
        bench envs 300 $PY benchmarks/envs.py --batch-sizes 2 --steps 5 --image-size 32 --sweep 0
      else
        bench envs "${SUITE_T_ENVS:-120}" $PY benchmarks/envs.py --batch-sizes 1 64 512 4096 \
          --image-size 224 --sweep 0
      fi
      ;;
    loader)  # the GPU host's CPUs feeding the loader; carry .whl/data (av + grain), not .whl/mj
      # a target of its own: a learning proof running beside it keeps its /tmp/site untouched
      wheels .whl/data /tmp/site_data "av, grain"
      if [ $tiny = 1 ]; then
        bench data_loader 300 $PY benchmarks/data_loader.py --data /tmp/loader_bench_tiny --episodes 2 \
          --frames 8 --size 64 --batch 2 --batches 2 --workers 0 1 --procs 1
      else
        loader_bench "${SUITE_T_DECODE:-120}" "${SUITE_T_LOADER:-300}" "4 8 16"
      fi
      ;;
    train_loader)  # carry .whl/data: the loader on the host's CPUs while the stage-3 step runs on the GPU
      wheels .whl/data /tmp/site_data "av, grain, ml_collections"
      gpu_info
      # at most 8 of the 16 cores (a training run's loader share), so the step's host side keeps its own
      loader_bench "${SUITE_T_DECODE:-100}" "${SUITE_T_LOADER:-240}" "4 8" > "$OUT/loader_bg.log" 2>&1 &
      loader_pid=$!
      bench train_step "${SUITE_T_TRAIN:-420}" $PY benchmarks/train_step.py --preset full \
        --batch 16 --stages stage3 --remat vision=full+idem=full,full --scan --attention cudnn --steps 6 \
        --out "$OUT/train_step.jsonl"
      wait $loader_pid
      cat "$OUT/loader_bg.log"
      ;;
    lp_start)
      mkdir -p "$LP_DIR"
      if [ $tiny = 1 ]; then
        export LP_TASKS=press_button LP_EPISODES=4 LP_STEPS=4 LP_BATCH=4 LP_EVAL_EPISODES=2
        export LP_DTYPE=float32 LP_GEN_BATCH=4 LP_TRAIN_FLAGS="--config.model.preset=tiny" LP_HOLDOUT=1
      fi
      # the proof runs from its own copy of the tree: the checkout it was started from may be
      # replaced while it runs
      rm -rf "$LP_DIR/src" && mkdir -p "$LP_DIR/src"
      tar cf - --exclude=./.git --exclude=./.whl --exclude=./.venv --exclude=./benchmarks/out . \
        | tar xf - -C "$LP_DIR/src"
      (cd "$LP_DIR/src" && LP_DIR=$LP_DIR PY=$PY PYTHONPATH=$LP_DIR/src:$PYTHONPATH \
        setsid nohup bash scripts/learning_proof.sh > "$LP_DIR/run.log" 2>&1 &)
      log "learning proof started from $LP_DIR/src (log $LP_DIR/run.log)"
      ;;
    lp_wait)  # returns at once on a machine where no proof runs (a fresh one, or the proof died)
      if [ ! -f "$LP_DIR/run.log" ]; then
        log "lp_wait: no learning proof on this machine ($LP_DIR/run.log missing)"
        continue
      fi
      t_end=$(( $(date +%s) + ${LP_WAIT_S:-540} ))
      while [ "$(date +%s)" -lt $t_end ] && ! grep -q "learning proof finished" "$LP_DIR/run.log" 2>/dev/null \
            && pgrep -f "[l]earning_proof.sh" > /dev/null; do
        sleep 10
      done
      log "lp_wait: $(tail -n 1 "$LP_DIR/run.log" 2>/dev/null)"
      cp "$LP_DIR/run.log" "$OUT/lp_run.log" 2>/dev/null
      (cd "$LP_DIR" && tar czf "$OUT/lp_logs.tar.gz" *.log *.eval */norm_stats.json 2>/dev/null)
      cat "$OUT/lp_run.log" 2>/dev/null | tail -n 40
      ;;
    rollout)
      if [ $tiny = 1 ]; then
        bench rollout 300 $PY benchmarks/rollout.py --preset tiny --image-size 56 --batch-sizes 2 \
          --chunks 2 --num-inference-steps 5 --out "$OUT/rollout.jsonl"
      else
        bench rollout "${SUITE_T_ROLLOUT:-300}" $PY benchmarks/rollout.py --batch-sizes ${SUITE_ROLLOUT_B:-64 16} \
          --attention auto --out "$OUT/rollout.jsonl"  # eval.py's default: towers cuDNN, expert XLA
      fi
      ;;
    *) echo "unknown phase $phase" >&2; exit 2 ;;
  esac
done
