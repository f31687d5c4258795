"""Batched rollout evaluation:
`python eval.py --checkpoint DIR --suite=mjx [--tasks ...] [--variants ...]`.

Environments run batched on device; every `--execute-steps` steps the policy samples an action
chunk for all envs at once; physics, rendering, preprocessing, policy and action post-processing
run inside one jitted scan per (task, variant). Prints per-task/variant success with a 95% Wilson
interval, mean episode length and episodes/s; writes results.json, a success plot and GIFs of the
first success and the first failure per task/variant to --out.
`--policy expert|random` evaluates the scripted experts / uniform actions through the same
machinery.
Several JAX processes (multi-host; `--distributed`, as train.py's `--config.distributed`): every
process runs the same command, each rollout's envs are split over all processes' devices, and
process 0 prints the table and writes results.json, the plot and the GIFs (each episode once).
`--suite=metaworld|libero` hands the remaining flags to those clients (`--server ws://...` or
`--checkpoint DIR`; see docs/serving.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time

from evojax.cli import add_execute_steps_arg, name_list
from evojax.xla_flags import use_cpu_mjx_flags

use_cpu_mjx_flags()  # before jax is imported

from evojax import compile_cache, distributed  # noqa: E402
from evojax.models.evo_depth import DEPTH_ABLATIONS, EvoDepth  # noqa: E402
from evojax.policy_bundle import add_policy_args, load_policy  # noqa: E402


def parse(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--suite", default="mjx", choices=["mjx", "metaworld", "libero"])
    p.add_argument(
        "--checkpoint",
        default=None,
        help="an evojax checkpoint dir (train.py's WORKDIR/final, or converted)",
    )
    p.add_argument(
        "--policy",
        default="model",
        choices=["model", "expert", "expert_chunks", "random"],
        help="model: the checkpoint; expert: the scripted expert, closed loop every step; "
        "expert_chunks: the expert's own chunks run open loop, --execute-steps at a time, planned "
        "with --action-noise on its motion (a sample of what demonstrations made with that noise "
        "teach: the success a model that fits them perfectly would have); random: uniform actions",
    )
    p.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="--policy expert_chunks: the demonstrations' action noise (envs.generate "
        "--action-noise) the expert's chunks are planned with",
    )
    p.add_argument(
        "--tasks",
        nargs="*",
        default=None,
        help="task names, space- or comma-separated (default: all)",
    )
    p.add_argument("--variants", nargs="*", default=["default"], help="space- or comma-separated")
    p.add_argument("--episodes-per-task", type=int, default=16)
    p.add_argument("--num-envs", type=int, default=16)
    add_execute_steps_arg(p, 8)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument(
        "--image-size", type=int, default=64, help="rendered size (resized to the model's input)"
    )
    p.add_argument(
        "--no-shard",
        action="store_true",
        help="keep all envs on one device (default: split them over the local devices when "
        "--num-envs is a multiple of their count)",
    )
    p.add_argument(
        "--renderer",
        choices=["jax", "warp"],
        default="jax",
        help="jax: the pure-JAX ray caster; warp: MJX's Warp renderer (pip install warp-lang)",
    )
    p.add_argument(
        "--yaw", action="store_true", help="envs with the yaw action: action (5,), state (5,)"
    )
    p.add_argument(
        "--privileged-state",
        action="store_true",
        help="envs whose state carries the object's and goal's true positions (for checkpoints "
        "trained on envs.generate --privileged-state)",
    )
    p.add_argument(
        "--temporal-ensemble",
        action="store_true",
        help="--policy model: execute the weighted mean of every overlapping chunk sampled so far "
        "(ACT's temporal ensembling; the model is still queried every --execute-steps steps)",
    )
    p.add_argument(
        "--ensemble-decay",
        type=float,
        default=0.0,
        help="--temporal-ensemble: chunk weights exp(decay * age in queries); > 0 favours older "
        "chunks, 0 averages equally",
    )
    p.add_argument(
        "--ablate-depth",
        choices=DEPTH_ABLATIONS,
        default="none",
        help="--policy model with IDEM: run it without what depth adds (skip_film: SEM's "
        "modulation not applied; zero_features: IDEM's features zeroed before SEM), to measure "
        "what the policy takes from depth",
    )
    p.add_argument("--num-inference-steps", type=int, default=None)
    add_policy_args(p)  # --seq-len, --attention, --embodiment
    p.add_argument(
        "--gripper",
        choices=["binary", "continuous"],
        default="binary",
        help="the model's gripper command: binarized to +-1 as the scripted experts give it, or "
        "as sampled",
    )
    p.add_argument(
        "--videos",
        type=int,
        default=8,
        help="envs recorded per rollout call; the first success and the first failure among them "
        "are written as TASK_VARIANT_{success,failure}_epN.gif (0: no GIFs)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="eval_out")
    p.add_argument("--compilation-cache-dir", default="", help=compile_cache.HELP)
    distributed.add_distributed_arg(p)  # as train.py's --config.distributed
    args = p.parse_args(argv)
    args.tasks = name_list(args.tasks) or None
    args.variants = name_list(args.variants) or ["default"]
    return args


@functools.lru_cache(maxsize=1)
def _load_model(checkpoint: str, attention: str, seq_len: int | None):
    """The checkpoint read once per run (every task/variant reuses it) -> its PolicyBundle."""
    return load_policy(checkpoint, attention=attention, seq_len=seq_len)


def _model_policy(args, env):
    # lazy (as every mjx_rollout/envs import here): importing evojax.envs imports mujoco, which
    # reads MUJOCO_GL at import (the metaworld/libero suites set it first)
    from evojax.evaluation.mjx_rollout import evojax_policy

    bundle = _load_model(args.checkpoint, args.attention, args.seq_len)
    cfg = bundle.config
    if args.ablate_depth != "none":
        if not cfg.use_depth:
            raise SystemExit(f"--ablate-depth {args.ablate_depth}: {args.checkpoint} has no IDEM")
        cfg = dataclasses.replace(cfg, depth_ablation=args.ablate_depth)
    policy, init = evojax_policy(
        EvoDepth(cfg),
        env,
        prompt_builder=bundle.prompt_builder,
        norm_stats=bundle.norm_stats,
        num_views=cfg.backbone.max_views,
        num_steps=args.num_inference_steps,
        binary_gripper=args.gripper == "binary",
        embodiment=args.embodiment,
    )
    return policy, init, bundle.variables, bundle.attention, cfg.expert.horizon


def _plot(rows, path):
    """Success rate per task/variant as a point with its 95% CI as error bars on a 0-100% axis."""
    from PIL import Image, ImageDraw

    w, row_h, x0, x1, top = 720, 26, 250, 600, 34
    img = Image.new("RGB", (w, top + row_h * len(rows) + 24), "white")
    d = ImageDraw.Draw(img)
    d.text((8, 8), "success rate, 95% Wilson CI", fill="black")
    x = lambda r: x0 + round((x1 - x0) * r)
    bottom = top + row_h * len(rows)
    for t in (0, 0.25, 0.5, 0.75, 1.0):
        d.line([x(t), top - 4, x(t), bottom], fill=(210, 210, 210))
        d.text((x(t) - 10, bottom + 6), f"{t:.0%}", fill="black")
    for i, r in enumerate(rows):
        y = top + i * row_h + row_h // 2
        lo, hi = r["ci95"]
        d.text((8, y - 6), r["name"][:38], fill="black")
        d.line([x(lo), y, x(hi), y], fill="black", width=2)
        for e in (lo, hi):
            d.line([x(e), y - 5, x(e), y + 5], fill="black", width=2)
        p = x(r["success_rate"])
        d.ellipse([p - 5, y - 5, p + 5, y + 5], fill=(70, 130, 180), outline="black")
        d.text(
            (x1 + 12, y - 6),
            f"{r['successes']}/{r['episodes']} {r['success_rate']:.0%}",
            fill="black",
        )
    img.save(path)


def _episode_gif(frames, cameras, instruction, execute_steps, success, length, path):
    """One episode's frames (chunks, V, H, W, 3) -> a GIF: views side by side, each labelled with
    its camera, the env step and, once the episode has ended, SUCCESS or FAILURE."""
    import numpy as np
    from PIL import Image, ImageDraw

    side, head = 192, 30
    n_frames = min(len(frames), -(-int(length) // execute_steps) + 2)  # a few frames past the end
    pics = []
    for c, f in enumerate(frames[:n_frames]):
        im = Image.new("RGB", (side * len(f), side + head), "black")
        for v, view in enumerate(f):
            im.paste(Image.fromarray(np.asarray(view)).resize((side, side)), (v * side, head))
        d = ImageDraw.Draw(im)
        step = c * execute_steps
        d.text((4, 2), instruction[:60], fill="white")
        d.text((4, 16), f"step {min(step, int(length))}", fill="white")
        if step >= length:
            mark, colour = ("SUCCESS", (60, 220, 60)) if success else ("FAILURE", (240, 70, 70))
            d.text((side * len(f) - 70, 16), mark, fill=colour)
        for v, name in enumerate(cameras):
            d.rectangle([v * side, head, v * side + 6 * len(name) + 6, head + 13], fill="black")
            d.text((v * side + 3, head + 1), name, fill="white")
        pics.append(im)
    pics[0].save(path, save_all=True, append_images=pics[1:], duration=160, loop=0)
    return path


def _shard(args, num_envs: int) -> bool:
    import jax

    n = jax.local_device_count()
    return not args.no_shard and args.renderer == "jax" and n > 1 and num_envs % n == 0


def _process_envs(args, num_envs: int):
    """The devices a rollout's envs are split over and their mesh when several processes evaluate
    together (all processes' devices), else (None, None); ValueError when they cannot be split."""
    import jax

    from evojax.evaluation.mjx_rollout import env_mesh  # lazy: mujoco, see _model_policy

    if jax.process_count() == 1:
        return None, None
    n, where = jax.device_count(), f"eval.py with {jax.process_count()} processes"
    if args.no_shard or args.renderer != "jax":
        raise ValueError(
            f"{where} splits the envs over all processes' devices: --no-shard and "
            "--renderer warp (one device per rollout) are single-process settings"
        )
    if num_envs % n:
        raise ValueError(
            f"{where}: the envs of a rollout call (min(--num-envs, --episodes-per-task) = "
            f"{num_envs}) must be a multiple of all processes' devices ({n})"
        )
    return jax.devices(), env_mesh(num_envs, jax.devices())


def run_mjx(args) -> dict:
    import jax
    import numpy as np

    from evojax import envs  # lazy: mujoco, see _model_policy
    from evojax.evaluation.mjx_eval import describe_row, run_episodes, task_row  # lazy: as envs
    from evojax.evaluation.mjx_rollout import (  # lazy: as envs
        expert_chunk_policy,
        expert_policy,
        make_rollout,
        random_policy,
        temporal_ensemble,
    )

    tasks = args.tasks or sorted(envs.TASKS)
    unknown = [v for v in args.variants if v not in envs.VARIANTS]
    if unknown:
        raise SystemExit(f"eval.py: unknown variant(s) {unknown}; have {list(envs.VARIANTS)}")
    rows, t_all, attention = [], time.perf_counter(), None
    b = min(args.num_envs, args.episodes_per_task)  # envs per rollout call
    # several processes: one global rollout per call, its envs split over every process's devices;
    # its inputs replicated on that mesh, its outputs gathered on every host, files from process 0
    devices, mesh = _process_envs(args, b)
    shard, primary = mesh is not None or _shard(args, b), distributed.is_primary()
    on_mesh = {}  # id(host params) -> the params replicated on `mesh`
    if primary:
        os.makedirs(args.out, exist_ok=True)
    for task in tasks:
        for variant in args.variants:
            if variant not in envs.task_variants(task):  # e.g. press_button has no 'height'
                if primary:
                    print(f"{task}/{variant:<34} skipped: {task} has no {variant!r} variant")
                continue
            env = envs.make(
                task,
                variant,
                image_size=args.image_size,
                yaw=args.yaw,
                privileged_state=args.privileged_state,
            )
            params = None
            if args.policy == "expert":
                policy, init = expert_policy(env)
                k = 1
            elif args.policy == "expert_chunks":
                policy, init = expert_chunk_policy(env, args.execute_steps, args.action_noise)
                k = args.execute_steps
            elif args.policy == "random":
                policy, init = random_policy(args.execute_steps, env.action_dim)
                k = args.execute_steps
            else:
                policy, init, params, attention, horizon = _model_policy(args, env)
                k = args.execute_steps
                if args.temporal_ensemble:
                    policy, init = temporal_ensemble(
                        policy,
                        init,
                        horizon=horizon,
                        execute_steps=k,
                        action_dim=env.action_dim,
                        decay=args.ensemble_decay,
                        binary_gripper=args.gripper == "binary",
                    )
            fn = make_rollout(
                env,
                policy,
                init,
                num_envs=b,
                execute_steps=k,
                max_steps=args.max_steps,
                video_envs=min(args.videos, b),
                renderer=args.renderer,
                shard=shard,
                devices=devices,
            )
            if mesh is not None and params is not None:
                if id(params) not in on_mesh:
                    on_mesh[id(params)] = distributed.replicate(params, mesh)
                params = on_mesh[id(params)]
            prefix, t0 = os.path.join(args.out, f"{task}_{variant}"), time.perf_counter()
            rng = jax.random.key(args.seed)
            if mesh is not None:
                # compiled apart: compile times differ, the collectives must not wait
                fn = fn.lower(distributed.replicate(rng, mesh), params).compile()
                distributed.sync("rollout_compiled")
            eps = run_episodes(
                fn,
                params,
                args.episodes_per_task,
                b,
                rng,
                mesh=mesh,
                videos=args.videos if primary else 0,
            )
            row = task_row(task, variant, env.task.stage_names, eps, time.perf_counter() - t0)
            videos = {
                o: _episode_gif(
                    f, env.cameras, env.instructions[0], k, ok_j, len_j,
                    f"{prefix}_{o}_ep{ep}.gif",
                )
                for o, (f, ok_j, len_j, ep) in sorted(eps.videos.items(), reverse=True)
            }  # fmt: skip
            if videos:
                row["videos"] = videos
            rows.append(row)
            if primary:
                print(describe_row(row), flush=True)
    total = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
    result = dict(
        suite="mjx",
        policy=args.policy,
        checkpoint=args.checkpoint,
        yaw=args.yaw,
        privileged_state=args.privileged_state,
        depth_ablation=args.ablate_depth if args.policy == "model" else None,
        gripper=args.gripper,
        execute_steps=args.execute_steps,
        temporal_ensemble=args.ensemble_decay if args.temporal_ensemble else None,
        action_noise=args.action_noise if args.policy == "expert_chunks" else None,
        attention=attention,
        renderer=args.renderer,
        env_devices=(len(devices) if devices else jax.local_device_count()) if shard else 1,
        processes=jax.process_count(),
        rows=rows,
        mean_success=float(np.mean([r["success_rate"] for r in rows])) if rows else 0.0,
        successes=total[0],
        episodes=total[1],
        seconds=time.perf_counter() - t_all,
    )
    if not primary:
        distributed.sync("eval_results_written")
        return result
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(result, f, indent=2)
    if rows:
        _plot(rows, os.path.join(args.out, "success.png"))
    print(
        f"mean success {result['mean_success']:.1%} over {len(rows)} task/variants; "
        f"results in {args.out}/"
    )
    distributed.sync("eval_results_written")  # no process leaves (ending the group) before these
    return result


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--suite", default="mjx", choices=["mjx", "metaworld", "libero"])
    known, rest = pre.parse_known_args(argv)
    if known.suite == "metaworld":  # parallel episodes against one batching server
        from evojax.evaluation import metaworld_eval  # lazy: this suite's cv2 and websockets

        return metaworld_eval.main(rest)
    if known.suite != "mjx":  # the real benchmarks run through the serving issue's clients
        from evojax.evaluation import libero_client  # lazy: this suite's cv2 (optional)

        return libero_client.main(rest)
    args = parse(argv)
    compile_cache.enable(args.compilation_cache_dir)
    if args.policy == "model" and not args.checkpoint:
        sys.exit("--checkpoint is required with --policy model")
    if args.temporal_ensemble and args.policy != "model":
        sys.exit("--temporal-ensemble needs --policy model")
    try:
        distributed.initialize(args.distributed)  # multi-host: one process per host
    except distributed.DistributedInitError as e:
        sys.exit(f"distributed: {e}")
    try:
        _process_envs(args, min(args.num_envs, args.episodes_per_task))
    except ValueError as e:
        sys.exit(f"eval.py: {e}")
    return run_mjx(args)


if __name__ == "__main__":
    main()
