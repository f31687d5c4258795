"""Read LeRobot datasets, layouts v2.x (v2.0/v2.1) and v3.0, with pyarrow and PyAV.

- `LeRobotDataset(root)`: metadata (info.json, tasks, episodes), per-episode low-dimensional columns
  from parquet (`read_episode_columns`), and camera frames (`frame`): mp4 videos decoded with PyAV
  by seeking to the keyframe at or before the timestamp (not from the start), or images stored in
  the parquet (HF `Image` struct {bytes, path}).
- v2.x: one parquet per episode (`data_path` template with episode_chunk/episode_index), one mp4 per
  camera per episode; video time = the row's timestamp.
- v3.0: multi-episode parquet/mp4 files; meta/episodes/*.parquet gives each episode's files and its
  video offset `videos/<key>/from_timestamp`; video time = from_timestamp + the row's timestamp.
Every data problem raises `DataError` naming file, episode and field.

Parquet carries no checksum of the values here, so `check_recorded_bounds` compares an episode's
low-dim values with the bounds the dataset recorded when it was written: the episode's own min/max
(v2.1 meta/episodes_stats.jsonl, v3.0 meta/episodes `stats/<key>/{min,max}`), else the dataset's
(meta/stats.json). Values outside them by more than BOUNDS_TOLERANCE (of the feature's scale) mean
the file changed after its stats were recorded.
"""

from __future__ import annotations

import io
import json
import math
import os
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from evojax.data.video import DataError, FrameDecoder, probe_video  # noqa: F401 (re-exported)

BOUNDS_TOLERANCE = 1e-4  # relative to max(1, |min|, |max|) of each dimension
# Optional per-frame int64 column (datasets of evojax.envs.generate): the index, into its info.json
# feature's `names`, of the task stage the episode is working on at that frame (evojax.envs.stages).
STAGE_KEY = "stage"


@dataclass
class Episode:
    """One episode: its rows are `data_file` rows [row_start, row_start + length)."""

    index: int
    length: int
    tasks: list[str]
    data_file: Path
    row_start: int = 0
    # key -> (mp4, time offset s)
    videos: dict[str, tuple[Path, float]] = field(default_factory=dict)


