"""Meta-World demonstrations from its own scripted policies -> LeRobot v3.0, YAML, norm stats.

    python -m evojax.evaluation.metaworld_demos --tasks reach,button-press,drawer-close \\
        --episodes 50 \\
        --out runs/mw_data
    python train.py --config=sim_scratch --config.data.config_path=runs/mw_data/dataset.yaml

Per task, `metaworld.policies` drives the real env (metaworld 3.x) on the goal variations that
`MetaWorldTaskEnvs(seed=--seed)` gives episode indices 0, 1, ... (evaluation uses seed 0, so the
default seed 1000 keeps demonstrations off the evaluated variations). An episode is first run
without rendering; only a successful one is replayed with rendering (the env and the policy are
deterministic, and the replay must succeed at the same step). `--episodes` successful episodes are
kept per task, attempting at most `--max-attempts-factor` times as many; the policy's success rate
is printed.

Each recorded step is what the evaluation client sends before that step's action, so training and
evaluation see the same inputs: the `corner2` camera rendered at --render-size², rotated 180°,
center-cropped to 2/3 and resized to --image-size (stored RGB; the client sends the same picture as
BGR and the server swaps it back), state = `metaworld_client.served_state(obs, --state-layout)`
(reference: obs[:8]; goal: obs[:8] + the goal obs[36:39], 11 values; the layout's value names are
the info.json `names` of observation.state, and its width that of norm_stats.json, which evaluation
checks a checkpoint against), and the scripted policy's 4-dim action clipped to the action space.
With --action-noise S, the env executes that action plus Gaussian noise of std S on the three
motion dims (the gripper dim untouched), clipped again, while the recorded action stays the
policy's own: the policy is closed-loop, so the demonstrations show it recovering from
states off its noise-free path (0, the default, records the noise-free trajectories). The noise of
episode i of a task comes from a generator seeded by (--seed, the task name, i). Episodes end at the
first success step. fps = the env's control rate (80 Hz: frame skip 5 at dt 0.0025). The task string
is the prompt the client sends ('button-press' -> 'button press'). Writes OUT/<task>/ (one dataset
per task; image feature `observation.images.corner2`, mp4 or PNG cells with --image-storage
parquet), OUT/dataset.yaml (embodiment 'metaworld') and OUT/norm_stats.json. Episodes run in
--workers processes, each with its own renderer (MUJOCO_GL=egl by default).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
import zlib
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np

from evojax.data.dataset_config import load_config
from evojax.data.normalize import save_norm_stats
from evojax.data.stats import compute_norm_stats
from evojax.data.write_lerobot import write_lerobot_v30
from evojax.evaluation import metaworld_client as mw

EMBODIMENT = "metaworld"
IMAGE_KEY = f"observation.images.{mw.CAMERA}"
DEFAULT_SEED = 1000
MOTION_DIMS = 3  # the action's xyz; dim 3 is the gripper

_ENVS: dict = {}  # per worker process: (seed, render_size, settings) -> MetaWorldTaskEnvs


def scripted_policy(task: str):
    """Meta-World's scripted policy object for `task` (its `get_action(obs)` -> (4,))."""
    from metaworld.policies import ENV_POLICY_MAP

    name = mw.full_task_name(task)
    if name not in ENV_POLICY_MAP:
        raise ValueError(f"no scripted policy for {name!r} in metaworld.policies")
    return ENV_POLICY_MAP[name]()


def noise_rng(seed: int, task: str, episode: int) -> np.random.Generator:
    """The action-noise generator of `task`'s episode `episode`: the same in every process."""
    return np.random.default_rng([seed, zlib.crc32(task.encode()), episode])


