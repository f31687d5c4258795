"""Write LeRobot datasets (v3.0, and v2.1 for tests) from numpy episodes,
with pyarrow and PyAV only.

An episode is a dict: "task" (str), "observation.state" float (N, Ds), "action" float (N, Da),
one uint8 (N, H, W, 3) array per camera key ("observation.images.<name>"), and any other per-frame
low-dim columns as numeric (N,) or (N, D) arrays (e.g. "stage" int64 (N,): stored as int64, float32
or bool columns, info.json names from `feature_names`). Camera keys listed in `video_keys` are
encoded to mp4; the others are stored in the data parquet as PNG bytes (the HF `Image` struct
{bytes, path}), as LeRobot does for `dtype: image` features.

v3.0 layout (lerobot `datasets/utils.py`, `dataset_metadata.py`, `dataset_writer.py`):
  meta/info.json, meta/stats.json, meta/tasks.parquet (index "task", column task_index),
  meta/episodes/chunk-000/file-000.parquet (one row per episode: episode_index, tasks, length,
  data/{chunk,file}_index, dataset_{from,to}_index, videos/<key>/{chunk_index,file_index,
  from_timestamp,to_timestamp}, meta/episodes/{chunk,file}_index, stats/<feature>/<stat>),
  data/chunk-XXX/file-YYY.parquet and videos/<key>/chunk-XXX/file-YYY.mp4 holding several episodes.
v2.1 layout: meta/{info.json, tasks.jsonl, episodes.jsonl, episodes_stats.jsonl},
  data/chunk-XXX/episode_XXXXXX.parquet, videos/chunk-XXX/<key>/episode_XXXXXX.mp4.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from evojax.data.video import encode_video

STATE_KEY, ACTION_KEY = "observation.state", "action"
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V30_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
_CODEC_NAMES = {"libx264": "h264", "libsvtav1": "av1", "libaom-av1": "av1", "mpeg4": "mpeg4"}
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _lowdim_keys(ep: dict) -> list[str]:
    """Extra per-frame columns: the keys besides task/state/action holding (N,) or (N, D) arrays."""
    return [k for k in ep if k not in ("task", STATE_KEY, ACTION_KEY) and np.ndim(ep[k]) in (1, 2)]


def _camera_keys(ep: dict) -> list[str]:
    extra = set(_lowdim_keys(ep))
    return [k for k in ep if k not in ("task", STATE_KEY, ACTION_KEY) and k not in extra]


def _column_dtype(a: np.ndarray) -> str:
    """The info.json dtype an extra column of `a`'s values is stored as."""
    if a.dtype == np.bool_:
        return "bool"
    if np.issubdtype(a.dtype, np.integer):
        return "int64"
    if np.issubdtype(a.dtype, np.floating):
        return "float32"
    raise TypeError(a.dtype)


def _check_episodes(episodes: Sequence[dict]) -> tuple[list[str], list[str], dict[str, tuple]]:
    """-> (camera keys, extra low-dim keys, per-frame shape of every array key)."""
    if not episodes:
        raise ValueError("episodes: expected at least one episode")
    cams, extras = _camera_keys(episodes[0]), _lowdim_keys(episodes[0])
    shapes: dict[str, tuple] = {}
    for e, ep in enumerate(episodes):
        if not isinstance(ep.get("task"), str) or not ep["task"].strip():
            raise ValueError(f"episode {e}: 'task' must be a non-empty str")
        if _camera_keys(ep) != cams:
            raise ValueError(
                f"episode {e}: camera keys {_camera_keys(ep)} differ from episode 0's {cams}"
            )
        if _lowdim_keys(ep) != extras:
            raise ValueError(
                f"episode {e}: low-dim keys {_lowdim_keys(ep)} differ from episode 0's {extras}"
            )
        n = None
        for k in (STATE_KEY, ACTION_KEY, *cams, *extras):
            a = np.asarray(ep[k])
            if k in extras:
                if a.dtype.kind not in "biuf":
                    raise ValueError(f"episode {e}: {k} has dtype {a.dtype}, expected numbers")
                want_ndim = a.ndim
            else:
                want_ndim = 2 if k in (STATE_KEY, ACTION_KEY) else 4
            if a.ndim != want_ndim or (
                want_ndim == 4 and (a.shape[-1] != 3 or a.dtype != np.uint8)
            ):
                raise ValueError(f"episode {e}: {k} has shape {a.shape} dtype {a.dtype}")
            n = a.shape[0] if n is None else n
            if a.shape[0] != n or n == 0:
                raise ValueError(f"episode {e}: {k} has {a.shape[0]} frames, expected {n} (> 0)")
            shapes.setdefault(k, a.shape[1:])
            if a.shape[1:] != shapes[k]:
                raise ValueError(f"episode {e}: {k} shape {a.shape[1:]} differs from {shapes[k]}")
    for k in extras:
        kinds = {_column_dtype(np.asarray(ep[k])) for ep in episodes}
        if len(kinds) > 1:
            raise ValueError(f"{k}: episodes hold {sorted(kinds)} values, expected one kind")
    return cams, extras, shapes


