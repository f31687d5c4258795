"""Meta-World MT50 episodes with the reference's client settings, over the reference protocol.

Per step of the policy (as the reference client): render camera `corner2` at 448², rotate 180°,
center-crop to 2/3, resize back to 448 (cv2 INTER_LINEAR), send as BGR with image_mask [1, 0, 0]
(two black 448² dummies), state = obs[:8] (`served_state`, layout 'reference'), action_mask =
4 ones; execute the first 17 actions of the chunk, a[:4] clipped to the action space; an episode
ends on success (info["success"]) or after 400 env steps. Results: success rate per task, per
difficulty split (easy / medium / hard / very hard, the grouping of Seo et al. 2022 that the Evo
papers report) and overall.

--state-layout goal serves obs[:8] + obs[36:39] instead (11 values: Meta-World's observed goal,
which pick-place and push need and which neither obs[:8] nor the picture shows); a checkpoint
trained on demonstrations of one layout must be evaluated with the same one (`check_state_width`).

Library code: the request layout, `MetaWorldTaskEnvs`, `run_episode` and the sequential
`evaluate` (one process, any request policy). The command line is `metaworld_eval`
(`python -m evojax.evaluation.metaworld_eval` or `eval.py --suite=metaworld`), which runs these
episodes in parallel workers. Needs the `metaworld` package (3.x, gymnasium API; 2.x also
handled) and a MuJoCo GL backend (MUJOCO_GL=egl by default).
"""

from __future__ import annotations

import atexit
import dataclasses
import os
import time

import cv2
import numpy as np

from evojax.data import normalize as nz
from evojax.evaluation.common import progress, save_video
from evojax.evaluation.metaworld_compat import fix_mocap_weld_reset

IMAGE_SIZE = 448
CAMERA = "corner2"
CROP_FRACTION = 2.0 / 3.0
STATE_DIMS = 8  # the reference's state: obs[:8]
ACTION_DIMS = 4
EXECUTE_STEPS = 17  # the reference client executes 17 actions of each chunk
MAX_STEPS = 400
NUM_VIEWS, ACTION_MASK_DIMS = 3, 24
VARIATIONS_PER_SEED = 50  # goal variations metaworld.MT1 draws per seed (its train_tasks)

# The state the client serves (and metaworld_demos records), by layout: indices into Meta-World's
# (39,) observation = hand xyz, gripper opening, object 1 xyz + quaternion (w first), object 2 xyz +
# quaternion, the same 18 values of the previous step, then the goal xyz (obs[36:39], the env's
# `_target_pos`; MT1 envs observe it). 'reference': obs[:8], as the reference client sends;
# 'goal': obs[:8] + the goal.
_REFERENCE_NAMES = (
    "hand_x",
    "hand_y",
    "hand_z",
    "gripper_opening",
    "obj_x",
    "obj_y",
    "obj_z",
    "obj_quat_w",
)
STATE_LAYOUTS = {
    "reference": tuple(range(STATE_DIMS)),
    "goal": tuple(range(STATE_DIMS)) + (36, 37, 38),
}
STATE_NAMES = {
    "reference": _REFERENCE_NAMES,
    "goal": _REFERENCE_NAMES + ("goal_x", "goal_y", "goal_z"),
}
DEFAULT_STATE_LAYOUT = "reference"
_LAYOUT_TEXT = {"reference": "obs[:8]", "goal": "obs[:8] + obs[36:39]"}


def state_layout_indices(layout: str) -> tuple[int, ...]:
    """The observation indices of `layout` (a STATE_LAYOUTS key); ValueError naming the choices."""
    if layout not in STATE_LAYOUTS:
        raise ValueError(f"unknown state layout {layout!r} (choose from {sorted(STATE_LAYOUTS)})")
    return STATE_LAYOUTS[layout]


def state_width(layout: str) -> int:
    """How many values `layout` serves (reference 8, goal 11)."""
    return len(state_layout_indices(layout))


def describe_state_layout(layout: str) -> str:
    """-> e.g. "'goal' (obs[:8] + obs[36:39], 11 values)"."""
    width = state_width(layout)
    return f"{layout!r} ({_LAYOUT_TEXT[layout]}, {width} values)"