def _run(
    env,
    policy,
    max_steps: int,
    frame_fn=None,
    action_noise: float = 0.0,
    rng=None,
    state_layout: str = mw.DEFAULT_STATE_LAYOUT,
):
    """One scripted episode -> (success, steps, states (n, the layout's width), actions (n, 4),
    frames or None). actions are the policy's (clipped); with action_noise > 0 the env executes them
    plus N(0, action_noise²) on the motion dims drawn from `rng`, clipped to the action space."""
    obs = mw._reset(env)
    low, high = env.action_space.low, env.action_space.high
    states, actions, frames, success = [], [], [], False
    for _ in range(max_steps):
        if frame_fn is not None:
            frames.append(frame_fn(env))
        action = np.clip(policy.get_action(obs), low, high).astype(np.float32)
        states.append(mw.served_state(obs, state_layout, np.float32))
        actions.append(action)
        executed = action
        if action_noise > 0.0:
            executed = action.copy()
            executed[:MOTION_DIMS] += rng.normal(0.0, action_noise, MOTION_DIMS)
            executed = np.clip(executed, low, high).astype(np.float32)
        obs, _, done, info = mw._step(env, executed)
        success = float(info.get("success", 0.0)) > 0.0
        if success or done:
            break
    return success, len(actions), np.stack(states), np.stack(actions), frames if frame_fn else None


def _close_envs():
    for envs in _ENVS.values():
        envs.close()
    _ENVS.clear()


def record_episode(
    task: str,
    episode: int,
    seed: int = DEFAULT_SEED,
    render_size: int = mw.IMAGE_SIZE,
    image_size: int = mw.IMAGE_SIZE,
    max_steps: int = mw.MAX_STEPS,
    settings: mw.RenderSettings | None = None,
    action_noise: float = 0.0,
    state_layout: str = mw.DEFAULT_STATE_LAYOUT,
) -> dict:
    """One scripted episode of `task` on variation `episode` -> {task, episode, success, steps,
    seconds, demo}; demo (None unless successful) is a `write_lerobot_v30` episode: task (the
    prompt), observation.state (n, state_width(state_layout)), action (n, 4), IMAGE_KEY (n,
    image_size, image_size, 3) uint8, rendered with `settings` (default the scene's own).
    action_noise: see `_run` (the noise from `noise_rng(seed, task, episode)`, the same in the
    rendered replay)."""
    if not action_noise >= 0.0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    mw.state_layout_indices(state_layout)
    t0 = time.perf_counter()
    settings = settings or mw.RenderSettings()
    key = (seed, render_size, settings)
    if key not in _ENVS:
        _ENVS[key] = mw.MetaWorldTaskEnvs(seed=seed, size=render_size, settings=settings)
    env = _ENVS[key](task, episode)
    noise = dict(action_noise=action_noise, state_layout=state_layout)
    success, steps, _, _, _ = _run(
        env, scripted_policy(task), max_steps, rng=noise_rng(seed, task, episode), **noise
    )
    out = {"task": task, "episode": episode, "success": success, "steps": steps, "demo": None}
    if success:
        env = _ENVS[key](task, episode)
        ok, n, states, actions, frames = _run(
            env,
            scripted_policy(task),
            max_steps,
            lambda e: mw.reference_view(mw._render(e), image_size),
            rng=noise_rng(seed, task, episode),
            **noise,
        )
        mw.close_at_exit(_close_envs)
        if not ok or n != steps:
            raise RuntimeError(
                f"{task} episode {episode}: the rendered replay ended at step {n} "
                f"(success {ok}), the first run succeeded at step {steps}"
            )
        out["demo"] = {
            "task": mw.task_prompt(task),
            "observation.state": states,
            "action": actions,
            IMAGE_KEY: np.stack(frames),
        }
    out["seconds"] = time.perf_counter() - t0
    return out


def control_fps() -> int:
    """The envs' control rate, the recorded data's fps: 1 / (frame_skip * timestep)."""
    envs = mw.MetaWorldTaskEnvs(render=False)
    env = envs("reach", 0)
    fps = int(round(1.0 / env.dt))
    envs.close()
    return fps


def dataset_yaml(task_dirs: dict[str, Path]) -> dict:
    """The reference's dataset YAML for the per-task datasets (one view, image_1)."""
    return {
        "max_action_dim": 24,
        "max_state_dim": 24,
        "max_views": 3,
        "normalization_type": "bounds",
        "data_groups": {
            EMBODIMENT: {
                name: {"path": str(p.resolve()), "view_map": {"image_1": IMAGE_KEY}}
                for name, p in task_dirs.items()
            }
        },
    }


