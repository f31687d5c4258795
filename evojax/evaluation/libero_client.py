"""LIBERO (and LIBERO-Plus) evaluation with the reference client's settings,
over the reference protocol.

Per request (as the reference client): agentview and wrist images rendered at 448², rotated 180°,
plus a black third view; image_mask [1, 1, 0]; state = eef_pos (3) + axis-angle of eef_quat
(3) + gripper_qpos (2); action_mask = 7 ones. Sent as RGB, as the reference client does
(the server then swaps R/B, a reference quirk, docs/serving.md; `send_bgr=True` / --send-bgr fixes
it on the client side). Each episode: reset, the sampled init state, 10 dummy steps, then up to
steps[suite] // h requests, each executing the first h actions
(spatial 8, goal/object 15, libero_10 20; steps 220/300/280/520, x3 for LIBERO-Plus), gripper
a[6] > 0.5 -> -1 else +1; success when the env reports done.

  python -m evojax.evaluation.libero_client --server ws://127.0.0.1:9000 --suites libero_spatial
Needs the `libero` package (LIBERO's repo or `hf-libero`) with robosuite.
"""

from __future__ import annotations

import math
import os
import pathlib
import time

import numpy as np

from evojax.cli import add_execute_steps_arg, name_list
from evojax.evaluation.common import (
    client_parser,
    client_policy,
    parse_client_args,
    progress,
    save_video,
    write_json,
)

RESOLUTION = 448
DUMMY_STEPS = 10
DUMMY_ACTION = [0.0] * 7
ACTION_DIMS, ACTION_MASK_DIMS = 7, 24
MAX_STEPS = {"libero_spatial": 220, "libero_goal": 300, "libero_object": 280, "libero_10": 520}
EXECUTE_STEPS = {"libero_spatial": 8, "libero_goal": 15, "libero_object": 15, "libero_10": 20}
PLUS_STEP_FACTOR = 3  # LIBERO-Plus: 660 / 900 / 840 / 1560


