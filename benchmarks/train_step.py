"""Train-step benchmark: samples/s, MFU and peak device memory of stage 1 / 2 / 3 steps.

Runs the real `Trainer` (sharded jitted step, synthetic data, no checkpoints) for each stage at the
given preset and batch; FLOPs per step come from XLA's cost analysis of the compiled step, MFU is
FLOPs / step time / (peak TFLOP/s × devices), where FLOPs are the model's (the step lowered without
rematerialization, so recomputed forwards do not inflate MFU; the compiled step's own count is
reported as "HLO TFLOP").

  python benchmarks/train_step.py --preset full --batch 16 --stages stage1,stage3   # on the GPU
  python benchmarks/train_step.py --preset tiny --batch 4 --steps 3                 # anywhere
  ... --trace DIR; python benchmarks/trace_summary.py DIR --chunks 2   # where a step's time goes

As several processes (multi-host; `--distributed`, benchmarks/process_group.py): every process runs
the same command, `--batch` is the global batch over every process's devices, each case is one
global step timed on all processes in this process (no child per case), and process 0 prints and
writes the rows.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time

import process_group
from isolated import append_jsonl, check_fits, emit_result, run_isolated, xla_temp_gb

from evojax import distributed


def run_stage(args) -> dict:
    import jax
    import numpy as np

    from configs.common import base_config
    from evojax.training.trainer import Trainer

    c = base_config(args.stage, num_steps=args.steps + args.warmup)
    c.model.preset = args.preset
    c.model.dtype = args.dtype
    c.model.remat = args.remat
    c.model.scan_layers = args.scan
    c.model.attention_impl = "" if args.attention == "xla" else args.attention
    c.batch_size = args.batch
    c.mesh_shape = args.mesh
    c.init_from = args.init_from or ""
    c.data.seq_len = 1024 if args.preset == "full" else 64
    c.progress = False
    c.workdir = tempfile.mkdtemp()
    c.ckpt_every = 10**9
    t_start = time.perf_counter()
    log = lambda msg: print(
        f"[{args.stage} {time.perf_counter() - t_start:6.1f}s] {msg}", file=sys.stderr, flush=True
    )
    tr = Trainer(c)
    log("state initialised")
    batches = [tr._device_batch(tr.source.batch(i)) for i in range(2)]
    t0 = time.perf_counter()
    step = tr.step_fn.lower(
        tr.state, batches[0]
    ).compile()  # compiled once; its cost analysis gives the FLOPs
    compile_s = time.perf_counter() - t0
    distributed.sync("benchmark_step_compiled")  # the first step's collectives must not wait
    cost = step.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float((cost or {}).get("flops", float("nan")))
    # no recompute, attention counted (cuDNN calls count none in `flops`)
    model_flops = tr.model_flops_per_step()
    log(f"step compiled in {compile_s:.1f}s, {flops / 1e12:.2f} TFLOP")
    if args.compile_only:
        temp_gb = xla_temp_gb(step)
    else:
        temp_gb = check_fits(step, "the step", "try --remat full")
    log(f"step XLA temp {temp_gb:.1f} GB")
    count = lambda t: sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(t))
    common = dict(
        stage=args.stage,
        preset=args.preset,
        dtype=args.dtype,
        batch=args.batch,
        remat=args.remat,
        scan=args.scan,
        attention=args.attention,
        mesh=list(tr.mesh.devices.shape),
        tflops_per_step=model_flops / 1e12,
        hlo_tflops_per_step=flops / 1e12,
        temp_gb=temp_gb,
        trainable=count(tr.state.trainable),
        frozen=count(tr.state.frozen),
        compile_s=compile_s,
        device=jax.devices()[0].device_kind,
        processes=jax.process_count(),
        jax=jax.__version__,
    )
    if args.compile_only:
        return common
    state, m = step(tr.state, batches[0])
    jax.block_until_ready(m)
    for i in range(args.warmup):
        state, m = step(state, batches[i % 2])
    jax.block_until_ready(m)
    times = []
    for i in range(args.steps):
        t0 = time.perf_counter()
        state, m = step(state, batches[i % 2])
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    dt = float(np.median(times))
    if (
        args.trace
    ):  # two steps; benchmarks/trace_summary.py DIR --chunks 2 sums their GPU kernel time by op
        trace_dir = f"{args.trace}/{args.stage}_{args.remat.replace('=', '-').replace('+', '_')}"
        if jax.process_count() > 1:
            trace_dir += f"/process{jax.process_index()}"
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            for i in range(2):
                state, m = step(state, batches[i % 2])
            jax.block_until_ready(m)
        log(f"trace of 2 steps in {trace_dir}")
    n_dev = jax.device_count()
    stats = jax.local_devices()[0].memory_stats() or {}
    return dict(
        common,
        devices=n_dev,
        step_ms=dt * 1e3,
        samples_per_s=args.batch / dt,
        mfu=model_flops / dt / (args.peak_tflops * 1e12 * n_dev),
        loss=float(m["loss"]),
        peak_gb=stats.get("peak_bytes_in_use", float("nan")) / 1e9,
    )


def _mesh_shape(text: str) -> tuple[int, int, int]:
    try:
        shape = tuple(int(x) for x in text.split(","))
    except ValueError:
        shape = ()
    if len(shape) != 3:
        raise argparse.ArgumentTypeError(f"expected DATA,FSDP,TENSOR (3 ints), got {text!r}")
    return shape


def _child_argv(argv: list[str]) -> list[str]:
    """argv minus the parent-only `--stages X` / `--remat X` (either form)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in ("--stages", "--remat"):
            skip = True
        elif not a.startswith(("--stages=", "--remat=")):
            out.append(a)
    return out