def _features(
    shapes: dict,
    video_keys: Sequence[str],
    fps: int,
    codec: str,
    extras: dict[str, str] | None = None,
    feature_names: dict | None = None,
) -> dict:
    """info.json features; extras maps each extra low-dim key to its stored dtype, feature_names
    gives their `names` and those of the state and action (default: None for an (N,) column,
    '<key>_<i>' for an (N, D) one, 'state_<i>' / 'action_<i>')."""
    extras, feature_names = extras or {}, feature_names or {}
    feats = {}
    for k in (STATE_KEY, ACTION_KEY):
        d = int(shapes[k][0])
        names = feature_names.get(k)
        if names is None:
            names = [f"{k.split('.')[-1]}_{i}" for i in range(d)]
        elif len(names) != d:
            raise ValueError(f"feature_names[{k!r}]: {len(names)} names for {d} values")
        feats[k] = {"dtype": "float32", "shape": [d], "names": list(names)}
    for k, dtype in extras.items():
        d = int(shapes[k][0]) if shapes[k] else 1
        names = feature_names.get(k)
        if names is None:
            names = [f"{k}_{i}" for i in range(d)] if shapes[k] else None
        feats[k] = {"dtype": dtype, "shape": [d], "names": None if names is None else list(names)}
    for k, shp in shapes.items():
        if k in (STATE_KEY, ACTION_KEY) or k in extras:
            continue
        h, w, c = (int(s) for s in shp)
        f = {
            "dtype": "video" if k in video_keys else "image",
            "shape": [h, w, c],
            "names": ["height", "width", "channels"],
        }
        if k in video_keys:
            f["info"] = {
                "video.height": h,
                "video.width": w,
                "video.codec": _CODEC_NAMES.get(codec, codec),
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": c,
                "has_audio": False,
            }
        feats[k] = f
    for k in INDEX_FEATURES:
        feats[k] = {
            "dtype": "float32" if k == "timestamp" else "int64",
            "shape": [1],
            "names": None,
        }
    return feats


def _png(img: np.ndarray) -> dict:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return {"bytes": buf.getvalue(), "path": None}


def _pngs(images: Sequence[np.ndarray]) -> list[dict]:
    """`_png` of each (H, W, 3) image, in order; encoded in threads
    (PIL's zlib encoder releases the GIL)."""
    workers = min(len(images), os.cpu_count() or 1, 16)
    if workers <= 1:
        return [_png(img) for img in images]
    with ThreadPoolExecutor(workers) as ex:
        return list(ex.map(_png, images))