def _bar(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, desc="Meta-World demos", unit="ep", file=sys.stderr)


def collect(
    tasks,
    episodes: int,
    seed: int = DEFAULT_SEED,
    workers: int = 2,
    render_size: int = mw.IMAGE_SIZE,
    image_size: int = mw.IMAGE_SIZE,
    max_steps: int = mw.MAX_STEPS,
    max_attempts_factor: float = 2.0,
    progress: bool = True,
    on_task_done=None,
    settings: mw.RenderSettings | None = None,
    action_noise: float = 0.0,
    state_layout: str = mw.DEFAULT_STATE_LAYOUT,
) -> dict:
    """Runs scripted episodes in `workers` processes until each task has `episodes` successes (at
    most ceil(episodes * max_attempts_factor) attempts) -> {task: {"demos": [episode dicts, by
    index], "successes": int, "attempts": int}}. on_task_done(task, demos) is called as each task
    finishes (its demos are then dropped from memory); without it they are returned."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    max_attempts = int(np.ceil(episodes * max_attempts_factor))
    state = {t: {"demos": {}, "successes": 0, "attempts": 0, "inflight": 0} for t in tasks}
    os.environ.setdefault("MUJOCO_GL", "egl")  # read by MuJoCo when the workers import it
    ctx = multiprocessing.get_context("spawn")
    bar = _bar(len(tasks) * episodes, progress)
    with ProcessPoolExecutor(max(1, workers), mp_context=ctx) as pool:
        pending = {}

        def submit(task):
            s = state[task]
            fut = pool.submit(
                record_episode,
                task,
                s["attempts"],
                seed,
                render_size,
                image_size,
                max_steps,
                settings,
                action_noise,
                state_layout,
            )
            pending[fut] = task
            s["attempts"] += 1
            s["inflight"] += 1

        for _ in range(episodes):  # interleave tasks so every task makes progress
            for t in tasks:
                submit(t)
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for fut in done:
                task = pending.pop(fut)
                s = state[task]
                s["inflight"] -= 1
                r = fut.result()
                if r["success"]:
                    s["successes"] += 1
                    if len(s["demos"]) < episodes:
                        s["demos"][r["episode"]] = r["demo"]
                        if bar is not None:
                            bar.update(1)
                elif len(s["demos"]) + s["inflight"] < episodes and s["attempts"] < max_attempts:
                    submit(task)
                if s["inflight"] == 0 and on_task_done is not None:
                    on_task_done(task, [s["demos"][k] for k in sorted(s["demos"])])
                    s["demos"] = {k: None for k in s["demos"]}
    if bar is not None:
        bar.close()
    out = {}
    for t, s in state.items():
        demos = [s["demos"][k] for k in sorted(s["demos"])]
        out[t] = {
            "demos": demos if on_task_done is None else [],
            "successes": s["successes"],
            "attempts": s["attempts"],
            "kept": len(demos),
        }
    return out


def generate(
    tasks,
    episodes: int,
    out,
    seed: int = DEFAULT_SEED,
    workers: int = 2,
    render_size: int = mw.IMAGE_SIZE,
    image_size: int = mw.IMAGE_SIZE,
    max_steps: int = mw.MAX_STEPS,
    max_attempts_factor: float = 2.0,
    image_storage: str = "video",
    progress: bool = True,
    settings: mw.RenderSettings | None = None,
    action_noise: float = 0.0,
    state_layout: str = mw.DEFAULT_STATE_LAYOUT,
) -> dict:
    """Writes OUT/<task>/ (LeRobot v3.0; observation.state's info.json names are
    `metaworld_client.STATE_NAMES[state_layout]`), OUT/dataset.yaml and OUT/norm_stats.json ->
    collect()'s counts."""
    import yaml

    if image_storage not in ("video", "parquet"):
        raise ValueError(f"image_storage must be 'video' or 'parquet', got {image_storage!r}")
    tasks = [mw.base_name(t) for t in tasks]
    mw.state_layout_indices(state_layout)
    for t in tasks:
        mw.full_task_name(t)  # unknown names fail before any process starts
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fps = control_fps()
    dirs = {}

    def write(task, demos):
        if not demos:
            return
        dirs[task] = write_lerobot_v30(
            out / task,
            demos,
            fps=fps,
            episodes_per_file=max(1, min(len(demos), 50)),
            robot_type=EMBODIMENT,
            video_keys=None if image_storage == "video" else [],
            feature_names={"observation.state": list(mw.STATE_NAMES[state_layout])},
        )

    counts = collect(
        tasks,
        episodes,
        seed,
        workers,
        render_size,
        image_size,
        max_steps,
        max_attempts_factor,
        progress,
        on_task_done=write,
        settings=settings,
        action_noise=action_noise,
        state_layout=state_layout,
    )
    missing = [t for t in tasks if t not in dirs]
    if missing:
        raise RuntimeError(f"no successful scripted episode for {missing}")
    cfg_path = out / "dataset.yaml"
    tmp = cfg_path.with_suffix(".yaml.tmp")
    with open(tmp, "w") as f:
        yaml.safe_dump(dataset_yaml({t: dirs[t] for t in tasks}), f, sort_keys=False)
    os.replace(tmp, cfg_path)
    save_norm_stats(
        out / "norm_stats.json", compute_norm_stats(load_config(cfg_path), progress=False)
    )
    return counts