def main():
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=["full", "tiny"], default="full")
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--stages", default="stage1,stage3")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument(
        "--remat",
        default="full",
        help="comma-separated, each none | full | dots or a per-tower spec "
        "such as vision=full+idem=full (evojax.training.model_config.remat_policies)",
    )
    p.add_argument("--scan", action="store_true")
    p.add_argument(
        "--mesh",
        type=_mesh_shape,
        default=(-1, 1, 1),
        help="DATA,FSDP,TENSOR device counts (one may be -1: the remaining devices), as "
        "--config.mesh_shape",
    )
    p.add_argument(
        "--init-from",
        default=None,
        help="an evojax params dir to start from (as --config.init_from) instead of a random init",
    )
    p.add_argument("--attention", choices=["xla", "cudnn"], default="xla")
    p.add_argument(
        "--compile-only",
        action="store_true",
        help="compile each step and report FLOPs and XLA temp memory only (runs on CPU too)",
    )
    p.add_argument("--peak-tflops", type=float, default=989.0)
    p.add_argument(
        "--trace", default=None, help="DIR: a profiler trace of 2 steps per case (DIR/STAGE_REMAT)"
    )
    p.add_argument("--stage", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None)
    process_group.add_distributed_arg(p)
    args = p.parse_args()
    remats = args.remat.split(",")
    from evojax.training.model_config import remat_policies  # no device is touched by the import

    for r in remats:
        try:
            remat_policies(r)
        except ValueError as e:
            p.error(f"--remat: {e}")
    if args.stage:
        process_group.join(args)
        emit_result(lambda: run_stage(args))
        return
    if process_group.forms_group(args):
        cases = [(stage, remat) for stage in args.stages.split(",") for remat in remats]
        process_group.run_in_group(
            args,
            cases,
            lambda case: run_stage(
                argparse.Namespace(**dict(vars(args), stage=case[0], remat=case[1]))
            ),
            lambda rows: _print_table(args, rows),
            per_process=False,
        )
        return
    rows, failed = [], 0
    for stage in args.stages.split(","):
        for remat in remats:
            cmd = [sys.executable, __file__, "--stage", stage, "--remat", remat] + _child_argv(
                sys.argv[1:]
            )
            row, code, err = run_isolated(cmd)
            if row is None:  # e.g. out of device memory: report it, run the other cases
                failed += 1
                row = dict(stage=stage, remat=remat, error=f"exit {code}: {err}")
                print(f"{stage} remat {remat} failed (exit {code}): {err}", file=sys.stderr)
            rows.append(row)
            append_jsonl(args.out, row)
    _print_table(args, rows)
    if failed:
        raise SystemExit(1)


def _print_table(args, rows: list[dict]) -> None:
    ok = [r for r in rows if "error" not in r]
    if ok:
        r0 = ok[0]
        print(
            f"\n{r0['device']} (jax {r0['jax']}), preset {args.preset}, {args.dtype}, "
            f"batch {args.batch}, scan {args.scan}, attention {args.attention}, "
            f"{r0.get('processes', 1)} process(es)"
        )
    print(
        "| stage | remat | trainable | frozen | step ms | samples/s | TFLOP/step | HLO TFLOP | "
        "MFU | peak GB | XLA temp GB | compile s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['stage']} | {r['remat']} | failed: {r['error'][:120]} |")
            continue
        run = "step_ms" in r
        print(
            f"| {r['stage']} | {r['remat']} | {r['trainable']:,} | {r['frozen']:,} | "
            f"{r['step_ms']:.1f} | {r['samples_per_s']:.1f} | "
            if run
            else f"| {r['stage']} | {r['remat']} | {r['trainable']:,} | {r['frozen']:,} | – | – | ",
            end="",
        )
        print(
            f"{r['tflops_per_step']:.2f} | {r['hlo_tflops_per_step']:.2f} | "
            + (f"{100 * r['mfu']:.1f}% | {r['peak_gb']:.1f} | " if run else "– | – | ")
            + f"{r['temp_gb']:.1f} | {r['compile_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
