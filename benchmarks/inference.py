"""Inference benchmark: latency per action chunk and peak device memory of the full Evo-Depth
sampler.

Random weights, random uint8 images at 448², a 1024-token prompt laid out as the reference's
(text ids stand in for a real instruction), N Euler steps.
Each (batch, views) case runs in its own process so its peak memory is its own. Times are medians
of `--iters` device-synchronized calls after warm-up; a breakdown times the prefix (backbone + IDEM
+ SEM) and the sampler (context K/V + N steps) alone.

  python benchmarks/inference.py --preset full --dtype bfloat16            # on the GPU
  python benchmarks/inference.py --preset tiny --dtype float32 --iters 5   # anywhere

As several processes (multi-host; `--distributed`, benchmarks/process_group.py): every process runs
the same command and times the cases on its first local device, in its own process (no child per
case, so no `g` cases: their XLA flags must be set before JAX starts); process 0 prints every
process's rows (a `process` column) and writes them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
import time

import numpy as np
import process_group
from isolated import append_jsonl, emit_result, run_isolated

from evojax.policy_bundle import add_attention_arg

GRAPH_FLAGS = (
    "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
)


def _build(args):
    import jax
    import jax.numpy as jnp

    from evojax.models import evo_depth as ed
    from evojax.models.layers import resolve_attention_pair
    from evojax.testing.random_weights import random_variables

    dtype = jnp.dtype(args.dtype)
    preset = ed.EvoDepthConfig.full if args.preset == "full" else ed.EvoDepthConfig.tiny
    cfg = preset(
        dtype=dtype, param_dtype=dtype, num_inference_steps=args.steps, sampler_unroll=args.unroll
    )
    impl, expert_impl = resolve_attention_pair(args.attention, dtype)
    cfg = cfg.with_attention(impl, expert_impl=None if args.expert_xla else expert_impl)
    if args.expert_pad:
        cfg = dataclasses.replace(
            cfg, expert=dataclasses.replace(cfg.expert, context_pad_to=args.expert_pad)
        )
    model, bb = ed.EvoDepth(cfg), cfg.backbone
    b, v = args.batch, args.views
    seq = 1024 if args.preset == "full" else None
    # no compile of the init's forward
    variables = random_variables(cfg, seed=0, views=v, seq_len=seq, on_device=True)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(variables["params"]))

    rng = np.random.default_rng(0)
    size = bb.vision.image_size
    images = rng.integers(0, 256, (b, v, size, size, 3), dtype=np.uint8)
    tpi = bb.vision.tokens_per_image
    length = seq or (v * (tpi + 8) + 24)
    ids = np.full((b, length), 151643, np.int32)
    attn = np.zeros((b, length), bool)
    for i in range(b):  # "Image-k: <img> ctx×tpi </img>\n" per view, then an instruction
        row = []
        for _ in range(v):
            row += [1906, 12, 16, 25, 220] + [151665] + [bb.img_context_id] * tpi + [151666, 198]
        row += list(rng.integers(100, 5000, 12))
        ids[i, : len(row)] = row
        attn[i, : len(row)] = True
    e = cfg.expert
    obs = dict(
        images=jnp.asarray(images),
        image_mask=jnp.asarray(np.ones((b, v), bool)),
        input_ids=jnp.asarray(ids),
        attention_mask=jnp.asarray(attn),
        state=jnp.asarray(rng.uniform(-1, 1, (b, e.state_dim)).astype(np.float32)),
        action_mask=jnp.asarray(np.ones((b, e.per_action_dim), bool)),
    )
    return cfg, model, variables, obs, n_params


def _time(fn, iters, warmup=3):
    import jax

    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.percentile(ts, 90))


def _prefix_parts(cfg, variables, obs, iters) -> dict:
    """Medians (s) of the prefix's big pieces alone: the InternViT tower (preprocessing included)
    and IDEM (preprocessing to 504 included); the language model + SEM is the prefix minus these."""
    import jax

    from evojax.models.idem import IDEM
    from evojax.models.intern_vit import VisionTower
    from evojax.models.preprocess import preprocess_da3, preprocess_internvl

    vis, p = cfg.backbone.vision, variables["params"]
    images = obs["images"]
    b, v = images.shape[:2]
    tower = jax.jit(
        lambda w, x: VisionTower(vis).apply(
            {"params": w},
            preprocess_internvl(x, size=vis.image_size, dtype=vis.dtype).reshape(
                (b * v, vis.image_size, vis.image_size, 3)
            ),
        )
    )
    out = {"vision": _time(lambda: tower(p["vlm"]["vision"], images), iters)[0]}
    if cfg.use_depth:
        idem_cfg = cfg.idem
        depth = jax.jit(
            lambda w, x: IDEM(idem_cfg).apply(
                {"params": w},
                preprocess_da3(
                    x,
                    process_res=idem_cfg.image_size,
                    patch_size=idem_cfg.patch_size,
                    dtype=idem_cfg.dtype,
                ),
            )
        )
        out["idem"] = _time(lambda: depth(p["idem"], images), iters)[0]
    return out


def run_case(args) -> dict:
    import jax

    from evojax.models import evo_depth as ed
    from evojax.models import flow_matching

    t_start = time.perf_counter()
    log = lambda msg: print(
        f"[{args.batch}x{args.views} {time.perf_counter() - t_start:6.1f}s] {msg}",
        file=sys.stderr,
        flush=True,
    )
    cfg, model, variables, obs, n_params = _build(args)
    log(f"built {n_params:,} params")
    key = jax.random.key(1)
    t0 = time.perf_counter()
    sample = jax.jit(lambda v, o, k: ed.sample_chunk(model, v, o, k))
    jax.block_until_ready(sample(variables, obs, key))
    compile_s = time.perf_counter() - t0
    log(f"sampler compiled in {compile_s:.1f}s")
    med, p90 = _time(lambda: sample(variables, obs, key), args.iters)

    prefix = jax.jit(
        lambda v, o: model.apply(
            v,
            o["images"],
            o["image_mask"],
            o["input_ids"],
            o["attention_mask"],
            method=ed.EvoDepth.prefix,
        )
    )
    log(f"end to end {med * 1e3:.2f} ms")
    ctx, _ = prefix(variables, obs)
    pre_med, _ = _time(lambda: prefix(variables, obs), args.iters)
    log(f"prefix {pre_med * 1e3:.2f} ms")
    policy_head = ed.PolicyHead(model)
    head = jax.jit(
        lambda v, c, s, m, k: flow_matching.sample_actions(
            policy_head, v, c, s, m, k, num_steps=cfg.num_inference_steps, unroll=cfg.sampler_unroll
        )
    )
    head_med, _ = _time(
        lambda: head(variables, ctx, obs["state"], obs["action_mask"], key), args.iters
    )
    if (
        args.trace
    ):  # a profiler trace of 3 chunks; benchmarks/trace_summary.py sums its GPU kernel time by op
        with jax.profiler.trace(args.trace, create_perfetto_trace=True):
            for _ in range(3):
                jax.block_until_ready(sample(variables, obs, key))
        log(f"trace of 3 chunks in {args.trace}")
    parts = _prefix_parts(cfg, variables, obs, args.iters)
    log("parts " + ", ".join(f"{k} {x * 1e3:.2f} ms" for k, x in parts.items()))
    stats = jax.local_devices()[0].memory_stats() or {}
    return dict(
        preset=args.preset,
        dtype=args.dtype,
        attention=cfg.idem.attention_impl or "xla",
        expert_attention=cfg.expert.attention_impl or "xla",
        unroll=args.unroll,
        batch=args.batch,
        views=args.views,
        steps=cfg.num_inference_steps,
        params=n_params,
        median_ms=med * 1e3,
        p90_ms=p90 * 1e3,
        chunks_per_s=args.batch / med,
        prefix_ms=pre_med * 1e3,
        sampler_ms=head_med * 1e3,
        **{f"{k}_ms": x * 1e3 for k, x in parts.items()},
        compile_s=compile_s,
        peak_gb=stats.get("peak_bytes_in_use", float("nan")) / 1e9,
        device=jax.local_devices()[0].device_kind,
        backend=jax.default_backend(),
        jax=jax.__version__,
    )


def main():
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=["full", "tiny"], default="full")
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    add_attention_arg(p)  # as eval.py
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--unroll", type=int, default=1, help="Euler loop unroll factor (steps = fully)")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument(
        "--cases",
        default="1x2,1x3,16x3",
        help="comma-separated BATCHxVIEWS, optionally uUNROLL (1x3u50: Euler loop fully unrolled) "
        "g (XLA command buffers around while loops too: " + GRAPH_FLAGS + ") and e (the "
        "action expert on XLA attention whatever --attention says) and p (the expert's "
        "context K/V and action tokens padded once to a multiple of 8 whatever its attention)",
    )
    p.add_argument(
        "--expert-xla", action="store_true", help="the action expert on XLA attention (internal)"
    )
    p.add_argument(
        "--expert-pad",
        type=int,
        default=0,
        help="the expert's context_pad_to (internal; 0: its default)",
    )
    p.add_argument(
        "--trace", default=None, help="DIR: a profiler trace of 3 chunks of each case (DIR/CASE)"
    )
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--views", type=int, default=3)
    p.add_argument("--single", action="store_true", help="run one case in this process (internal)")
    p.add_argument("--out", default=None, help="append JSON lines here")
    process_group.add_distributed_arg(p)
    args = p.parse_args()
    if args.single:
        process_group.join(args)
        emit_result(lambda: run_case(args))
        return
    cases = []
    for case in args.cases.split(","):
        m = re.fullmatch(r"(\d+)x(\d+)(?:u(\d+))?(g)?(e)?(p)?", case.strip())
        if m is None:
            raise SystemExit(f"--cases: {case!r} is not BATCHxVIEWS[uUNROLL][g][e][p]")
        cases.append((case.strip(), m.groups()))
    if process_group.forms_group(args):
        graphs = [c for c, groups in cases if groups[3]]
        if graphs:
            raise SystemExit(
                f"--cases {','.join(graphs)}: 'g' cases set XLA flags for a child process, and a "
                "process group runs its cases in the launched process; set XLA_FLAGS yourself"
            )

        def in_process(case):
            import jax

            name, (b, v, unroll, _, expert_xla, expert_pad) = case
            trace = args.trace and os.path.join(args.trace, name, f"process{jax.process_index()}")
            row = run_case(
                argparse.Namespace(
                    **dict(
                        vars(args),
                        batch=int(b),
                        views=int(v),
                        unroll=int(unroll or args.unroll),
                        expert_xla=bool(expert_xla),
                        expert_pad=8 if expert_pad else 0,
                        trace=trace or None,
                    )
                )
            )
            return dict(row, case=name)

        process_group.run_in_group(
            args, cases, in_process, lambda rows: _print_table(args, rows), per_process=True
        )
        return
    rows = []
    for case, (b, v, unroll, graphs, expert_xla, expert_pad) in cases:
        cmd = [
            sys.executable,
            __file__,
            "--single",
            "--preset",
            args.preset,
            "--dtype",
            args.dtype,
            "--attention",
            args.attention,
            "--steps",
            str(args.steps),
            "--unroll",
            unroll or str(args.unroll),
            "--iters",
            str(args.iters),
            "--batch",
            b,
            "--views",
            v,
            "--distributed",
            args.distributed,
        ]
        cmd += (["--expert-xla"] if expert_xla else []) + (
            ["--expert-pad", "8"] if expert_pad else []
        )
        if args.trace:
            cmd += ["--trace", os.path.join(args.trace, case)]
        env = None
        if graphs:  # XLA command buffers (CUDA graphs) also around while loops and conditionals
            env = dict(
                os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + GRAPH_FLAGS).strip()
            )
        row, code, err = run_isolated(cmd, env=env)
        if row is None:
            print(f"case {case} failed (exit {code}): {err}", file=sys.stderr)
            continue
        row["case"] = case
        rows.append(row)
        append_jsonl(args.out, row)
    if not rows:
        raise SystemExit("every case failed")
    _print_table(args, rows)


def _print_table(args, rows: list[dict]) -> None:
    several = any(r.get("process", 0) for r in rows)
    print(
        f"\n{rows[0]['device']} ({rows[0]['backend']}, jax {rows[0]['jax']}), "
        f"preset {args.preset}, {args.dtype}, attention {rows[0]['attention']}, {args.steps} steps"
    )
    print(
        ("| process " if several else "")
        + "| case | batch×views | unroll | median ms | p90 ms | chunks/s | prefix ms | "
        "(vision / IDEM) | sampler ms | peak GB | compile s |"
    )
    print(("|---" if several else "") + "|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            (f"| {r['process']} " if several else "")
            + f"| {r['case']} | {r['batch']}×{r['views']} | {r['unroll']} | "
            f"{r['median_ms']:.2f} | {r['p90_ms']:.2f} | {r['chunks_per_s']:.1f} | "
            f"{r['prefix_ms']:.2f} | {r['vision_ms']:.2f} / "
            f"{r.get('idem_ms', float('nan')):.2f} | {r['sampler_ms']:.2f} | "
            f"{r['peak_gb']:.2f} | {r['compile_s']:.1f} |"
        )


if __name__ == "__main__":
    main()