def quat2axisangle(quat) -> np.ndarray:
    """(x, y, z, w) quaternion -> axis * angle (3,), w clipped to [-1, 1]; zeros at angle 0."""
    q = np.array(quat, np.float64)
    q[3] = min(max(q[3], -1.0), 1.0)
    den = math.sqrt(1.0 - q[3] * q[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(q[3]) / den


def build_request(
    obs: dict, prompt: str, size: int = RESOLUTION, send_bgr: bool = False, as_lists: bool = True
) -> dict:
    """The reference LIBERO request for one observation."""
    views = [
        np.ascontiguousarray(obs["agentview_image"][::-1, ::-1]),
        np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1]),
    ]
    if send_bgr:
        views = [np.ascontiguousarray(v[..., ::-1]) for v in views]
    views.append(np.zeros((size, size, 3), np.uint8))
    views = [v.astype(np.uint8) for v in views]
    state = np.concatenate(
        [obs["robot0_eef_pos"], quat2axisangle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"]]
    )
    return {
        "image": [v.tolist() for v in views] if as_lists else views,
        "state": state.tolist(),
        "prompt": prompt,
        "image_mask": [1, 1, 0],
        "action_mask": [1] * ACTION_DIMS + [0] * (ACTION_MASK_DIMS - ACTION_DIMS),
    }


def gripper_remap(action) -> list:
    """The reference's binarization: a[6] > 0.5 -> -1 (close), else +1; returns a[:7] as a list."""
    a = [float(x) for x in np.asarray(action)[:ACTION_DIMS]]
    a[6] = -1.0 if a[6] > 0.5 else 1.0
    return a


def suite_settings(
    suite: str, plus: bool = False, execute_steps: int | None = None
) -> tuple[int, int, int]:
    """-> (actions executed per chunk h, env step limit, number of requests = limit // h)."""
    base = suite[len("libero_plus_") :] if suite.startswith("libero_plus_") else suite
    base = base if base.startswith("libero_") else "libero_" + base
    if base not in MAX_STEPS:
        raise ValueError(f"unknown LIBERO suite {suite!r} (have {sorted(MAX_STEPS)})")
    h = execute_steps or EXECUTE_STEPS[base]
    limit = MAX_STEPS[base] * (PLUS_STEP_FACTOR if plus else 1)
    return h, limit, limit // h


def libero_api():
    """(benchmark dict, env factory(task, resolution, seed)) from the installed `libero` package."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    def make_env(task, resolution, seed):
        bddl = pathlib.Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
        env = OffScreenRenderEnv(
            bddl_file_name=str(bddl), camera_heights=resolution, camera_widths=resolution
        )
        env.seed(seed)
        return env

    return benchmark.get_benchmark_dict(), make_env


def run_episode(
    env,
    init_state,
    policy,
    prompt: str,
    execute_steps: int,
    max_requests: int,
    seed: int,
    send_bgr: bool = False,
    record: bool = False,
    as_lists: bool = True,
) -> dict:
    env.seed(seed)
    env.reset()
    obs = env.set_init_state(init_state)
    for _ in range(DUMMY_STEPS):
        obs, _, _, _ = env.step(DUMMY_ACTION)
    frames, success, requests, steps = [], False, 0, 0
    for _ in range(max_requests):
        chunk = np.asarray(policy(build_request(obs, prompt, send_bgr=send_bgr, as_lists=as_lists)))
        requests += 1
        if chunk.ndim != 2 or chunk.shape[0] < execute_steps or chunk.shape[1] < ACTION_DIMS:
            raise RuntimeError(
                f"policy returned shape {chunk.shape}, need >= ({execute_steps}, {ACTION_DIMS})"
            )
        for a in chunk[:execute_steps]:
            obs, _, done, _ = env.step(gripper_remap(a))
            steps += 1
            if record:
                frames.append(
                    np.hstack(
                        [
                            np.rot90(obs["agentview_image"], 2),
                            np.rot90(obs["robot0_eye_in_hand_image"], 2),
                        ]
                    )
                )
            if done:
                success = True
                break
        if success:
            break
    out = {"success": success, "steps": steps, "requests": requests}
    if record:
        out["frames"] = frames
    return out


def evaluate(
    policy,
    suites=("libero_spatial",),
    episodes: int = 10,
    seed: int = 23,
    plus: bool = False,
    execute_steps: int | None = None,
    task_indices=None,
    api=None,
    send_bgr: bool = False,
    video_dir: str | None = None,
    show_progress: bool = True,
    as_lists: bool = True,
    log=print,
) -> dict:
    """-> {suite: {per_task: {name: rate}, success_rate, episodes}};
    init states sampled as the reference."""
    bench, make_env = api or libero_api()
    results = {}
    for suite in suites:
        h, limit, max_requests = suite_settings(suite, plus, execute_steps)
        ts = bench[suite]()
        ids = list(range(ts.n_tasks)) if task_indices is None else list(task_indices)
        per_task, records = {}, []
        for tid in progress(ids, f"[{suite}] tasks", show_progress):
            task = ts.get_task(tid)
            init_states = ts.get_task_init_states(tid)
            env = make_env(task, RESOLUTION, seed)
            n = min(episodes, len(init_states))
            picks = np.random.RandomState(seed).choice(len(init_states), n, replace=False)
            wins = []
            for ep in range(n):
                t0 = time.perf_counter()
                r = run_episode(
                    env,
                    init_states[picks[ep]],
                    policy,
                    str(task.language),
                    h,
                    max_requests,
                    seed,
                    send_bgr,
                    video_dir is not None,
                    as_lists,
                )
                frames = r.pop("frames", None)
                if video_dir is not None:
                    save_video(
                        frames, os.path.join(video_dir, suite, f"task{tid + 1}_episode{ep + 1}.mp4")
                    )
                r.update(
                    task=tid,
                    episode=ep,
                    init_state=int(picks[ep]),
                    seconds=time.perf_counter() - t0,
                )
                records.append(r)
                wins.append(r["success"])
            if hasattr(env, "close"):
                env.close()
            per_task[str(task.language)] = float(np.mean(wins)) if wins else float("nan")
            log(f"[{suite}] task {tid + 1}: {sum(wins)}/{n} success")
        total = [r["success"] for r in records]
        results[suite] = {
            "per_task": per_task,
            "success_rate": float(np.mean(total)) if total else float("nan"),
            "episodes": len(total),
            "execute_steps": h,
            "step_limit": limit,
            "records": records,
        }
    return results


def main(argv=None):
    p = client_parser(__doc__)
    p.add_argument(
        "--suites", nargs="+", default=["libero_spatial"], help="space- or comma-separated"
    )
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=23)
    add_execute_steps_arg(
        p, None, "actions executed per sampled chunk (default: the reference's per suite)"
    )
    p.add_argument("--plus", action="store_true", help="LIBERO-Plus step limits (x3)")
    p.add_argument("--task-indices", default=None, help="1-based ids/ranges, e.g. 1,3,5-7")
    p.add_argument(
        "--send-bgr", action="store_true", help="send BGR (undoes the server's swap quirk)"
    )
    a = parse_client_args(p, argv)
    ids = None
    if a.task_indices:
        ids = []
        for part in a.task_indices.split(","):
            lo, _, hi = part.partition("-")
            ids += list(range(int(lo) - 1, int(hi or lo)))
    policy = client_policy(a)
    res = evaluate(
        policy,
        name_list(a.suites),
        a.episodes,
        a.seed,
        a.plus,
        a.execute_steps,
        ids,
        send_bgr=a.send_bgr,
        video_dir=a.video_dir,
        show_progress=not a.no_progress,
        as_lists=a.server is not None,
    )
    for s, r in res.items():
        print(f"{s}: success {r['success_rate']:.3f} over {r['episodes']} episodes")
    write_json(a.out, res)
    return res


if __name__ == "__main__":
    main()
