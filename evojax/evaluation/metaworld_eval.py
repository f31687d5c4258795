"""The Meta-World command line: episodes in parallel processes against one batching server.

    python -m evojax.evaluation.metaworld_eval --checkpoint CKPT --tasks mt10 --episodes 10
    python eval.py --suite=metaworld --tasks mt10 --episodes 10 --checkpoint CKPT --workers 4
    python eval.py --suite=metaworld --tasks reach,button-press --server ws://127.0.0.1:9000

--tasks: mt50 (the default; 'all' is the same), mt10, a difficulty split (easy, medium, hard,
very_hard) or task names (base or -v3), space- or comma-separated.

Every worker process owns its renderer (`MetaWorldTaskEnvs`, MUJOCO_GL=egl by default) and a
reference- protocol websocket connection; each episode runs exactly as
`metaworld_client.run_episode` (the reference client's settings). With --checkpoint the server runs
in this process (`PolicyServer`, requests that arrive within --batch-wait-ms of each other run as
one batch, compiled for batch sizes up to --workers); with --server the workers connect to that one.
Episode `ep` of a task is goal variation ep of `MetaWorldTaskEnvs(seed=--seed)`, whichever worker
runs it, so results do not depend on --workers. Prints a progress bar (episodes/s, running success),
then one row per task with the 95% Wilson interval, the per-difficulty and overall success; writes
--out (JSON) and an mp4 of each task's first episode. --state-layout
(metaworld_client.STATE_LAYOUTS: reference = obs[:8], goal = obs[:8] + the goal obs[36:39]) must be
the demonstrations'; with --checkpoint a mismatch with the checkpoint's norm stats fails before the
server starts (a --server's width is that server's to check).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from evojax.cli import add_execute_steps_arg, name_list
from evojax.evaluation import metaworld_client as mw
from evojax.evaluation import metaworld_demos
from evojax.evaluation.common import client_parser, parse_client_args, save_video, write_json
from evojax.serving.client import ReferenceClient
from evojax.serving.policy import Policy, ServingOptions
from evojax.serving.server import PolicyServer

_WORKER: dict = {}  # per worker process: envs, client


def _init_worker(url: str, seed: int, render_size: int, settings: mw.RenderSettings | None = None):
    import atexit

    _WORKER["envs"] = mw.MetaWorldTaskEnvs(seed=seed, size=render_size, settings=settings)
    _WORKER["client"] = client = ReferenceClient(url)
    # closed at exit also by a worker that never ran an episode (_close_worker, which frees the
    # renderers too, is registered after the first frame: see close_at_exit); closing is idempotent
    atexit.register(client.close)


def _close_worker():
    _WORKER.pop("envs").close()
    _WORKER.pop("client").close()


def run_one(
    task: str,
    episode: int,
    max_steps: int,
    execute_steps: int,
    video_path: str | None,
    image_size: int = mw.IMAGE_SIZE,
    state_layout: str = mw.DEFAULT_STATE_LAYOUT,
) -> dict:
    """One episode in this worker -> run_episode's record plus task, episode, seconds, video."""
    t0 = time.perf_counter()
    env = _WORKER["envs"](task, episode)
    try:
        r = mw.run_episode(
            env,
            _WORKER["client"],
            mw.task_prompt(task),
            max_steps,
            execute_steps,
            record=video_path is not None,
            image_size=image_size,
            state_layout=state_layout,
        )
    except Exception as e:
        raise RuntimeError(f"{task} episode {episode}: {type(e).__name__}: {e}") from e
    mw.close_at_exit(_close_worker)
    frames = r.pop("frames", None)
    r.update(
        task=task,
        episode=episode,
        seconds=time.perf_counter() - t0,
        video=save_video(frames, video_path) if video_path else None,
    )
    return r


def evaluate_parallel(
    url: str,
    tasks,
    episodes: int,
    workers: int = 2,
    seed: int = 0,
    render_size: int = mw.IMAGE_SIZE,
    max_steps: int = mw.MAX_STEPS,
    execute_steps: int = mw.EXECUTE_STEPS,
    video_dir: str | None = None,
    show_progress: bool = True,
    image_size: int = mw.IMAGE_SIZE,
    settings: mw.RenderSettings | None = None,
    state_layout: str = mw.DEFAULT_STATE_LAYOUT,
) -> dict:
    """`episodes` per task over `workers` processes against the server at `url` -> `summarize` plus
    rows (per task: successes, episodes, success_rate, ci95, mean_steps), records (by task,
    episode), seconds, episodes_per_minute and the state layout served."""
    mw.state_layout_indices(state_layout)  # an unknown layout fails before any process starts
    os.environ.setdefault("MUJOCO_GL", "egl")  # read by MuJoCo when the workers import it
    jobs = [
        (t, ep) for ep in range(episodes) for t in tasks
    ]  # first episodes first: videos come early
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="Meta-World episodes", unit="ep", file=sys.stderr)
    records, t0 = [], time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max(1, workers),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(url, seed, render_size, settings),
    ) as pool:
        pending = set()
        for t, ep in jobs:
            video = (
                os.path.join(video_dir, f"{mw.base_name(t)}_ep{ep}.mp4")
                if video_dir and ep == 0
                else None
            )
            pending.add(
                pool.submit(
                    run_one,
                    t,
                    ep,
                    max_steps,
                    execute_steps,
                    video,
                    image_size,
                    state_layout,
                )
            )
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    records.append(fut.result())
                    if bar is not None:
                        ok = sum(r["success"] for r in records)
                        bar.set_postfix_str(f"success {ok}/{len(records)}")
                        bar.update(1)
        except BaseException:  # a failed episode or Ctrl-C: drop the episodes not started yet
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    records.sort(key=lambda r: (tasks.index(r["task"]), r["episode"]))
    per_task = {t: [r["success"] for r in records if r["task"] == t] for t in tasks}
    out = mw.summarize(per_task)
    out["rows"] = [task_row(t, [r for r in records if r["task"] == t]) for t in tasks]
    out.update(
        image_size=image_size,
        render=(settings or mw.RenderSettings()).describe(),
        state_layout=state_layout,
        records=records,
        seconds=seconds,
        workers=workers,
        episodes_per_minute=60.0 * len(records) / seconds if seconds > 0 else float("nan"),
    )
    return out


