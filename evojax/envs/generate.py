"""Scripted-expert demonstrations -> LeRobot v3.0 dataset (+ the reference's dataset YAML).

    python -m evojax.envs.generate --tasks place_orange_in_box stack_cups --episodes 100 \\
        --out /data/evo_sim

Per task, experts run batched in MJX (`--batch` envs at a time, seeds derived from `--seed`),
successful episodes are kept (truncated at the first success step), frames rendered by the pure-JAX
renderer. Writes `OUT/<task>/` (one LeRobot v3.0 dataset per task; features observation.state (4,),
action (4,) -- (5,) and (5,) with `--yaw`: action [dx, dy, dz, dyaw, grip], state [hand xyz, yaw,
opening] --, observation.images.{external,wrist} mp4, or PNG cells in the parquet with
`--image-storage parquet`, and `stage` int64 per frame: the index into the task's stage names, which
info.json's feature lists, of the stage the episode is working on, see `rollout_expert`) and
`OUT/dataset.yaml`. Deterministic given the seed.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import jax
import numpy as np
import yaml

from evojax import envs
from evojax.cli import name_list
from evojax.data.lerobot import STAGE_KEY
from evojax.data.write_lerobot import write_lerobot_v30
from evojax.envs.control import CONTROL_HZ
from evojax.envs.core import rollout_expert

VIEW_KEYS = {"external_cam": "observation.images.external", "wrist_cam": "observation.images.wrist"}
EMBODIMENT = "evojax_sim_gripper"


def _progress(it, total, desc):
    try:
        from tqdm import tqdm

        return tqdm(it, total=total, desc=desc, file=sys.stderr)
    except ImportError:  # pragma: no cover
        return it


@functools.lru_cache(maxsize=8)
def _frame_renderer(env):
    """jit: trajectory geom_xpos, geom_xmat, cam_xpos, cam_xmat (T, B, ...), table colours (B, 3)
    (randomize_table; else None), t (R,), b (R,) int32 -> frames at (t[i], b[i]) as
    (R, V, H, W, 3) uint8."""

    def one(gp, gm, cp, cm, table):
        params = None if table is None else {"table_rgb": table}
        return env.renderer.render(gp, gm, cp, cm, env.cam_ids, rgb=env.geom_rgb(params))

    @jax.jit
    def render(gp, gm, cp, cm, table, t, b):
        tb = None if table is None else table[b]
        return jax.vmap(one)(gp[t, b], gm[t, b], cp[t, b], cm[t, b], tb)

    return render


def render_frames(
    env, traj: dict, t: np.ndarray, b: np.ndarray, render_batch: int = 64, table_rgb=None
) -> np.ndarray:
    """Frames of a recorded trajectory at (time t[i], env b[i]), t/b (N,) -> (N, V, H, W, 3) uint8;
    table_rgb: (B, 3) each env's table colour (randomize_table), else None.

    Rendered in chunks of exactly `render_batch` (the last padded by repeating its final index), so
    the renderer compiles once per trajectory shape whatever N is."""
    n = len(t)
    pad = -n % render_batch
    t = np.concatenate([t, np.full(pad, t[-1])]).astype(np.int32)
    b = np.concatenate([b, np.full(pad, b[-1])]).astype(np.int32)
    render = _frame_renderer(env)
    arrs = [traj[k] for k in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")]
    out, pending = [], []
    for s in range(0, n + pad, render_batch):
        pending.append(render(*arrs, table_rgb, t[s : s + render_batch], b[s : s + render_batch]))
        if len(pending) > 1:  # one chunk in flight while the previous one is copied to the host
            out.append(np.asarray(pending.pop(0)))
    out += [np.asarray(x) for x in pending]
    return np.concatenate(out)[:n]


def collect(
    env,
    n_episodes: int,
    seed: int = 0,
    batch: int = 32,
    render_batch: int = 64,
    progress: bool = True,
    action_noise: float = 0.0,
):
    """n_episodes successful expert episodes as numpy dicts for `write_lerobot_v30`, and
    (successes, attempts) over all simulated episodes (whole batches). action_noise: see
    `rollout_expert` (recorded actions stay the expert's)."""
    episodes, attempts, successes, rnd = [], 0, 0, 0
    key = jax.random.PRNGKey(seed)
    bar = _progress(range(n_episodes), n_episodes, env.task.name) if progress else None
    while len(episodes) < n_episodes:
        final, ok, first, traj = rollout_expert(
            env, jax.random.fold_in(key, rnd), batch, record=True, action_noise=action_noise
        )
        rnd += 1
        attempts += batch
        ok, first = np.asarray(ok), np.asarray(first)
        successes += int(ok.sum())
        keep = np.nonzero(ok)[0][: n_episodes - len(episodes)]
        if len(keep) == 0:
            continue
        instr_ids = np.asarray(final.params["instruction"])
        traj_np = {k: np.asarray(v) for k, v in traj.items() if k in ("state", "action", "stage")}
        # frames 0..n-1 of each kept env: the observation before each action;
        # success after action n-1
        lengths = first[keep].astype(np.int64)
        # (sum(lengths), V, H, W, 3)
        frames = render_frames(
            env,
            traj,
            np.concatenate([np.arange(n) for n in lengths]),
            np.repeat(keep, lengths),
            render_batch,
            final.params.get("table_rgb"),
        )
        starts = np.cumsum(lengths) - lengths
        for b, n, s in zip(keep.tolist(), lengths.tolist(), starts.tolist()):
            instr = env.instructions[int(instr_ids[b])]
            ep = {
                "task": instr,
                "observation.state": traj_np["state"][:n, b].astype(np.float32),
                "action": traj_np["action"][:n, b].astype(np.float32),
                STAGE_KEY: traj_np["stage"][:n, b].astype(np.int64),
            }
            for v, cam in enumerate(env.cameras):
                ep[VIEW_KEYS[cam]] = frames[s : s + n, v]
            episodes.append(ep)
        if bar is not None:
            bar.update(len(keep))
    if bar is not None:
        bar.close()
    return episodes, (successes, attempts)


def dataset_yaml(out: Path, task_dirs: dict[str, Path]) -> dict:
    views = {f"image_{i + 1}": k for i, k in enumerate(VIEW_KEYS.values())}
    return {
        "max_action_dim": 24,
        "max_state_dim": 24,
        "max_views": 3,
        "normalization_type": "bounds",
        "data_groups": {
            EMBODIMENT: {
                name: {"path": str(p.resolve()), "view_map": dict(views)}
                for name, p in task_dirs.items()
            }
        },
    }


def generate(
    tasks,
    episodes: int,
    out,
    seed: int = 0,
    batch: int = 32,
    image_size: int = 224,
    variant: str = "default",
    progress: bool = True,
    image_storage: str = "video",
    yaw: bool = False,
    action_noise: float = 0.0,
    privileged_state: bool = False,
    randomize_table: bool = False,
) -> dict:
    """Writes the datasets and the YAML; returns
    {task: (episodes kept, expert successes, attempts)}.

    image_storage 'video' (mp4 per camera, as LeRobot records) or 'parquet' (PNG cells in the data
    parquet: no PyAV needed to write or read). yaw: envs with the yaw action (5-dim action and
    state).
    action_noise: Gaussian std on the executed motion actions (`rollout_expert`).
    privileged_state: the state also holds the object's and goal's true positions
    (`TabletopEnv(privileged_state=True)`).
    randomize_table: each episode's table gets its own colour, never near the 'table_color'
    variant's (`evojax.envs.randomize`)."""
    if image_storage not in ("video", "parquet"):
        raise ValueError(f"image_storage must be 'video' or 'parquet', got {image_storage!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stats, dirs = {}, {}
    for i, name in enumerate(tasks):
        env = envs.make(
            name,
            variant=variant,
            image_size=image_size,
            yaw=yaw,
            privileged_state=privileged_state,
            randomize_table=randomize_table,
        )
        eps, (succ, attempts) = collect(
            env,
            episodes,
            seed=seed + 1000 * i,
            batch=batch,
            progress=progress,
            action_noise=action_noise,
        )
        d = out / name.replace("/", "__")
        write_lerobot_v30(
            d,
            eps,
            fps=CONTROL_HZ,
            episodes_per_file=max(1, min(len(eps), 50)),
            robot_type=EMBODIMENT,
            video_keys=None if image_storage == "video" else [],
            feature_names={STAGE_KEY: list(env.task.stage_names)},
        )
        dirs[name] = d
        stats[name] = (len(eps), succ, attempts)
    with open(out / "dataset.yaml", "w") as f:
        yaml.safe_dump(dataset_yaml(out, dirs), f, sort_keys=False)
    return stats


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--tasks",
        nargs="+",
        default=list(envs.TASKS),
        help=f"space- or comma-separated names from {envs.registry()}",
    )
    p.add_argument("--episodes", type=int, default=10, help="successful episodes per task")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=32, help="envs simulated together")
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument(
        "--image-storage",
        choices=["video", "parquet"],
        default="video",
        help="mp4 per camera, or PNG images in the data parquet (no PyAV needed)",
    )
    p.add_argument(
        "--yaw",
        action="store_true",
        help=(
            "yaw action: action (5,) [dx, dy, dz, dyaw, grip], state (5,) [hand xyz, yaw, opening]"
        ),
    )
    p.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="std of Gaussian noise on the executed motion actions; the dataset keeps the expert's "
        "clean actions, so it shows recoveries (DART noise injection)",
    )
    p.add_argument(
        "--privileged-state",
        action="store_true",
        help="append the simulator's truth to the state: the manipulated object's xyz and its "
        "goal's xy (evaluate with eval.py --privileged-state)",
    )
    p.add_argument(
        "--randomize-table",
        action="store_true",
        help="a table colour per episode (hue never within ±54° of the table_color variant's), so "
        "the policy learns to ignore it",
    )
    a = p.parse_args(argv)
    stats = generate(
        name_list(a.tasks),
        a.episodes,
        a.out,
        seed=a.seed,
        batch=a.batch,
        image_size=a.image_size,
        image_storage=a.image_storage,
        yaw=a.yaw,
        action_noise=a.action_noise,
        privileged_state=a.privileged_state,
        randomize_table=a.randomize_table,
    )
    for k, (n, succ, att) in stats.items():
        print(f"{k}: kept {n} episodes; expert succeeded in {succ} of {att} simulated")
    print(f"wrote {a.out}/dataset.yaml")


if __name__ == "__main__":
    main()
