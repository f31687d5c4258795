"""MJX task-suite benchmark: physics env-steps/s, rendered frames/s, expert success sweep.

    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python benchmarks/envs.py --batch-sizes 1 8 64
    python benchmarks/envs.py --batch-sizes 1 64 512 4096 --image-size 224 --sweep 256   # on a GPU

physics: jitted `vmap(step)` scanned over `--steps` env steps (4 MJX steps each) with random
actions.
render: jitted `lax.map(render, batch_size=--render-chunk)` of both cameras at `--image-size` (or,
with `--renderer warp`, one MJX Warp render of all B envs); frames/s counts camera images.
sweep: expert success over `--sweep` seeds for every task and variant in `--tasks` (0 disables).
Prints one markdown table row per measurement and the device.
As several processes (multi-host; `--distributed`, benchmarks/process_group.py): every process runs
the same command and times physics and rendering on its first local device, the sweep's
task/variants are dealt out to the processes; process 0 prints every process's rows once all are in.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import process_group

from evojax.xla_flags import use_cpu_mjx_flags

use_cpu_mjx_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from evojax import distributed, envs  # noqa: E402


def _time(fn, *args, reps=3):
    out = fn(*args)
    jax.block_until_ready(out)  # compile + warm-up
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / reps


def physics(env, b, steps):
    reset = jax.jit(jax.vmap(env.reset))

    @jax.jit
    def run(s, key):
        def body(s, k):
            a = jax.random.uniform(k, (b, 4), minval=-1, maxval=1)
            return jax.vmap(env.step)(s, a), None

        return jax.lax.scan(body, s, jax.random.split(key, steps))[0].data.qpos

    s = reset(jax.random.split(jax.random.PRNGKey(0), b))
    t0 = time.perf_counter()
    jax.block_until_ready(run(s, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    dt = _time(run, s, jax.random.PRNGKey(2), reps=2)
    return b * steps / dt, compile_s


def render(env, b, chunk, renderer="jax"):
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), b))
    if renderer == "warp":
        from evojax.envs.warp_render import warp_renderer

        fn = jax.jit(warp_renderer(env, b).render)  # Warp-side mjx.forward + BVH refit included
    else:
        fn = jax.jit(lambda d: jax.lax.map(env.render, d, batch_size=min(b, chunk)))
    dt = _time(fn, s.data)
    return b * len(env.cameras) / dt


def sweep(names, n, seed=123, echo=True):
    """(name, success rate, mean steps to success, seconds) per task/variant; `echo` prints each
    row as it is measured."""
    rows = []
    for name in names:
        env = envs.make(name, image_size=8)
        t0 = time.perf_counter()
        _, ok, first, _ = envs.rollout_expert(env, jax.random.PRNGKey(seed), n)
        ok, first = np.asarray(ok), np.asarray(first)
        rows.append(
            (
                name,
                ok.mean(),
                float(first[ok].mean()) if ok.any() else float("nan"),
                time.perf_counter() - t0,
            )
        )
        if echo:
            print(_sweep_line(rows[-1], n), flush=True)
    return rows


def _sweep_line(row, n) -> str:
    name, rate, steps, seconds = row
    return f"| {name} | {n} | {rate:.3f} | {steps:.0f} | {seconds:.0f} s |"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8, 64])
    p.add_argument("--task", default="place_orange_in_box", help="scene for physics/render timing")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--no-render", action="store_true")
    p.add_argument(
        "--render-chunk", type=int, default=64, help="envs ray-cast at once (memory bound)"
    )
    p.add_argument(
        "--renderer",
        choices=["jax", "warp"],
        default="jax",
        help="jax ray caster or MJX's Warp renderer (pip install warp-lang)",
    )
    p.add_argument(
        "--sweep", type=int, default=0, help="seeds per task/variant for the expert sweep"
    )
    p.add_argument(
        "--tasks", nargs="*", default=None, help="sweep names (default: every registry entry)"
    )
    process_group.add_distributed_arg(p)
    a = p.parse_args(argv)
    grouped = process_group.join(a)  # rows are printed as measured, or by process 0 once all are in
    primary = distributed.is_primary()
    show = print if primary else (lambda *_, **__: None)
    show(
        f"device: {jax.local_devices()[0].device_kind} ({jax.default_backend()}), "
        f"jax {jax.__version__}, {jax.process_count()} process(es)"
    )
    env = envs.make(a.task, image_size=a.image_size)
    show(
        f"\n{'| process ' if grouped else ''}| scene | B | env-steps/s | compile s | "
        f"frames/s ({a.image_size}², {len(env.cameras)} cams, {a.renderer}) |"
    )
    show(("|---" if grouped else "") + "|---|---|---|---|---|")
    timed = []
    for b in a.batch_sizes:
        sps, comp = physics(env, b, a.steps)
        fps = float("nan") if a.no_render else render(env, b, a.render_chunk, a.renderer)
        timed.append(dict(batch=b, steps_per_s=sps, compile_s=comp, frames_per_s=fps))
        if not grouped:
            print(f"| {a.task} | {b} | {sps:,.0f} | {comp:.1f} | {fps:,.1f} |", flush=True)
    if grouped:
        for r in process_group.gather_rows(timed):
            show(
                f"| {r['process']} | {a.task} | {r['batch']} | {r['steps_per_s']:,.0f} | "
                f"{r['compile_s']:.1f} | {r['frames_per_s']:,.1f} |"
            )
    if a.sweep:
        show(
            "\n| task/variant | seeds | expert success | mean steps | wall |\n|---|---|---|---|---|"
        )
        names = list(a.tasks or envs.registry())
        mine = names[jax.process_index() :: jax.process_count()]  # one process: all
        rows = sweep(mine, a.sweep, echo=not grouped)
        if grouped:
            gathered = {r[0]: r for per in distributed.allgather_json(rows) for r in per}
            for name in names:
                show(_sweep_line(gathered[name], a.sweep))
    distributed.sync("benchmark_results_written")


if __name__ == "__main__":
    main()
