"""Policy-in-the-loop rollout benchmark: episodes/s of eval.py's batched MJX rollout, and where its
time goes.

    python benchmarks/rollout.py                          # on the GPU: full bf16, B 16..256
    python benchmarks/rollout.py --preset tiny --image-size 56 --batch-sizes 2 4 --chunks 2 \\
        --num-inference-steps 5                           # anywhere, a minute or two

Random Evo-Depth weights (`--preset`, `--dtype`, `--attention`; filled on the host by
`evojax.testing.random_weights.random_variables`, no compiled init), one task (`--task`, 'task' or
'task/variant'), both cameras rendered at `--image-size` and resized on device to the model's input
inside the policy (as eval.py does), `--execute-steps` K actions of each chunk executed,
`--num-inference-steps` Euler steps per chunk.

rollout: `make_rollout` with `evojax_policy` (the function eval.py runs: reset, then per chunk
render + preprocess + sample_chunk + K masked env steps, all in one jitted scan), capped at
`--chunks` chunks (max_steps = chunks × K; the cost does not depend on when episodes end, finished
envs are masked, not skipped). episodes/s counts those capped episodes of chunks × K steps;
"ep/s @T" extrapolates the per-chunk time to full episodes of the task's max_steps T.
components, same shapes, each jitted and timed alone: policy = the rollout's policy (view padding,
prompt lookup, state normalisation, `sample_chunk` with its on-device resize/normalise) on B
rendered observations; render = `batched_observe` of B envs (all cameras, `--render-chunk` envs at
a time); physics = `execute_chunk`, K masked env steps of B envs. "(phys+rend)/policy" is the
issue's ratio (target ≤ 0.25 at B = 64 on the GPU); "other" = ms/chunk − the three (loop/fusion
overhead).
Times are medians of `--reps` device-synchronised calls after compile and one warm-up. Each batch
size runs in its own process so its peak device memory (`memory_stats()['peak_bytes_in_use']`, GPU
only) is its own; "temp GB" is the compiled rollout's XLA scratch (`memory_analysis()`, available
on CPU too). A batch size that fails (e.g. out of device memory) is reported and the others still
run; the exit status is then 1.
As several processes (multi-host; `--distributed`, benchmarks/process_group.py): every process
runs the same command and times the cases on its first local device, in its own process (no child
per batch size); process 0 prints one table per process and writes every process's rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import process_group
from isolated import append_jsonl, check_fits, emit_result, run_isolated

from evojax.xla_flags import use_cpu_mjx_flags

use_cpu_mjx_flags()
from evojax.policy_bundle import add_attention_arg  # noqa: E402

TARGET_B, TARGET_RATIO = 64, 0.25


def parse(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=["full", "tiny"], default="full")
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    add_attention_arg(p)  # as eval.py
    p.add_argument("--task", default="place_orange_in_box", help="'task' or 'task/variant'")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[16, 32, 64, 128, 256])
    p.add_argument(
        "--image-size", type=int, default=224, help="rendered size (resized to the model's input)"
    )
    p.add_argument("--execute-steps", type=int, default=8, help="K: actions executed per chunk")
    p.add_argument("--num-inference-steps", type=int, default=50)
    p.add_argument("--chunks", type=int, default=4, help="policy calls per timed rollout")
    p.add_argument("--reps", type=int, default=3, help="timed calls per measurement (median)")
    p.add_argument(
        "--render-chunk", type=int, default=64, help="envs ray-cast at once (as eval.py)"
    )
    p.add_argument(
        "--seq-len", type=int, default=None, help="prompt length (default 1024 full, 64 tiny)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="append one JSON line per batch size here")
    # internal: the one case to run
    p.add_argument("--batch", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    process_group.add_distributed_arg(p)
    return p.parse_args(argv)


def _config(args):
    """The preset in `--dtype`; the expert widened where the MJX suite needs it (state/action dim
    >= 4, horizon >= K: only the tiny preset is affected). `--attention` is set by policy_bundle."""
    import jax.numpy as jnp

    from evojax.models import evo_depth as ed

    dtype = jnp.dtype(args.dtype)
    preset = ed.EvoDepthConfig.full if args.preset == "full" else ed.EvoDepthConfig.tiny
    cfg = preset(dtype=dtype, param_dtype=dtype, num_inference_steps=args.num_inference_steps)
    e = cfg.expert
    return dataclasses.replace(
        cfg,
        expert=dataclasses.replace(
            e,
            state_dim=max(e.state_dim, 4),
            per_action_dim=max(e.per_action_dim, 4),
            horizon=max(e.horizon, args.execute_steps),
        ),
    )


def _compile(fn, *args):
    t0 = time.perf_counter()
    c = fn.lower(*args).compile()
    return c, time.perf_counter() - t0


def _time(fn, *args, reps=3):
    """Median seconds of `reps` synchronised calls after one warm-up call."""
    import jax
    import numpy as np

    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def run_case(args) -> dict:
    import jax
    import numpy as np

    from evojax import envs
    from evojax.checkpoint import Checkpoint
    from evojax.evaluation.mjx_rollout import (
        Episodes,
        batched_observe,
        evojax_policy,
        execute_chunk,
        make_rollout,
    )
    from evojax.models import evo_depth as ed
    from evojax.policy_bundle import policy_bundle
    from evojax.testing.random_weights import random_variables

    b, k = args.batch, args.execute_steps
    max_steps = args.chunks * k
    t_start = time.perf_counter()

    def log(msg):
        print(f"[B={b} {time.perf_counter() - t_start:6.1f}s] {msg}", file=sys.stderr, flush=True)

    cfg = _config(args)
    views = cfg.backbone.max_views
    seq = args.seq_len or (1024 if args.preset == "full" else 64)
    env = envs.make(args.task, image_size=args.image_size)
    t0 = time.perf_counter()
    # N(0, 0.02), norm scales 1 + N
    variables = random_variables(cfg, seed=args.seed, on_device=True)
    jax.block_until_ready(variables)
    init_s = time.perf_counter() - t0
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(variables["params"]))
    log(f"{n_params:,} random params on {jax.local_devices()[0].device_kind} in {init_s:.1f}s")
    # the policy as eval.py builds it from a checkpoint (here: random weights, no norm stats)
    bundle = policy_bundle(Checkpoint(cfg, variables), attention=args.attention, seq_len=seq)
    cfg = bundle.config
    model = ed.EvoDepth(cfg)
    policy, init = evojax_policy(
        model,
        env,
        prompt_builder=bundle.prompt_builder,
        norm_stats=None,
        num_views=views,
        num_steps=args.num_inference_steps,
    )

    # the complete rollout, exactly as eval.py builds it
    rollout = make_rollout(
        env,
        policy,
        init,
        num_envs=b,
        execute_steps=k,
        max_steps=max_steps,
        render_chunk=args.render_chunk,
    )
    key = jax.random.key(args.seed + 1)
    roll_c, compile_s = _compile(rollout, key, variables)
    log(f"rollout compiled in {compile_s:.1f}s")
    temp_gb = check_fits(
        roll_c, "the rollout", "XLA attention materializes the score matrices: --attention cudnn"
    )
    log(f"rollout XLA temp {temp_gb:.1f} GB")
    t_roll = _time(roll_c, key, variables, reps=args.reps)
    log(f"rollout {t_roll:.3f}s for {args.chunks} chunks")

    # its three parts alone, same shapes
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(args.seed + 2), b))
    observe_c, render_compile_s = _compile(
        jax.jit(batched_observe(env, b, args.render_chunk)), states
    )
    obs = observe_c(states)
    t_render = _time(observe_c, states, reps=args.reps)
    log(f"render {t_render * 1e3:.1f} ms (compiled in {render_compile_s:.1f}s)")

    pol = jax.jit(lambda v, o, s, r: policy(v, o, s, init(b), r)[0])
    pol_c, pol_compile_s = _compile(pol, variables, obs, states, key)
    actions = pol_c(variables, obs, states, key)
    t_policy = _time(pol_c, variables, obs, states, key, reps=args.reps)
    log(f"policy {t_policy * 1e3:.1f} ms (compiled in {pol_compile_s:.1f}s)")

    execute = jax.jit(execute_chunk(env, max_steps))
    episodes = Episodes.begin(env, states, max_steps)
    acts = jax.random.uniform(
        jax.random.key(args.seed + 3), (b, k, actions.shape[-1]), minval=-1.0, maxval=1.0
    )
    exec_c, physics_compile_s = _compile(execute, states, episodes, acts)
    t_physics = _time(exec_c, states, episodes, acts, reps=args.reps)
    log(f"physics {t_physics * 1e3:.1f} ms (compiled in {physics_compile_s:.1f}s)")

    stats = jax.local_devices()[0].memory_stats() or {}
    per_chunk = t_roll / args.chunks
    full_chunks = -(-env.max_steps // k)
    return dict(
        preset=args.preset,
        dtype=args.dtype,
        attention=cfg.idem.attention_impl or "xla",
        expert_attention=cfg.expert.attention_impl or "xla",
        task=args.task,
        batch=b,
        image_size=args.image_size,
        model_image_size=cfg.backbone.vision.image_size,
        cameras=len(env.cameras),
        views=views,
        seq_len=seq,
        execute_steps=k,
        num_inference_steps=args.num_inference_steps,
        chunks=args.chunks,
        horizon=cfg.expert.horizon,
        params=n_params,
        rollout_s=t_roll,
        episodes_per_s=b / t_roll,
        env_steps_per_s=b * max_steps / t_roll,
        task_max_steps=env.max_steps,
        episodes_per_s_full=b / (per_chunk * full_chunks),
        chunk_ms=per_chunk * 1e3,
        policy_ms=t_policy * 1e3,
        render_ms=t_render * 1e3,
        physics_ms=t_physics * 1e3,
        other_ms=(per_chunk - t_policy - t_render - t_physics) * 1e3,
        sim_over_policy=(t_render + t_physics) / t_policy,
        peak_gb=stats.get("peak_bytes_in_use", float("nan")) / 1e9,
        rollout_temp_gb=temp_gb,
        compile_s=compile_s,
        policy_compile_s=pol_compile_s,
        render_compile_s=render_compile_s,
        physics_compile_s=physics_compile_s,
        init_s=init_s,
        device=jax.local_devices()[0].device_kind,
        backend=jax.default_backend(),
        jax=jax.__version__,
    )


def _child_argv(args, b):
    out = ["--single", "--batch", str(b)]
    for name in (
        "preset",
        "dtype",
        "attention",
        "task",
        "image_size",
        "execute_steps",
        "num_inference_steps",
        "chunks",
        "reps",
        "render_chunk",
        "seq_len",
        "seed",
        "distributed",
    ):
        v = getattr(args, name)
        if v is not None:
            out += ["--" + name.replace("_", "-"), str(v)]
    return out


def _table(rows) -> str:
    r0 = rows[0]
    head = (
        f"{r0['device']} ({r0['backend']}, jax {r0['jax']}), preset {r0['preset']} {r0['dtype']} "
        f"({r0['params'] / 1e6:.1f} M params), attention {r0['attention']}, {r0['task']}, "
        f"{r0['cameras']} cams at {r0['image_size']}² -> {r0['views']} views at "
        f"{r0['model_image_size']}², "
        f"seq {r0['seq_len']}, K = {r0['execute_steps']}, {r0['num_inference_steps']} Euler steps, "
        f"{r0['chunks']} chunks per rollout"
    )
    lines = [
        head,
        "",
        f"| B | episodes/s | env-steps/s | ep/s @{r0['task_max_steps']} | ms/chunk | policy ms | "
        "render ms | physics ms | other ms | (phys+rend)/policy | peak GB | temp GB | compile s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['batch']} | {r['episodes_per_s']:,.2f} | {r['env_steps_per_s']:,.0f} | "
            f"{r['episodes_per_s_full']:,.3f} | {r['chunk_ms']:,.1f} | {r['policy_ms']:,.1f} | "
            f"{r['render_ms']:,.1f} | {r['physics_ms']:,.1f} | {r['other_ms']:,.1f} | "
            f"{r['sim_over_policy']:.3f} | {r['peak_gb']:.2f} | {r['rollout_temp_gb']:.3f} | "
            f"{r['compile_s']:.1f} |"
        )
    at = [r for r in rows if r["batch"] == TARGET_B]
    if at:
        ok = at[0]["sim_over_policy"] <= TARGET_RATIO
        lines += [
            "",
            f"B = {TARGET_B}: (physics + render) / policy = {at[0]['sim_over_policy']:.3f} "
            f"({'meets' if ok else 'misses'} the ≤ {TARGET_RATIO} target; it is set for the GPU)",
        ]
    return "\n".join(lines)


def _report(rows) -> None:
    """One table per process (the rows' `process`; a single process: no heading)."""
    groups = process_group.by_process(rows)
    for i, rows_i in groups:
        print((f"\nprocess {i}:" if len(groups) > 1 else "") + "\n" + _table(rows_i))


def main(argv=None):
    args = parse(argv)
    if args.single:
        process_group.join(args)
        emit_result(lambda: run_case(args))
        return
    if process_group.forms_group(args):
        process_group.run_in_group(
            args,
            args.batch_sizes,
            lambda b: run_case(argparse.Namespace(**dict(vars(args), batch=b))),
            _report,
            per_process=True,
        )
        return
    rows, failed = [], []
    for b in args.batch_sizes:
        t0 = time.perf_counter()
        row, code, err = run_isolated(
            [sys.executable, os.path.abspath(__file__)] + _child_argv(args, b)
        )
        if row is None:  # e.g. out of device memory at large B: record it, go on
            failed.append(dict(batch=b, returncode=code, error=err))
            print(f"B = {b} failed (exit {code}): {err}", file=sys.stderr, flush=True)
            append_jsonl(args.out, failed[-1])
            continue
        rows.append(row)
        r = rows[-1]
        print(
            f"B = {b}: {r['episodes_per_s']:.2f} episodes/s, {r['chunk_ms']:.1f} ms/chunk, "
            f"policy {r['policy_ms']:.1f} / render {r['render_ms']:.1f} / "
            f"physics {r['physics_ms']:.1f} ms "
            f"({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
        append_jsonl(args.out, r)
    if rows:
        print("\n" + _table(rows))
    for r in failed:
        print(f"B = {r['batch']}: failed (exit {r['returncode']}): {r['error']}")
    if failed:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