def served_state(obs, layout: str = DEFAULT_STATE_LAYOUT, dtype=np.float64) -> np.ndarray:
    """Meta-World's (39,) observation -> the state served / recorded under `layout`."""
    idx = state_layout_indices(layout)
    obs = np.asarray(obs, dtype).reshape(-1)
    if obs.shape[0] <= max(idx):
        raise ValueError(
            f"state layout {layout!r} reads obs[{max(idx)}], the observation has {obs.shape[0]} "
            "values"
        )
    return obs[list(idx)]


def add_state_layout_arg(parser) -> None:
    """--state-layout (STATE_LAYOUTS): demonstrations and evaluation share it."""
    parser.add_argument(
        "--state-layout",
        choices=sorted(STATE_LAYOUTS),
        default=DEFAULT_STATE_LAYOUT,
        help="the state served / recorded: reference = obs[:8] (as the reference client); goal = "
        "obs[:8] + obs[36:39], Meta-World's observed goal (11 values). Use the demonstrations' "
        "layout for evaluation (a --checkpoint's norm stats are checked against it)",
    )


def checkpoint_state_width(checkpoint: str, embodiment: str | None = None) -> int | None:
    """How many state values `checkpoint`'s norm stats normalize (what its demonstrations
    recorded), for `embodiment` (None: the only one, as the server picks); None without norm
    stats."""
    # lazy: evojax.checkpoint imports jax and orbax; the Meta-World worker processes stay jax-free
    from evojax.checkpoint import load_norm_stats

    stats = load_norm_stats(checkpoint)
    if stats is None:
        return None
    _, arm = nz.select_embodiment(stats, embodiment)
    return int(min(np.size(arm[nz.STATE][k]) for k in ("min", "max")))


def check_state_width(checkpoint: str, layout: str, embodiment: str | None = None) -> None:
    """ValueError when `checkpoint`'s norm stats cover another number of state values than
    `layout` serves (demonstrations recorded with another --state-layout); no check without norm
    stats."""
    width, want = checkpoint_state_width(checkpoint, embodiment), state_width(layout)
    if width is None or width == want:
        return
    match = [k for k in sorted(STATE_LAYOUTS) if state_width(k) == width]
    hint = (
        f"its demonstrations used --state-layout {match[0]}: pass --state-layout {match[0]}"
        if match
        else "no state layout has that width"
    )
    raise ValueError(
        f"state layout mismatch: checkpoint {checkpoint} normalizes {width} state values (its "
        f"norm stats), but --state-layout {layout} serves {want} ({_LAYOUT_TEXT[layout]}); {hint}"
    )


DIFFICULTY = {
    "easy": [
        "button-press",
        "button-press-topdown",
        "button-press-topdown-wall",
        "button-press-wall",
        "coffee-button",
        "dial-turn",
        "door-close",
        "door-lock",
        "door-open",
        "door-unlock",
        "drawer-close",
        "drawer-open",
        "faucet-close",
        "faucet-open",
        "handle-press",
        "handle-press-side",
        "handle-pull",
        "handle-pull-side",
        "lever-pull",
        "plate-slide",
        "plate-slide-back",
        "plate-slide-back-side",
        "plate-slide-side",
        "reach",
        "reach-wall",
        "window-close",
        "window-open",
        "peg-unplug-side",
    ],
    "medium": [
        "basketball",
        "bin-picking",
        "box-close",
        "coffee-pull",
        "coffee-push",
        "hammer",
        "peg-insert-side",
        "push-wall",
        "soccer",
        "sweep",
        "sweep-into",
    ],
    "hard": ["assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back"],
    "very_hard": ["shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall"],
}
MT50 = tuple(sorted(t for ts in DIFFICULTY.values() for t in ts))
TASK_DIFFICULTY = {t: d for d, ts in DIFFICULTY.items() for t in ts}


def base_name(task: str) -> str:
    """'push-v3' -> 'push'."""
    for suf in ("-v3", "-v2"):
        if task.endswith(suf):
            return task[: -len(suf)]
    return task