_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _data_table(
    episodes: Sequence[tuple[int, dict]],
    task_index: dict[str, int],
    first_index: int,
    fps: int,
    image_keys: Sequence[str],
    shapes: dict,
    extras: dict[str, str] | None = None,
) -> pa.Table:
    cols: dict[str, pa.Array] = {}
    for k in (STATE_KEY, ACTION_KEY):
        d = int(shapes[k][0])
        flat = np.concatenate([np.asarray(ep[k], np.float32).reshape(-1) for _, ep in episodes])
        cols[k] = pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), d)
    for k, dtype in (extras or {}).items():
        flat = pa.array(np.concatenate([np.asarray(ep[k], dtype).ravel() for _, ep in episodes]))
        cols[k] = pa.FixedSizeListArray.from_arrays(flat, shapes[k][0]) if shapes[k] else flat
    for k in image_keys:
        cols[k] = pa.array(_pngs([img for _, ep in episodes for img in ep[k]]), _IMAGE_TYPE)
    n = [len(ep[STATE_KEY]) for _, ep in episodes]
    cols["timestamp"] = pa.array(
        np.concatenate([np.arange(m, dtype=np.float32) / np.float32(fps) for m in n])
    )
    cols["frame_index"] = pa.array(np.concatenate([np.arange(m, dtype=np.int64) for m in n]))
    cols["episode_index"] = pa.array(
        np.concatenate([np.full(m, e, np.int64) for (e, _), m in zip(episodes, n)])
    )
    cols["index"] = pa.array(np.arange(first_index, first_index + sum(n), dtype=np.int64))
    cols["task_index"] = pa.array(
        np.concatenate(
            [np.full(m, task_index[ep["task"]], np.int64) for (_, ep), m in zip(episodes, n)]
        )
    )
    return pa.table(cols)


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [int(len(x))],
    }


def _tasks(episodes: Sequence[dict]) -> dict[str, int]:
    out: dict[str, int] = {}
    for ep in episodes:
        out.setdefault(ep["task"], len(out))
    return out


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4))