def parse_tasks(spec: str) -> list[str]:
    """'reach,push' | 'mt10' | 'mt50' | a difficulty split ('easy', ...) -> base task names."""
    key = spec.strip().lower()
    if key == "mt50":
        return list(mw.MT50)
    if key == "mt10":
        from metaworld.env_dict import MT10_V3

        return [mw.base_name(t) for t in MT10_V3]
    if key in mw.DIFFICULTY:
        return list(mw.DIFFICULTY[key])
    tasks = [mw.base_name(t.strip()) for t in spec.split(",") if t.strip()]
    if not tasks:
        raise ValueError(f"--tasks: no task names in {spec!r}")
    return tasks


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--tasks", required=True, help="comma list of task names, mt10, mt50 or a difficulty split"
    )
    p.add_argument("--episodes", type=int, default=50, help="successful episodes kept per task")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="MT1 seed of the goal variations")
    p.add_argument(
        "--workers",
        type=int,
        default=max(1, min(8, os.cpu_count() or 1)),
        help="processes (each renders on its own)",
    )
    p.add_argument("--render-size", type=int, default=mw.IMAGE_SIZE, help="rendered frame size")
    p.add_argument(
        "--image-size", type=int, default=mw.IMAGE_SIZE, help="stored frame size (after the crop)"
    )
    p.add_argument("--max-steps", type=int, default=mw.MAX_STEPS)
    p.add_argument(
        "--max-attempts-factor",
        type=float,
        default=2.0,
        help="attempt at most this many times --episodes per task",
    )
    p.add_argument("--image-storage", choices=["video", "parquet"], default="video")
    p.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="std of the Gaussian noise on the executed motion actions (recorded actions stay "
        "the policy's)",
    )
    mw.add_render_args(p)
    mw.add_state_layout_arg(p)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    counts = generate(
        parse_tasks(a.tasks),
        a.episodes,
        a.out,
        a.seed,
        a.workers,
        a.render_size,
        a.image_size,
        a.max_steps,
        a.max_attempts_factor,
        a.image_storage,
        not a.no_progress,
        settings=mw.render_settings(a),
        action_noise=a.action_noise,
        state_layout=a.state_layout,
    )
    for t, c in counts.items():
        print(
            f"{t}: kept {c['kept']} episodes; scripted policy succeeded in {c['successes']} of "
            f"{c['attempts']} ({c['successes'] / max(1, c['attempts']):.0%})"
        )
    kept = sum(c["kept"] for c in counts.values())
    dt = time.perf_counter() - t0
    print(
        f"wrote {a.out}/dataset.yaml and norm_stats.json: {kept} episodes in {dt:.0f} s "
        f"({kept / dt:.2f} episodes/s, {a.workers} workers; action noise {a.action_noise}; "
        f"render: {mw.render_settings(a).describe()}; state layout "
        f"{mw.describe_state_layout(a.state_layout)})"
    )
    return counts


if __name__ == "__main__":
    main()