def task_prompt(task: str) -> str:
    """The instruction sent for a task: its name in words ('button-press-topdown' ->
    'button press topdown')."""
    return base_name(task).replace("-", " ")


def reference_view(
    rgb: np.ndarray, size: int = IMAGE_SIZE, crop: float = CROP_FRACTION
) -> np.ndarray:
    """Rendered RGB (H, W, 3) -> RGB (size, size, 3): rotate 180°, center-crop `crop`, cv2
    INTER_LINEAR resize (the picture the reference client sends, before its BGR conversion)."""
    img = np.ascontiguousarray(rgb[::-1, ::-1])
    h, w = img.shape[:2]
    ch, cw = int(round(h * crop)), int(round(w * crop))
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    img = np.ascontiguousarray(img[y0 : y0 + ch, x0 : x0 + cw])
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR)


def preprocess_frame(
    rgb: np.ndarray, size: int = IMAGE_SIZE, crop: float = CROP_FRACTION
) -> np.ndarray:
    """Rendered RGB (H, W, 3) -> BGR (size, size, 3): `reference_view`, then RGB -> BGR."""
    return cv2.cvtColor(reference_view(rgb, size, crop), cv2.COLOR_RGB2BGR)


def build_request(
    frame_rgb: np.ndarray,
    obs: np.ndarray,
    prompt: str,
    as_lists: bool = True,
    image_size: int = IMAGE_SIZE,
    state_layout: str = DEFAULT_STATE_LAYOUT,
) -> dict:
    """The reference request for one Meta-World step (nested lists, as its client sends them); its
    three views are image_size² (the reference: 448), its state
    `served_state(obs, state_layout)`."""
    img = preprocess_frame(frame_rgb, image_size)
    black = np.zeros((image_size, image_size, 3), np.uint8)
    images = [img, black, black]
    state = served_state(obs, state_layout)
    return {
        "image": [i.tolist() for i in images] if as_lists else images,
        "state": state.tolist(),
        "prompt": prompt,
        "image_mask": [1, 0, 0],
        "action_mask": [1] * ACTION_DIMS + [0] * (ACTION_MASK_DIMS - ACTION_DIMS),
    }


# ------------------------------------------------------------------------------------------ env API


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """Offscreen-render quality of the Meta-World scenes; None keeps the scene's own value (its XML:
    `<quality shadowsize="4096" offsamples="4"/>`), so the default renders as the reference does.

    shadow_size: side of the shadow map that each shadow-casting light renders every frame (0: no
    shadows); multisamples: MSAA samples of the offscreen buffer (0: none). Both change the
    pictures, so demonstrations and evaluation must use the same settings."""

    shadow_size: int | None = None
    multisamples: int | None = None

    def __post_init__(self):
        for name in ("shadow_size", "multisamples"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 0):
                raise ValueError(f"RenderSettings.{name} must be None or an int >= 0, got {v!r}")

    def apply(self, model) -> None:
        """Writes the settings into `model.vis.quality` (a MjModel); must run before the env's
        first render, which builds the GL context from these values."""
        if self.shadow_size is not None:
            model.vis.quality.shadowsize = self.shadow_size
        if self.multisamples is not None:
            model.vis.quality.offsamples = self.multisamples

    def describe(self) -> str:
        """'shadow map 4096 (scene), MSAA 4 (scene)' or the values set."""
        shadow = "4096 (scene)" if self.shadow_size is None else str(self.shadow_size)
        msaa = "4 (scene)" if self.multisamples is None else str(self.multisamples)
        return f"shadow map {shadow}, MSAA {msaa}"


def add_render_args(parser) -> None:
    """--shadow-size, --multisamples (RenderSettings): demonstrations and evaluation share them."""
    parser.add_argument(
        "--shadow-size",
        type=int,
        default=None,
        help="shadow map side (default: the scene's 4096, as the reference; 0: no shadows). "
        "Changes the pictures: use the same value for demonstrations and evaluation",
    )
    parser.add_argument(
        "--multisamples",
        type=int,
        default=None,
        help="offscreen MSAA samples (default: the scene's 4, as the reference; 0: none)",
    )