def _tasks_table(tasks: dict[str, int]) -> pa.Table:
    """meta/tasks.parquet as pandas writes
    DataFrame({"task_index"}, index=Index(tasks, name="task"))."""
    table = pa.table(
        {
            "task_index": pa.array(list(tasks.values()), pa.int64()),
            "task": pa.array(list(tasks.keys()), pa.string()),
        }
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def write_lerobot_v30(
    root: str | Path,
    episodes: Sequence[dict],
    *,
    fps: int = 10,
    video_keys: Sequence[str] | None = None,
    episodes_per_file: int = 2,
    robot_type: str | None = None,
    codec: str = "libx264",
    gop: int = 2,
    crf: int = 18,
    feature_names: dict | None = None,
) -> Path:
    """Write a LeRobot v3.0 dataset; `episodes_per_file` episodes share each data parquet and mp4.

    `video_keys` (default: every camera key) are mp4 videos; other camera keys are parquet images.
    `feature_names` {key: names}: the info.json `names` of extra low-dim columns (and of the state
    and action).
    Returns the dataset root.
    """
    root = Path(root)
    cams, extras, shapes = _check_episodes(episodes)
    extras = {k: _column_dtype(np.asarray(episodes[0][k])) for k in extras}
    video_keys = list(cams if video_keys is None else video_keys)
    image_keys = [k for k in cams if k not in video_keys]
    tasks = _tasks(episodes)
    groups = [
        list(range(s, min(s + episodes_per_file, len(episodes))))
        for s in range(0, len(episodes), max(1, episodes_per_file))
    ]
    ep_rows: list[dict] = []
    frame = 0
    for file_index, group in enumerate(groups):
        loc = {"chunk_index": 0, "file_index": file_index}
        table = _data_table(
            [(e, episodes[e]) for e in group], tasks, frame, fps, image_keys, shapes, extras
        )
        path = root / V30_DATA_PATH.format(**loc)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for k in video_keys:
            encode_video(
                root / V30_VIDEO_PATH.format(video_key=k, **loc),
                np.concatenate([episodes[e][k] for e in group]),
                fps,
                codec=codec,
                gop=gop,
                crf=crf,
            )
        start = 0
        for e in group:
            ep = episodes[e]
            n = len(ep[STATE_KEY])
            row = {
                "episode_index": e,
                "tasks": [ep["task"]],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": file_index,
                "dataset_from_index": frame,
                "dataset_to_index": frame + n,
            }
            for k in video_keys:
                row.update(
                    {
                        f"videos/{k}/chunk_index": 0,
                        f"videos/{k}/file_index": file_index,
                        f"videos/{k}/from_timestamp": start / fps,
                        f"videos/{k}/to_timestamp": (start + n) / fps,
                    }
                )
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            for k in (STATE_KEY, ACTION_KEY):
                for s, v in _stats(ep[k]).items():
                    row[f"stats/{k}/{s}"] = v
            ep_rows.append(row)
            start += n
            frame += n
    ep_table = pa.Table.from_pylist(ep_rows)
    path = root / V30_EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(ep_table, path)
    pq.write_table(_tasks_table(tasks), root / "meta/tasks.parquet")
    _write_json(
        root / "meta/stats.json",
        {k: _stats(np.concatenate([ep[k] for ep in episodes])) for k in (STATE_KEY, ACTION_KEY)},
    )
    _write_json(
        root / "meta/info.json",
        {
            "codebase_version": "v3.0",
            "robot_type": robot_type,
            "total_episodes": len(episodes),
            "total_frames": frame,
            "total_tasks": len(tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"},
            "data_path": V30_DATA_PATH,
            "video_path": V30_VIDEO_PATH if video_keys else None,
            "features": _features(shapes, video_keys, fps, codec, extras, feature_names),
        },
    )
    return root


def write_lerobot_v21(
    root: str | Path,
    episodes: Sequence[dict],
    *,
    fps: int = 10,
    video_keys: Sequence[str] | None = None,
    robot_type: str | None = None,
    codec: str = "libx264",
    gop: int = 2,
    crf: int = 18,
    feature_names: dict | None = None,
) -> Path:
    """Write a LeRobot v2.1 dataset (one parquet and one mp4 per camera per episode);
    `feature_names` as for `write_lerobot_v30`. Returns the root."""
    root = Path(root)
    cams, extras, shapes = _check_episodes(episodes)
    extras = {k: _column_dtype(np.asarray(episodes[0][k])) for k in extras}
    video_keys = list(cams if video_keys is None else video_keys)
    image_keys = [k for k in cams if k not in video_keys]
    tasks = _tasks(episodes)
    frame = 0
    ep_lines, stat_lines = [], []
    for e, ep in enumerate(episodes):
        loc = {"episode_chunk": 0, "episode_index": e}
        table = _data_table([(e, ep)], tasks, frame, fps, image_keys, shapes, extras)
        path = root / V21_DATA_PATH.format(**loc)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for k in video_keys:
            encode_video(
                root / V21_VIDEO_PATH.format(video_key=k, **loc),
                ep[k],
                fps,
                codec=codec,
                gop=gop,
                crf=crf,
            )
        n = len(ep[STATE_KEY])
        ep_lines.append({"episode_index": e, "tasks": [ep["task"]], "length": n})
        stat_lines.append(
            {"episode_index": e, "stats": {k: _stats(ep[k]) for k in (STATE_KEY, ACTION_KEY)}}
        )
        frame += n
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in tasks.items())
    )
    (meta / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in ep_lines))
    (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(x) + "\n" for x in stat_lines))
    _write_json(
        meta / "info.json",
        {
            "codebase_version": "v2.1",
            "robot_type": robot_type,
            "total_episodes": len(episodes),
            "total_frames": frame,
            "total_tasks": len(tasks),
            "total_videos": len(episodes) * len(video_keys),
            "total_chunks": 1,
            "chunks_size": 1000,
            "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"},
            "data_path": V21_DATA_PATH,
            "video_path": V21_VIDEO_PATH if video_keys else None,
            "features": _features(shapes, video_keys, fps, codec, extras, feature_names),
        },
    )
    return root
