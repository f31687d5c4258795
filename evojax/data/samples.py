"""Training samples exactly as the reference builds them, as a random-access source.

Episode of N rows -> N + 1 windows i = 0..N (the reference appends H copies of the last row):
  state   = row min(i, N-1);  actions = rows min(i..i+H-1, N-1) (the end repeats the last action,
  which stays unmasked);  prompt = task of row min(i, N-1)'s task_index;
  frame time = its timestamp.
Views: the dataset's view_map cameras in order (each must exist in the dataset unless
allow_missing_cameras; a camera the dataset lacks is skipped and later views shift forward); real
views first, then black views; image_mask = [True]*n_real + [False]*rest.
State/action are normalized with the embodiment's stats, THEN zero-padded to max dims with masks.

`SampleSource(cfg, norm_stats, horizon)[k]` -> dict:
  images uint8 (V, S, S, 3) (S = image_size; frames of another size are PIL-bicubic resized, as the
  reference's Resize), image_mask bool (V,), prompt str, state float32 (Ds_max,), state_mask bool,
  actions float32 (H, Da_max), action_mask bool (H, Da_max), embodiment_id int32 (), index int32 ()
  (the global sample index, for bookkeeping).

Held-out episodes: with `holdout_episodes=N` the last N episodes (by episode index) of each dataset
are held out; `split='train'` indexes the others, `split='holdout'` only those, 'all' (default)
every episode. `stage_name(k)` is the task stage of window k's state row, from a dataset's optional
`stage` column (`evojax.data.lerobot.STAGE_KEY`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from PIL import Image

from evojax.data.dataset_config import DataConfig, DatasetSpec, check_cameras
from evojax.data.lerobot import (
    STAGE_KEY,
    DataError,
    Episode,
    FrameDecoder,
    LeRobotDataset,
    probe_video,
)
from evojax.data.normalize import ACTION, STATE, normalize, pad_last

log = logging.getLogger(__name__)

SPLITS = ("all", "train", "holdout")


@dataclass
class _Ep:
    """An indexed episode: its arrays (held in memory) and where its frames live."""

    ds: int  # index into SampleSource.datasets
    ep: Episode
    state: np.ndarray  # (N, Ds) float32, normalized and padded: (N, Ds_max)
    state_mask: np.ndarray  # (Ds_max,)
    action: np.ndarray  # (N, Da_max) normalized, padded
    action_mask: np.ndarray  # (Da_max,)
    timestamp: np.ndarray  # (N,) float64
    prompts: list[str]  # per row
    embodiment_id: int
    stage: np.ndarray | None = None  # (N,) int64 into the dataset's stage names (if it has them)


class SampleSource:
    """Random-access windows over every dataset of a config
    (grain-compatible: __len__, __getitem__).

    Bad episodes (unreadable or missing parquet columns or files, dims above the maximum, fewer rows
    than the metadata says, non-finite values, state/action outside the dataset's recorded stats
    bounds, missing or unreadable video) raise DataError at construction (a view_map camera the
    dataset lacks: ConfigError, see `check_cameras`); with `skip_bad_episodes` they are logged,
    listed in `bad_episodes` and left out. A row whose task_index has no task (or an empty one)
    gets the empty prompt, as the reference's dataset does: counted per dataset in
    `empty_prompts` and warned about once per dataset; with `strict_prompts` it is a bad episode
    instead. At sample time a failing frame raises, or with skip_bad_episodes returns None
    (dropped by the loader) and is counted in `runtime_skipped` (per process).
    """

    def __init__(
        self,
        cfg: DataConfig,
        norm_stats: Mapping,
        horizon: int = 50,
        *,
        image_size: int | None = 448,
        skip_bad_episodes: bool = False,
        decoder_cache: int = 16,
        tolerance_s: float = 1e-4,
        probe_videos: bool = True,
        cache_frames: bool = False,
        strict_prompts: bool = False,
        allow_missing_cameras: bool = False,
        holdout_episodes: int = 0,
        split: str = "all",
    ):
        if horizon <= 0:
            raise ValueError(f"horizon: expected a positive int, got {horizon}")
        if split not in SPLITS:
            raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
        if int(holdout_episodes) != holdout_episodes or holdout_episodes < 0:
            raise ValueError(f"holdout_episodes: expected an int >= 0, got {holdout_episodes!r}")
        if split == "holdout" and not holdout_episodes:
            raise ValueError("split='holdout' needs holdout_episodes > 0")
        self.split, self.holdout_episodes = split, int(holdout_episodes)
        self.cfg, self.horizon, self.image_size = cfg, int(horizon), image_size
        self.skip_bad_episodes = skip_bad_episodes
        self.strict_prompts = bool(strict_prompts)
        self.empty_prompts: dict[str, int] = {}  # dataset path -> rows given the empty prompt
        self.cache_frames = bool(cache_frames)
        self._frames: dict[tuple[int, str], np.ndarray] = {}
        self._decoder_args = (int(decoder_cache), float(tolerance_s))
        self._local = threading.local()
        self.bad_episodes: list[tuple[str, int, str]] = []
        self.runtime_skipped = 0
        self.datasets: list[tuple[DatasetSpec, LeRobotDataset]] = []
        self.episodes: list[_Ep] = []
        for spec in cfg.datasets:
            if spec.embodiment not in norm_stats:
                raise KeyError(
                    f"norm stats have no embodiment {spec.embodiment!r} (have {sorted(norm_stats)})"
                )
            ds = LeRobotDataset(spec.path)
            ds.require_features(spec.state_key, spec.action_key)
            check_cameras(spec, ds.video_keys + ds.image_keys, allow_missing_cameras)
            self.datasets.append((spec, ds))
            durations: dict[str, float] = {}
            for ep in self._split_episodes(spec, ds):
                try:
                    self.episodes.append(
                        self._index_episode(
                            len(self.datasets) - 1,
                            spec,
                            ds,
                            ep,
                            norm_stats,
                            durations if probe_videos else None,
                        )
                    )
                    empty = sum(1 for p in self.episodes[-1].prompts if not p)
                    if empty:
                        key = str(spec.path)
                        self.empty_prompts[key] = self.empty_prompts.get(key, 0) + empty
                except DataError as err:
                    if not skip_bad_episodes:
                        raise
                    log.warning("skipping bad episode: %s", err)
                    self.bad_episodes.append((str(spec.path), ep.index, str(err)))
            if self.empty_prompts.get(str(spec.path)):
                log.warning(
                    "%s: %d row(s) have a task_index without a task; they get the empty "
                    "prompt, as in the reference (strict_prompts=True rejects them)",
                    spec.path,
                    self.empty_prompts[str(spec.path)],
                )
        if not self.episodes:
            raise ValueError("no usable episodes in the config's datasets")
        counts = np.asarray([len(e.timestamp) + 1 for e in self.episodes], np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)])

    def _split_episodes(self, spec: DatasetSpec, ds: LeRobotDataset) -> list[Episode]:
        """The episodes of `ds` in this source's split."""
        n = self.holdout_episodes
        if self.split == "all" or n == 0:
            return list(ds.episodes)
        if n >= len(ds.episodes) and self.split == "train":
            raise ValueError(
                f"{spec.path}: holdout_episodes={n} holds out all of its {len(ds.episodes)} "
                "episodes, leaving none to train on"
            )
        held = set(sorted(ep.index for ep in ds.episodes)[::-1][:n])
        return [ep for ep in ds.episodes if (ep.index in held) == (self.split == "holdout")]

    def __getstate__(self):
        d = dict(self.__dict__)
        d.pop("_local")
        d["_frames"] = {}  # each worker process fills its own cache
        return d

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._local = threading.local()

    @property
    def decoder(self) -> FrameDecoder:
        """This thread's FrameDecoder (PyAV containers are not thread-safe)."""
        dec = getattr(self._local, "decoder", None)
        if dec is None:
            dec = self._local.decoder = FrameDecoder(*self._decoder_args)
        return dec

    def _index_episode(
        self, di, spec, ds: LeRobotDataset, ep: Episode, norm_stats, durations
    ) -> _Ep:
        keys = [spec.state_key, spec.action_key, "timestamp", "task_index"]
        has_stage = STAGE_KEY in ds.features
        cols = ds.read_episode_columns(ep, keys + [STAGE_KEY] * has_stage)
        n = ep.length
        if n < 1:
            raise DataError(ep.data_file, ep.index, "length", "empty episode")
        stage = None
        if has_stage:
            stage = cols[STAGE_KEY].astype(np.int64).reshape(n)
            names = ds.features[STAGE_KEY].get("names")
            if stage.min() < 0 or (names and stage.max() >= len(names)):
                raise DataError(
                    ep.data_file,
                    ep.index,
                    STAGE_KEY,
                    f"values in [{stage.min()}, {stage.max()}], info.json names {names}",
                )
        arrays = {}
        for feat, key, limit in (
            (STATE, spec.state_key, self.cfg.max_state_dim),
            (ACTION, spec.action_key, self.cfg.max_action_dim),
        ):
            x = cols[key].astype(np.float32).reshape(n, -1)
            if x.shape[1] > limit:
                raise DataError(ep.data_file, ep.index, key, f"{x.shape[1]} dims > maximum {limit}")
            if not np.all(np.isfinite(x)):
                raise DataError(ep.data_file, ep.index, key, "non-finite values")
            ds.check_recorded_bounds(ep, key, x)
            st = norm_stats[spec.embodiment][feat]
            if len(st["min"]) < x.shape[1]:
                raise DataError(
                    ep.data_file,
                    ep.index,
                    key,
                    f"{x.shape[1]} dims, norm stats of {spec.embodiment} have {len(st['min'])}",
                )
            x = normalize(x, st, self.cfg.normalization_type, f"{spec.embodiment}.{feat}")
            arrays[feat] = pad_last(x, limit, key)
        ts = cols["timestamp"].astype(np.float64).reshape(n)
        if not np.all(np.isfinite(ts)):
            raise DataError(ep.data_file, ep.index, "timestamp", "non-finite values")
        prompts = []
        for r, ti in enumerate(cols["task_index"].reshape(n)):
            task = ds.tasks.get(int(ti))
            if task is None or not task.strip():
                if self.strict_prompts:
                    raise DataError(
                        ep.data_file,
                        ep.index,
                        "task_index",
                        f"row {r}: task_index {int(ti)} has no task (strict_prompts)",
                    )
                task = ""
            prompts.append(task)
        for key in spec.views:
            if key in ep.videos:
                path, offset = ep.videos[key]
                if durations is not None:
                    if str(path) not in durations:
                        durations[str(path)] = probe_video(path, ep.index, key)
                    end = offset + ts[-1]
                    if durations[str(path)] + 1e-3 < end:
                        raise DataError(
                            path,
                            ep.index,
                            key,
                            f"video lasts {durations[str(path)]:.3f}s, "
                            f"episode needs a frame at {end:.3f}s (truncated?)",
                        )
                elif not path.exists():
                    raise DataError(path, ep.index, key, "video file not found")
        (s, sm), (a, am) = arrays[STATE], arrays[ACTION]
        eid = self.cfg.embodiment_id(spec.embodiment)
        return _Ep(di, ep, s, sm[0], a, am[0], ts, prompts, eid, stage)

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, k: int) -> tuple[int, int]:
        """Global sample index -> (indexed episode position, window start i in 0..N)."""
        if not 0 <= k < len(self):
            raise IndexError(f"sample {k} out of range [0, {len(self)})")
        j = int(np.searchsorted(self._starts, k, side="right") - 1)
        return j, int(k - self._starts[j])

    def stage_name(self, k: int) -> str | None:
        """The stage window k's state row is in: a name of its dataset's `stage` feature (the index
        as a str where info.json gives no names); None for a dataset without the column."""
        j, i = self.locate(k)
        e = self.episodes[j]
        if e.stage is None:
            return None
        v = int(e.stage[min(i, len(e.timestamp) - 1)])
        names = self.datasets[e.ds][1].features[STAGE_KEY].get("names")
        return str(names[v]) if names else str(v)

    def lowdim(self, k: int) -> dict:
        """The sample without images: state, masks, actions, prompt, embodiment_id, row."""
        j, i = self.locate(k)
        e = self.episodes[j]
        n = len(e.timestamp)
        row = min(i, n - 1)
        rows = np.minimum(np.arange(i, i + self.horizon), n - 1)
        return {
            "state": e.state[row],
            "state_mask": e.state_mask.copy(),
            "actions": e.action[rows],
            "action_mask": np.broadcast_to(
                e.action_mask, (self.horizon, e.action_mask.shape[0])
            ).copy(),
            "prompt": e.prompts[row],
            "embodiment_id": np.int32(e.embodiment_id),
            "index": np.int32(k),
            "_row": row,
            "_ep": j,
        }

    def _resize(self, img: np.ndarray) -> np.ndarray:
        s = self.image_size
        if s is None or img.shape[:2] == (s, s):
            return img
        return np.asarray(Image.fromarray(img).resize((s, s), Image.BICUBIC))

    def _frame(self, j: int, key: str, row: int) -> np.ndarray:
        e = self.episodes[j]
        ds = self.datasets[e.ds][1]
        if not self.cache_frames:
            return self._resize(ds.frame(e.ep, key, row, e.timestamp[row], self.decoder))
        cached = self._frames.get((j, key))
        if cached is None:  # decode the whole episode once (a race only decodes it twice)
            cached = np.stack(
                [
                    self._resize(ds.frame(e.ep, key, r, e.timestamp[r], self.decoder))
                    for r in range(len(e.timestamp))
                ]
            )
            self._frames[(j, key)] = cached
        return cached[row]

    def images(self, j: int, row: int) -> tuple[np.ndarray, np.ndarray]:
        """uint8 (V, S, S, 3) views and bool (V,) mask of indexed episode j at `row`.

        With `cache_frames` every episode's frames are decoded once and kept in memory
        (small datasets: N x V x S x S x 3 bytes), so later epochs do no video decoding."""
        e = self.episodes[j]
        spec, ds = self.datasets[e.ds]
        frames = [self._frame(j, key, row) for key in spec.views if ds.camera_available(key)]
        v = self.cfg.max_views
        if frames:
            shape = frames[0].shape
            for f, key in zip(frames, [k for k in spec.views if ds.camera_available(k)]):
                if f.shape != shape:
                    raise DataError(
                        ds.root,
                        e.ep.index,
                        key,
                        f"frame shape {f.shape} differs from {shape} (set image_size to resize)",
                    )
        else:
            s = self.image_size or 448
            shape = (s, s, 3)
        out = np.zeros((v, *shape), np.uint8)
        for q, f in enumerate(frames):
            out[q] = f
        mask = np.zeros(v, bool)
        mask[: len(frames)] = True
        return out, mask

    def __getitem__(self, k: int) -> dict | None:
        k = int(k)
        sample = self.lowdim(k)
        j, row = sample.pop("_ep"), sample.pop("_row")
        try:
            sample["images"], sample["image_mask"] = self.images(j, row)
        except DataError as err:
            if not self.skip_bad_episodes:
                raise
            self.runtime_skipped += 1
            log.warning("skipping sample %d: %s", k, err)
            return None
        return sample