def render_settings(args) -> RenderSettings:
    """RenderSettings from the parsed add_render_args flags."""
    return RenderSettings(args.shadow_size, args.multisamples)


def _reset(env):
    out = env.reset()
    return out[0] if isinstance(out, tuple) else out


def _step(env, action):
    out = env.step(action)
    if len(out) == 5:
        obs, reward, terminated, truncated, info = out
        return obs, reward, bool(terminated or truncated), info
    obs, reward, done, info = out
    return obs, reward, bool(done), info


def _render(env):
    img = env.render()
    if img is None:
        raise RuntimeError(
            "env.render() returned None (create the env with render_mode='rgb_array')"
        )
    return np.asarray(img)


_AT_EXIT: list = []  # close functions close_at_exit registered in this process


def close_at_exit(close) -> None:
    """Runs `close` (freeing this process's renderers) at interpreter exit, before MuJoCo's EGL
    module terminates its display; registers it once. Call it after the first frame: `mujoco.egl`
    registers its eglTerminate when it creates its first context, and atexit runs the callbacks
    registered last first."""
    if close not in _AT_EXIT:
        _AT_EXIT.append(close)
        atexit.register(close)


INSTALL_HINT = (
    "pip install --no-deps -r requirements/metaworld.txt (metaworld 3.1.1 pins mujoco 3.3.0, which "
    "would replace evojax's mujoco; `make test` installs it this way)"
)


def require_metaworld():
    """The `metaworld` module, or an ImportError that says how to install it."""
    try:
        import metaworld
    except ImportError as e:
        raise ImportError(f"Meta-World is not installed: {INSTALL_HINT}") from e
    return metaworld


def full_task_name(task: str) -> str:
    """'push' -> the installed metaworld's name ('push-v3' on 3.x, 'push-v2' on 2.x)."""
    require_metaworld()
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS as envs

        suffix = "-v3"
    except ImportError:
        from metaworld.envs.mujoco.env_dict import ALL_V2_ENVIRONMENTS as envs

        suffix = "-v2"
    name = base_name(task) + suffix
    if name not in envs:
        raise ValueError(f"unknown Meta-World task {task!r} (have {sorted(envs)[:5]}...)")
    return name