def _read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(path, "-", what, "file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataError(path, "-", what, f"invalid JSON ({err})") from None


def _read_jsonl(path: Path, what: str) -> list[dict]:
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DataError(path, "-", what, "file not found") from None
    out = []
    for i, line in enumerate(lines):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise DataError(path, f"line {i + 1}", what, f"invalid JSON ({err})") from None
    return out


def read_parquet(path: Path, columns: Sequence[str] | None, episode="-") -> pa.Table:
    """pyarrow table of `columns`;
    a missing, corrupt or truncated file or a missing column -> DataError."""
    try:
        pf = pq.ParquetFile(path)
    except FileNotFoundError:
        raise DataError(path, episode, "*", "parquet file not found") from None
    except (pa.ArrowException, OSError) as err:
        raise DataError(path, episode, "*", f"corrupt or truncated parquet ({err})") from None
    names = pf.schema_arrow.names
    if columns is not None:
        for c in columns:
            if c not in names:
                raise DataError(path, episode, c, f"missing column (has {names})")
    try:
        return pf.read(columns=list(columns) if columns is not None else None)
    except (pa.ArrowException, OSError) as err:
        raise DataError(path, episode, "*", f"corrupt or truncated parquet ({err})") from None


def column_to_numpy(
    col: pa.ChunkedArray | pa.Array, dim: int | None, path, episode, name
) -> np.ndarray:
    """A scalar or (fixed-size) list column -> float/int numpy (N,) or (N, dim);
    nulls/bad lengths -> DataError."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if arr.null_count:
        raise DataError(path, episode, name, f"{arr.null_count} null values")
    t = arr.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        if pa.types.is_fixed_size_list(t):
            width = t.list_size
            values = arr.flatten()
        else:
            offsets = np.asarray(arr.offsets)
            lengths = np.diff(offsets)
            if len(lengths) and not np.all(lengths == lengths[0]):
                bad = int(np.flatnonzero(lengths != lengths[0])[0])
                raise DataError(
                    path,
                    episode,
                    name,
                    f"row {bad} has {lengths[bad]} values, row 0 has {lengths[0]}",
                )
            width = int(lengths[0]) if len(lengths) else (dim or 0)
            values = arr.flatten()
        if values.null_count:
            raise DataError(path, episode, name, f"{values.null_count} null values inside lists")
        if dim is not None and width != dim:
            raise DataError(
                path, episode, name, f"has {width} values per row, info.json says {dim}"
            )
        out = values.to_numpy(zero_copy_only=False).reshape(len(arr), width)
        return out
    if not (pa.types.is_floating(t) or pa.types.is_integer(t) or pa.types.is_boolean(t)):
        raise DataError(path, episode, name, f"unsupported column type {t}")
    out = arr.to_numpy(zero_copy_only=False)
    if dim is not None and dim != 1:
        raise DataError(path, episode, name, f"scalar column, info.json says {dim} values per row")
    return out


def decode_image_cell(cell, path, episode, name, root: Path) -> np.ndarray:
    """An HF Image cell {bytes, path} (or raw bytes) -> uint8 (H, W, 3) RGB."""
    if isinstance(cell, dict):
        data, rel = cell.get("bytes"), cell.get("path")
    else:
        data, rel = cell, None
    try:
        if data is not None:
            img = Image.open(io.BytesIO(data))
        elif rel:
            img = Image.open(root / rel if not Path(rel).is_absolute() else rel)
        else:
            raise DataError(path, episode, name, "image cell has neither bytes nor path")
        return np.asarray(img.convert("RGB"))
    except DataError:
        raise
    except (OSError, ValueError, SyntaxError) as err:
        raise DataError(path, episode, name, f"undecodable image ({err})") from None


def _check_fps(info_path: Path, fps) -> float:
    """info.json `fps`: a finite number > 0 (DataError naming the file and key otherwise)."""
    try:
        value = float(fps) if not isinstance(fps, bool) else math.nan
    except (TypeError, ValueError):
        value = math.nan
    if not math.isfinite(value) or value <= 0:
        raise DataError(
            info_path, "-", "fps", f"expected frames per second, a number > 0, got {fps!r}"
        )
    return value


def _is_shape(shape) -> bool:
    return (
        isinstance(shape, list)
        and bool(shape)
        and all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape)
    )


def _check_features(info_path: Path, features) -> dict:
    """info.json `features`: a map of feature maps; camera features (dtype video or image) have
    shape [height, width, channels] (3 positive ints, 1, 3 or 4 channels, on the axis its `names`
    call channels, else the last)."""
    if not isinstance(features, dict):
        raise DataError(
            info_path, "-", "features", f"expected a map of features, got {type(features).__name__}"
        )
    for key, f in features.items():
        if not isinstance(f, dict):
            raise DataError(info_path, "-", key, f"feature: expected a map, got {f!r}")
        if f.get("dtype") not in ("video", "image"):
            continue
        shape, names = f.get("shape"), f.get("names")
        axis = -1
        if isinstance(names, list) and len(names) == 3:
            axis = next((i for i, n in enumerate(names) if str(n).startswith("channel")), -1)
        if not (_is_shape(shape) and len(shape) == 3 and shape[axis] in (1, 3, 4)):
            raise DataError(
                info_path,
                "-",
                key,
                f"{f.get('dtype')} feature of shape {shape!r}: expected [height, width, channels], "
                "3 positive ints with 1, 3 or 4 channels",
            )
    return features


def _check_path_template(info_path: Path, key: str, template) -> None:
    """info.json `data_path` / `video_path`: a relative path template that stays inside the root."""
    if template is None:
        return
    if not isinstance(template, str):
        raise DataError(info_path, "-", key, f"expected a path template, got {template!r}")
    parts = PurePosixPath(template.replace("\\", "/")).parts
    if os.path.isabs(template) or template.startswith(("/", "\\")) or ".." in parts:
        raise DataError(
            info_path,
            "-",
            key,
            f"{template!r} leads outside the dataset root: it must be a path inside it "
            "(relative, without '..')",
        )


class LeRobotDataset:
    """A LeRobot dataset root (v2.x or v3.0): metadata, parquet columns and frames.

    Attributes: version ("v2.1", "v3.0", ...), fps, features (info.json), tasks {task_index: str},
    episodes [Episode], video_keys, image_keys.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        self.info = _read_json(info_path, "info.json")
        for k in ("codebase_version", "fps", "features", "data_path"):
            if k not in self.info:
                raise DataError(info_path, "-", k, "missing key")
        self.version = str(self.info["codebase_version"])
        self.fps = _check_fps(info_path, self.info["fps"])
        self.features: dict = _check_features(info_path, self.info["features"])
        for k in ("data_path", "video_path"):
            _check_path_template(info_path, k, self.info.get(k))
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") == "image"]
        # episode -> feature key -> (min, max) of its recorded per-episode stats
        self._episode_bounds: dict[int, dict[str, tuple[list, list]]] = {}
        self._episode_bounds_file = self.root / "meta" / "episodes_stats.jsonl"
        if self.version.startswith("v2."):
            self.tasks, self.episodes = self._load_v2()
        elif self.version.startswith("v3."):
            self.tasks, self.episodes = self._load_v3()
        else:
            raise DataError(
                info_path, "-", "codebase_version", f"unsupported version {self.version!r}"
            )
        self._check_inside_root(info_path)
        self._tables: OrderedDict[tuple, pa.Table] = OrderedDict()
        self._lock = threading.Lock()

    def _check_inside_root(self, info_path: Path) -> None:
        """Every episode's data and video paths (templates filled in, feature names included) lie
        inside the root, or DataError."""
        root = os.path.normpath(os.path.abspath(self.root))
        for ep in self.episodes:
            paths = [("data_path", ep.data_file)]
            paths += [("video_path", v[0]) for v in ep.videos.values()]
            for key, path in paths:
                rel = os.path.relpath(os.path.normpath(os.path.abspath(path)), root)
                if rel == os.pardir or rel.startswith(os.pardir + os.sep):
                    raise DataError(
                        info_path,
                        ep.index,
                        key,
                        f"{self.info.get(key)!r} leads to {path}, outside the dataset root {root}",
                    )

    def require_features(self, *keys: str) -> None:
        """DataError naming meta/info.json and the key unless each key is a feature of info.json
        with a shape of positive ints (the state and action columns a loader reads)."""
        info_path = self.root / "meta" / "info.json"
        for k in keys:
            f = self.features.get(k)
            if f is None:
                raise DataError(
                    info_path, "-", k, f"missing from features (has {sorted(self.features)})"
                )
            if not _is_shape(f.get("shape", [1])):
                raise DataError(
                    info_path, "-", k, f"shape {f.get('shape')!r}: expected a list of positive ints"
                )

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_tables"] = OrderedDict()
        d.pop("_lock")
        return d

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    # ---- metadata
    def feature_dim(self, key: str) -> int:
        """Values per row of a feature (product of its info.json shape)."""
        f = self.features.get(key)
        if f is None:
            raise DataError(
                self.root / "meta" / "info.json",
                "-",
                key,
                f"no such feature (has {list(self.features)})",
            )
        return int(np.prod(f.get("shape", [1])))

    def _load_v2(self):
        meta = self.root / "meta"
        if self._episode_bounds_file.exists():
            for rec in _read_jsonl(self._episode_bounds_file, "episodes_stats.jsonl"):
                self._episode_bounds[int(rec.get("episode_index", -1))] = {
                    k: (v["min"], v["max"])
                    for k, v in (rec.get("stats") or {}).items()
                    if isinstance(v, dict) and "min" in v and "max" in v
                }
        tasks = {}
        for rec in _read_jsonl(meta / "tasks.jsonl", "tasks.jsonl"):
            if "task_index" not in rec or "task" not in rec:
                raise DataError(meta / "tasks.jsonl", "-", "task_index/task", f"bad record {rec}")
            tasks[int(rec["task_index"])] = str(rec["task"])
        chunks = int(self.info.get("chunks_size", 1000))
        episodes = []
        for rec in _read_jsonl(meta / "episodes.jsonl", "episodes.jsonl"):
            for k in ("episode_index", "length"):
                if k not in rec:
                    raise DataError(
                        meta / "episodes.jsonl", rec.get("episode_index", "?"), k, "missing key"
                    )
            e = int(rec["episode_index"])
            loc = {"episode_chunk": e // chunks, "episode_index": e}
            videos = {}
            if self.video_keys:
                vp = self.info.get("video_path")
                if not vp:
                    raise DataError(
                        meta / "info.json", "-", "video_path", "missing with video features present"
                    )
                for k in self.video_keys:
                    videos[k] = (self.root / vp.format(video_key=k, **loc), 0.0)
            episodes.append(
                Episode(
                    e,
                    int(rec["length"]),
                    list(rec.get("tasks", [])),
                    self.root / self.info["data_path"].format(**loc),
                    0,
                    videos,
                )
            )
        return tasks, episodes

    def _load_v3(self):
        meta = self.root / "meta"
        tt = read_parquet(meta / "tasks.parquet", None)
        names = tt.column_names
        task_col = (
            "task"
            if "task" in names
            else ("__index_level_0__" if "__index_level_0__" in names else None)
        )
        if task_col is None or "task_index" not in names:
            raise DataError(
                meta / "tasks.parquet", "-", "task/task_index", f"missing column (has {names})"
            )
        tasks = {
            int(i): str(t)
            for i, t in zip(tt.column("task_index").to_pylist(), tt.column(task_col).to_pylist())
        }
        ep_files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files:
            raise DataError(meta / "episodes", "-", "*", "no episodes parquet files")
        need = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for k in self.video_keys:
            need += [
                f"videos/{k}/chunk_index",
                f"videos/{k}/file_index",
                f"videos/{k}/from_timestamp",
            ]
        rows = []
        for f in ep_files:
            t = read_parquet(f, None)
            for c in need:
                if c not in t.column_names:
                    raise DataError(f, "-", c, "missing column in meta/episodes")
            bounds = [
                c for c in t.column_names if c.startswith("stats/") and c.endswith(("/min", "/max"))
            ]
            keep = [c for c in need + ["tasks"] + bounds if c in t.column_names]
            rows += t.select(keep).to_pylist()
            self._episode_bounds_file = meta / "episodes"
        episodes = []
        for r in sorted(rows, key=lambda r: r["episode_index"]):
            e = int(r["episode_index"])
            keys = {
                c[len("stats/") : -len("/min")]
                for c in r
                if c.startswith("stats/") and c.endswith("/min")
            }
            lo_hi = {k: (r.get(f"stats/{k}/min"), r.get(f"stats/{k}/max")) for k in keys}
            self._episode_bounds[e] = {k: b for k, b in lo_hi.items() if None not in b}
            loc = {
                "chunk_index": int(r["data/chunk_index"]),
                "file_index": int(r["data/file_index"]),
            }
            videos = {}
            for k in self.video_keys:
                vloc = {
                    "chunk_index": int(r[f"videos/{k}/chunk_index"]),
                    "file_index": int(r[f"videos/{k}/file_index"]),
                }
                videos[k] = (
                    self.root / self.info["video_path"].format(video_key=k, **vloc),
                    float(r[f"videos/{k}/from_timestamp"]),
                )
            episodes.append(
                Episode(
                    e,
                    int(r["length"]),
                    list(r.get("tasks") or []),
                    self.root / self.info["data_path"].format(**loc),
                    -1,
                    videos,
                )
            )
        self._locate_rows(episodes)
        return tasks, episodes

    def _locate_rows(self, episodes: list[Episode]) -> None:
        """v3: each episode's first row in its data file, from the file's episode_index column."""
        by_file: dict[Path, list[Episode]] = {}
        for ep in episodes:
            by_file.setdefault(ep.data_file, []).append(ep)
        for path, eps in by_file.items():
            idx = column_to_numpy(
                read_parquet(path, ["episode_index"], eps[0].index).column("episode_index"),
                None,
                path,
                eps[0].index,
                "episode_index",
            )
            for ep in eps:
                rows = np.flatnonzero(idx == ep.index)
                if rows.size == 0:
                    raise DataError(
                        path, ep.index, "episode_index", "episode has no rows in its data file"
                    )
                if rows[-1] - rows[0] + 1 != rows.size:
                    raise DataError(
                        path, ep.index, "episode_index", "episode rows are not contiguous"
                    )
                if rows.size != ep.length:
                    raise DataError(
                        path,
                        ep.index,
                        "length",
                        f"{rows.size} rows, meta/episodes says {ep.length}",
                    )
                ep.row_start = int(rows[0])

    # ---- data
    def _table(self, path: Path, columns: tuple[str, ...], episode) -> pa.Table:
        key = (str(path), columns)
        with self._lock:
            t = self._tables.get(key)
            if t is not None:
                self._tables.move_to_end(key)
                return t
        t = read_parquet(path, columns, episode)
        with self._lock:
            self._tables[key] = t
            while len(self._tables) > 8:
                self._tables.popitem(last=False)
        return t

    def read_episode_columns(self, ep: Episode, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """Low-dim columns of one episode -> {key: (N,) or (N, D) numpy}; checks rows and dims."""
        t = self._table(ep.data_file, tuple(keys), ep.index)
        if ep.row_start + ep.length > t.num_rows:
            raise DataError(
                ep.data_file,
                ep.index,
                "*",
                f"{t.num_rows} rows, episode needs rows "
                f"[{ep.row_start}, {ep.row_start + ep.length}) (shorter than expected)",
            )
        if self.version.startswith("v2.") and t.num_rows != ep.length:
            raise DataError(
                ep.data_file, ep.index, "*", f"{t.num_rows} rows, episodes.jsonl says {ep.length}"
            )
        out = {}
        for k in keys:
            dim = self.feature_dim(k) if k in self.features else None
            col = t.column(k).slice(ep.row_start, ep.length)
            out[k] = column_to_numpy(col, dim, ep.data_file, ep.index, k)
        return out

    def recorded_bounds(self, ep: Episode, key: str) -> tuple[np.ndarray, np.ndarray, Path] | None:
        """(min, max) float64 (D,) the dataset recorded for feature `key`: of episode `ep` where its
        per-episode stats have them, else of the dataset (meta/stats.json); and the file they come
        from. None when neither has them."""
        rec = self._episode_bounds.get(ep.index, {}).get(key)
        where = self._episode_bounds_file
        if rec is None:
            if not hasattr(self, "_dataset_bounds"):
                path = self.root / "meta" / "stats.json"
                stats = _read_json(path, "stats.json") if path.exists() else {}
                self._dataset_bounds = {
                    k: (v["min"], v["max"])
                    for k, v in stats.items()
                    if isinstance(v, dict) and "min" in v and "max" in v
                }
            rec, where = self._dataset_bounds.get(key), self.root / "meta" / "stats.json"
        if rec is None:
            return None
        try:
            lo, hi = (np.asarray(b, np.float64).reshape(-1) for b in rec)
        except (TypeError, ValueError):
            raise DataError(
                where, ep.index, key, f"recorded min/max are not numbers: {rec!r}"
            ) from None
        return lo, hi, where

    def check_recorded_bounds(self, ep: Episode, key: str, x: np.ndarray) -> None:
        """Raises DataError when episode values x (N, D) leave the bounds the dataset recorded for
        `key` (see the module doc): the file's values changed after it was written."""
        bounds = self.recorded_bounds(ep, key)
        if bounds is None:
            return
        lo, hi, where = bounds
        x = np.asarray(x, np.float64).reshape(len(x), -1)
        if lo.shape != (x.shape[1],) or hi.shape != (x.shape[1],):
            raise DataError(
                where,
                ep.index,
                key,
                f"recorded min/max have {lo.size}/{hi.size} values, the data {x.shape[1]} per row",
            )
        tol = BOUNDS_TOLERANCE * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
        bad = (x < lo - tol) | (x > hi + tol)
        if bad.any():
            rows, dims = np.nonzero(bad)
            r, d = int(rows[0]), int(dims[0])
            raise DataError(
                ep.data_file,
                ep.index,
                key,
                f"{len(set(rows.tolist()))} of {len(x)} rows outside the bounds "
                f"recorded in {where} (row {r} dim {d}: {x[r, d]:.6g} not in "
                f"[{lo[d]:.6g}, {hi[d]:.6g}]): the file changed after its stats were "
                "written (corrupt?)",
            )

    def image(self, ep: Episode, key: str, row: int) -> np.ndarray:
        """uint8 (H, W, 3) parquet image of feature `key` at episode row `row`."""
        t = self._table(ep.data_file, (key,), ep.index)
        if ep.row_start + row >= t.num_rows:
            raise DataError(
                ep.data_file, ep.index, key, f"row {row} beyond the file's {t.num_rows} rows"
            )
        cell = t.column(key)[ep.row_start + row].as_py()
        if cell is None:
            raise DataError(ep.data_file, ep.index, key, f"null image at row {row}")
        return decode_image_cell(cell, ep.data_file, ep.index, key, self.root)

    def frame(
        self, ep: Episode, key: str, row: int, timestamp: float, decoder: FrameDecoder
    ) -> np.ndarray:
        """uint8 (H, W, 3) frame of camera `key` for episode row `row`
        (timestamp in episode seconds)."""
        if key in ep.videos:
            path, offset = ep.videos[key]
            return decoder.decode(path, offset + float(timestamp), ep.index, key)
        if key in self.image_keys:
            return self.image(ep, key, row)
        raise DataError(
            self.root / "meta" / "info.json", ep.index, key, "not a video or image feature"
        )

    def camera_available(self, key: str) -> bool:
        return key in self.video_keys or key in self.image_keys
