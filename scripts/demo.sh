#!/usr/bin/env bash
# The embedded end-to-end demo (README's `make demo`): scripted-expert demonstrations in MJX ->
# train.py stage 1 -> 2 -> 3 on the tiny preset -> eval.py. Every step is the real code path with
# flags scaled down to finish in minutes on 2 CPU cores. Output under ${DEMO_DIR:-demo_out}/.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${DEMO_DIR:-demo_out}
TASKS=${DEMO_TASKS:-"place_orange_in_box press_button"}
STEPS=${DEMO_STEPS:-30}
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_use_fusion_emitters=false"
rm -rf "$OUT"; mkdir -p "$OUT"
t0=$(date +%s)

echo "== 1/4 demonstrations: scripted experts in MJX -> LeRobot v3.0 ($TASKS)"
$PY -m evojax.envs.generate --tasks $TASKS --episodes 8 --batch 8 --image-size 56 --out "$OUT/data"

common=(--config.model.preset=tiny --config.model.dtype=float32 --config.batch_size=8
        --config.num_steps="$STEPS" --config.warmup_steps=5 --config.lr=1e-3 --config.log_every=10
        --config.data.source=lerobot --config.data.config_path="$OUT/data/dataset.yaml"
        --config.data.seq_len=64 --config.data.num_workers=0 --config.ckpt_every=1000)
echo "== 2/4 train.py stage 1 (SEM + action expert)"
$PY train.py --config=stage1 "${common[@]}" --config.workdir="$OUT/stage1"
echo "== 3/4 train.py stage 2 (+ IDEM) and stage 3 (everything), each from the previous stage"
$PY train.py --config=stage2 "${common[@]}" --config.workdir="$OUT/stage2" --config.init_from="$OUT/stage1"
$PY train.py --config=stage3 "${common[@]}" --config.workdir="$OUT/stage3" --config.init_from="$OUT/stage2"

echo "== 4/4 eval.py: batched MJX rollouts with the policy in the loop"
$PY eval.py --checkpoint "$OUT/stage3/final" --tasks $TASKS --episodes-per-task 4 --num-envs 4 \
  --execute-steps 10 --num-inference-steps 10 --max-steps 150 --image-size 56 --out "$OUT/eval"

echo
echo "demo finished in $(( $(date +%s) - t0 )) s"
echo "  data:        $OUT/data (dataset.yaml + LeRobot v3.0 datasets)"
echo "  checkpoints: $OUT/stage{1,2,3}/final   TensorBoard: $OUT/stage*/tb"
echo "  results:     $OUT/eval/results.json, $OUT/eval/success.png, GIFs in $OUT/eval/"
echo "(a few CPU steps of a tiny model do not learn the tasks; see benchmarks/RESULTS.md for real runs)"