class MetaWorldTaskEnvs:
    """One env per task (cached), rendering `camera` at size² unless render=False.

    Episode `ep` gets goal variation ep % 50 of `metaworld.MT1(task, seed=seed + ep // 50)`, so
    every episode index has its own variation and different `seed`s give disjoint ones
    (demonstrations are recorded at another seed than evaluation uses). The MuJoCo compatibility fix
    (`metaworld_compat.fix_mocap_weld_reset`) is applied before the first env is built; each env's
    model gets `settings` (RenderSettings, default the scene's own) before it first renders."""

    def __init__(
        self,
        seed: int = 0,
        size: int = IMAGE_SIZE,
        camera: str = CAMERA,
        render: bool = True,
        settings: RenderSettings | None = None,
    ):
        os.environ.setdefault("MUJOCO_GL", "egl")
        self.seed, self.size, self.camera, self.render = seed, size, camera, render
        self.settings = settings or RenderSettings()
        self._envs: dict = {}
        self._variations: dict = {}

    def _benchmark(self, name: str, episode: int):
        """The cached `metaworld.MT1(name, seed)` that holds episode `episode`'s variation."""
        metaworld = require_metaworld()
        key = (name, self.seed + episode // VARIATIONS_PER_SEED)
        if key not in self._variations:
            self._variations[key] = metaworld.MT1(name, seed=key[1])
        return self._variations[key]

    def __call__(self, task: str, episode: int):
        fix_mocap_weld_reset()
        name = full_task_name(task)
        bench = self._benchmark(name, episode)
        tasks = bench.train_tasks
        variation = tasks[episode % VARIATIONS_PER_SEED % len(tasks)]
        if name not in self._envs:
            cls = bench.train_classes[name]
            kw = dict(
                render_mode="rgb_array", camera_name=self.camera, width=self.size, height=self.size
            )
            try:
                env = cls(**kw) if self.render else cls()
            except TypeError:  # metaworld 2.x
                env = cls()
                env.render_mode = "rgb_array" if self.render else None
            self.settings.apply(env.model)
            self._envs[name] = env
        env = self._envs[name]
        env.set_task(variation)
        return env

    def close(self):
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def run_episode(
    env,
    policy,
    prompt: str,
    max_steps: int = MAX_STEPS,
    execute_steps: int = EXECUTE_STEPS,
    record: bool = False,
    as_lists: bool = True,
    image_size: int = IMAGE_SIZE,
    state_layout: str = DEFAULT_STATE_LAYOUT,
) -> dict:
    """One episode -> {success, steps, requests, frames?}; requests carry image_size² views and the
    `state_layout` state."""
    obs = _reset(env)
    low, high = env.action_space.low, env.action_space.high
    steps, requests, success, done, frames = 0, 0, False, False, []
    while steps < max_steps and not success and not done:
        frame = _render(env)
        if record:
            frames.append(np.ascontiguousarray(frame[::-1, ::-1]))
        request = build_request(frame, obs, prompt, as_lists, image_size, state_layout)
        chunk = np.asarray(policy(request))
        requests += 1
        if chunk.ndim != 2 or chunk.shape[0] < execute_steps or chunk.shape[1] < ACTION_DIMS:
            raise RuntimeError(
                f"policy returned shape {chunk.shape}, need >= ({execute_steps}, {ACTION_DIMS})"
            )
        for a in chunk[:execute_steps]:
            action = np.clip(a[:ACTION_DIMS], low, high).astype(np.float32)
            obs, _, done, info = _step(env, action)
            steps += 1
            success = float(info.get("success", 0.0)) > 0.0
            if success or done or steps >= max_steps:
                break
    out = {"success": success, "steps": steps, "requests": requests}
    if record:
        out["frames"] = frames
    return out


def summarize(per_task: dict) -> dict:
    """{task: [bool, ...]} -> success rates per task, per difficulty split and overall."""
    tasks = {t: float(np.mean(v)) for t, v in per_task.items() if v}
    splits = {}
    for d in DIFFICULTY:
        vals = [tasks[t] for t in tasks if TASK_DIFFICULTY.get(base_name(t)) == d]
        if vals:
            splits[d] = float(np.mean(vals))
    overall = float(np.mean(list(tasks.values()))) if tasks else float("nan")
    return {
        "per_task": tasks,
        "per_difficulty": splits,
        "overall": overall,
        "episodes": int(sum(len(v) for v in per_task.values())),
    }


def evaluate(
    policy,
    tasks=MT50,
    episodes: int = 10,
    env_factory=None,
    max_steps: int = MAX_STEPS,
    execute_steps: int = EXECUTE_STEPS,
    video_dir: str | None = None,
    show_progress: bool = True,
    as_lists: bool = True,
    log=print,
    state_layout: str = DEFAULT_STATE_LAYOUT,
) -> dict:
    """Runs `episodes` per task -> `summarize` plus per-episode records and the state layout."""
    env_factory = env_factory or MetaWorldTaskEnvs()
    per_task, records = {}, []
    for task in progress(list(tasks), "Meta-World tasks", show_progress):
        per_task[task] = []
        for ep in range(episodes):
            env = env_factory(task, ep)
            t0 = time.perf_counter()
            r = run_episode(
                env,
                policy,
                task_prompt(task),
                max_steps,
                execute_steps,
                record=video_dir is not None,
                as_lists=as_lists,
                state_layout=state_layout,
            )
            frames = r.pop("frames", None)
            if video_dir is not None:
                save_video(frames, os.path.join(video_dir, f"{base_name(task)}_ep{ep}.mp4"))
            r.update(task=task, episode=ep, seconds=time.perf_counter() - t0)
            records.append(r)
            per_task[task].append(r["success"])
        log(f"{task}: {sum(per_task[task])}/{episodes} success")
    if hasattr(env_factory, "close"):
        env_factory.close()
    out = summarize(per_task)
    out["state_layout"] = state_layout
    out["records"] = records
    return out