def task_row(task: str, records) -> dict:
    # lazy: mjx_rollout imports jax and mujoco (evojax.envs); the worker processes import this
    # module and stay jax-free
    from evojax.evaluation.mjx_rollout import wilson_interval

    s, n = sum(bool(r["success"]) for r in records), len(records)
    return {
        "task": task,
        "difficulty": mw.TASK_DIFFICULTY.get(mw.base_name(task)),
        "successes": s,
        "episodes": n,
        "success_rate": s / n if n else float("nan"),
        "ci95": wilson_interval(s, n),
        "mean_steps": sum(r["steps"] for r in records) / n if n else float("nan"),
    }


def format_table(result: dict) -> str:
    lines = [f"{'task':<28} {'split':<10} {'success':>9} {'rate':>7}  {'95% CI':<14} {'steps':>6}"]
    for r in result["rows"]:
        lo, hi = r["ci95"]
        lines.append(
            f"{r['task']:<28} {r['difficulty'] or '-':<10} {r['successes']:>4}/{r['episodes']:<4} "
            f"{r['success_rate']:>7.1%}  [{lo:.2f}, {hi:.2f}]   {r['mean_steps']:>6.0f}"
        )
    splits = ", ".join(f"{k} {v:.1%}" for k, v in result["per_difficulty"].items())
    lines.append(
        f"overall {result['overall']:.1%} over {result['episodes']} episodes ({splits}); "
        f"{result['episodes_per_minute']:.1f} episodes/min with {result['workers']} workers"
    )
    return "\n".join(lines)


def parse_tasks(spec) -> list[str]:
    """'mt10' | 'mt50' (or 'all') | a difficulty split | comma/space separated names -> base task
    names."""
    names = name_list(spec)
    if names == ["all"]:
        names = ["mt50"]
    return metaworld_demos.parse_tasks(",".join(names))


def _local_server(
    checkpoint: str,
    workers: int,
    batch_wait_ms: float,
    image_size: int = mw.IMAGE_SIZE,
    pad_state_before_norm: bool = True,
):
    sizes = tuple(sorted({1, *(2**k for k in range(1, 8) if 2**k <= workers), max(1, workers)}))
    options = ServingOptions.from_env(
        batch_sizes=sizes, image_size=image_size, pad_state_before_norm=pad_state_before_norm
    )
    policy = Policy.from_checkpoint(checkpoint, options)
    return PolicyServer(policy, "reference", "127.0.0.1", 0, batch_wait_ms=batch_wait_ms).start()


def main(argv=None):
    p = client_parser(__doc__)
    p.set_defaults(out="eval_out/metaworld/results.json")
    p.add_argument(
        "--tasks",
        nargs="+",
        default=["mt50"],
        help="mt50 (default), mt10, a difficulty split or task names (base or -v3), space- or "
        "comma-separated",
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes per task")
    p.add_argument(
        "--workers",
        type=int,
        default=max(1, min(8, os.cpu_count() or 1)),
        help="episode processes (each renders on its own)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--render-size", type=int, default=mw.IMAGE_SIZE, help="rendered frame size")
    p.add_argument(
        "--image-size",
        type=int,
        default=mw.IMAGE_SIZE,
        help="size of the views sent (after the crop; the reference: 448); the in-process server "
        "resizes to it too. Pass the demonstrations' --image-size to serve what training read",
    )
    p.add_argument("--max-steps", type=int, default=mw.MAX_STEPS)
    add_execute_steps_arg(p, mw.EXECUTE_STEPS)
    p.add_argument(
        "--batch-wait-ms", type=float, default=20.0, help="in-process server: batch gathering"
    )
    p.add_argument("--no-video", action="store_true", help="skip the first-episode videos")
    mw.add_render_args(p)
    mw.add_state_layout_arg(p)
    a = parse_client_args(p, argv)
    tasks = parse_tasks(a.tasks)
    if a.checkpoint:
        try:  # before the server compiles: the layout's width against the checkpoint's norm stats
            mw.check_state_width(a.checkpoint, a.state_layout)
        except ValueError as e:
            p.error(str(e))
    video_dir = (
        None
        if a.no_video
        else (a.video_dir or os.path.join(os.path.dirname(a.out) or ".", "videos"))
    )
    server = (
        _local_server(
            a.checkpoint, a.workers, a.batch_wait_ms, a.image_size, a.pad_state_before_norm
        )
        if a.checkpoint
        else None
    )
    try:
        res = evaluate_parallel(
            server.url if server else a.server,
            tasks,
            a.episodes,
            a.workers,
            a.seed,
            a.render_size,
            a.max_steps,
            a.execute_steps,
            video_dir,
            not a.no_progress,
            a.image_size,
            mw.render_settings(a),
            state_layout=a.state_layout,
        )
        if server is not None:
            res["server"] = dict(server.stats, batches=server.batcher.batches)
    finally:
        if server is not None:
            server.stop()
    print(f"state layout {mw.describe_state_layout(a.state_layout)}")
    print(format_table(res))
    write_json(a.out, res)
    return res


if __name__ == "__main__":
    main()
