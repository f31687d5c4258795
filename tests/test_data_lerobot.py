"""LeRobot v2.1 / v3.0 reading: layouts written here with pyarrow + PyAV, frames, seeking,
named errors."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evojax.data.lerobot import DataError, FrameDecoder, LeRobotDataset
from evojax.data.write_lerobot import encode_video, write_lerobot_v21, write_lerobot_v30
from evojax.testing.frames import color_frames, frame_value

FRONT, WRIST = "observation.images.front", "observation.images.wrist"


def _episodes():
    """3 episodes (4, 3, 5 rows): state row t of episode e = [10e + t, -t, 0.5], action = [t, e];
    front frame value 20e + t, wrist 60 + 20e + t."""
    eps = []
    for e, (n, task) in enumerate([(4, "pick"), (3, "place"), (5, "pick")]):
        t = np.arange(n)
        eps.append(
            {
                "task": task,
                "observation.state": np.stack([10 * e + t, -t, np.full(n, 0.5)], 1).astype(
                    np.float32
                ),
                "action": np.stack([t, np.full(n, e)], 1).astype(np.float32),
                FRONT: color_frames(20 * e + t, (32, 48)),
                WRIST: color_frames(60 + 20 * e + t, (24, 24)),
            }
        )
    return eps


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    base = tmp_path_factory.mktemp("lerobot")
    eps = _episodes()
    v3 = write_lerobot_v30(base / "v3", eps, fps=10, video_keys=[FRONT], episodes_per_file=2)
    v2 = write_lerobot_v21(base / "v2", eps, fps=10, video_keys=[FRONT, WRIST])
    return {"v3.0": v3, "v2.1": v2, "eps": eps}


def test_v30_layout_matches_lerobot(roots):
    root = roots["v3.0"]
    info = json.loads((root / "meta/info.json").read_text())
    assert (
        info["codebase_version"] == "v3.0"
        and info["total_episodes"] == 3
        and info["total_frames"] == 12
    )
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert (
        info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    assert (
        info["features"][FRONT]["dtype"] == "video" and info["features"][WRIST]["dtype"] == "image"
    )
    assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*.parquet")) == [
        "data/chunk-000/file-000.parquet",
        "data/chunk-000/file-001.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/tasks.parquet",
    ]
    assert (root / f"videos/{FRONT}/chunk-000/file-000.mp4").exists()
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == [
        "task"
    ]  # pandas restores the index
    assert tasks.to_pydict() == {"task_index": [0, 1], "task": ["pick", "place"]}
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["dataset_from_index"] for r in ep] == [0, 4, 7] and [
        r["dataset_to_index"] for r in ep
    ] == [4, 7, 12]
    assert [r[f"videos/{FRONT}/from_timestamp"] for r in ep] == [0.0, 0.4, 0.0]
    assert [r["data/file_index"] for r in ep] == [0, 0, 1]
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.column("index").to_pylist() == list(range(7))
    assert data.column("episode_index").to_pylist() == [0] * 4 + [1] * 3
    assert pa.types.is_fixed_size_list(data.schema.field("observation.state").type)


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_read_columns_and_frames(roots, version):
    ds = LeRobotDataset(roots[version])
    assert ds.version == version and ds.tasks == {0: "pick", 1: "place"}
    assert [(e.index, e.length) for e in ds.episodes] == [(0, 4), (1, 3), (2, 5)]
    if version == "v3.0":
        assert [e.row_start for e in ds.episodes] == [0, 4, 0]
        assert [e.videos[FRONT][1] for e in ds.episodes] == [0.0, 0.4, 0.0]
    dec = FrameDecoder()
    for e, ep in enumerate(ds.episodes):
        cols = ds.read_episode_columns(
            ep, ["observation.state", "action", "timestamp", "task_index"]
        )
        np.testing.assert_array_equal(
            cols["observation.state"], roots["eps"][e]["observation.state"]
        )
        np.testing.assert_array_equal(cols["action"], roots["eps"][e]["action"])
        np.testing.assert_allclose(cols["timestamp"], np.arange(ep.length) / 10, atol=1e-6)
        assert list(cols["task_index"]) == [[0, 1, 0][e]] * ep.length
        for r in range(ep.length):
            front = ds.frame(ep, FRONT, r, cols["timestamp"][r], dec)
            wrist = ds.frame(ep, WRIST, r, cols["timestamp"][r], dec)
            assert (
                front.shape == (32, 48, 3)
                and wrist.shape == (24, 24, 3)
                and front.dtype == np.uint8
            )
            assert abs(frame_value(front) - (20 * e + r)) < 1.5
            assert abs(frame_value(wrist) - (60 + 20 * e + r)) < (
                1.5 if version == "v2.1" else 1e-9
            )
            assert (
                front[..., 0].mean() > front[..., 1].mean() or 20 * e + r == 0
            )  # RGB order kept (R = 2G)


def test_seek_decodes_from_nearest_keyframe(tmp_path):
    path = tmp_path / "long.mp4"
    encode_video(path, color_frames(np.arange(120) % 128, (16, 16)), fps=30, gop=10)
    dec = FrameDecoder()
    for k in (115, 3, 64, 119, 0):
        before = dec.frames_decoded
        frame = dec.decode(path, k / 30)
        assert abs(frame_value(frame) - k) < 1.5
        assert (
            dec.frames_decoded - before <= 10
        )  # from the keyframe at or before k, not from frame 0
    with pytest.raises(DataError, match="no frame within"):
        dec.decode(path, 130 / 30)
    # B-frames (decode order != display order) and AV1 (LeRobot's default codec) decode the right
    # frames too
    for name, kw in (
        ("b.mp4", {"gop": 12, "bframes": 3}),
        ("av1.mp4", {"gop": 8, "codec": "libsvtav1"}),
    ):
        encode_video(tmp_path / name, color_frames(np.arange(40), (64, 64)), fps=10, **kw)
        for k in (37, 5, 0, 22, 39, 11):
            assert abs(frame_value(dec.decode(tmp_path / name, k / 10)) - k) < 1.5, (name, k)


def test_corrupt_and_truncated_files_and_missing_columns(roots, tmp_path):
    import shutil

    root = shutil.copytree(roots["v2.1"], tmp_path / "bad")
    ds = LeRobotDataset(root)
    ep0, ep1, ep2 = ds.episodes
    # corrupt parquet
    ep0.data_file.write_bytes(b"not a parquet file at all")
    with pytest.raises(
        DataError, match=r"episode_000000\.parquet: episode 0: field '\*': corrupt or truncated"
    ):
        ds.read_episode_columns(ep0, ["action"])
    # truncated parquet
    raw = ep1.data_file.read_bytes()
    ep1.data_file.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(
        DataError, match=r"episode_000001\.parquet: episode 1: .*corrupt or truncated"
    ):
        ds.read_episode_columns(ep1, ["action"])
    # missing column
    t = pq.read_table(ep2.data_file).drop_columns(["action"])
    pq.write_table(t, ep2.data_file)
    with pytest.raises(
        DataError, match=r"episode_000002\.parquet: episode 2: field 'action': missing column"
    ):
        ds.read_episode_columns(ep2, ["observation.state", "action"])
    # corrupt and truncated mp4
    dec = FrameDecoder()
    vid = ep0.videos[FRONT][0]
    vid.write_bytes(b"\x00" * 1000)
    with pytest.raises(
        DataError, match=rf"{FRONT}/episode_000000\.mp4: episode 0: field '{FRONT}': corrupt"
    ):
        ds.frame(ep0, FRONT, 0, 0.0, dec)
    vid1 = ep1.videos[WRIST][0]
    vid1.write_bytes(vid1.read_bytes()[:300])
    with pytest.raises(DataError, match=rf"episode_000001\.mp4: episode 1: field '{WRIST}'"):
        ds.frame(ep1, WRIST, 2, 0.2, dec)
    # bad metadata
    (root / "meta/info.json").write_text("{broken")
    with pytest.raises(DataError, match=r"info\.json: episode -: field 'info\.json': invalid JSON"):
        LeRobotDataset(root)


def test_v30_episode_shorter_than_metadata(roots, tmp_path):
    import shutil

    root = shutil.copytree(roots["v3.0"], tmp_path / "short")
    path = root / "data/chunk-000/file-001.parquet"
    t = pq.read_table(path)
    pq.write_table(t.slice(0, 3), path)  # episode 2 keeps 3 of its 5 rows
    with pytest.raises(
        DataError,
        match=r"file-001\.parquet: episode 2: field 'length': 3 rows, meta/episodes says 5",
    ):
        LeRobotDataset(root)


def test_threaded_png_cells_equal_serial_encoding(monkeypatch):
    """Parquet image cells are PNG-encoded in threads: the same bytes, in the same order,
    as one at a time."""
    import io

    from PIL import Image

    from evojax.data import write_lerobot

    imgs = list(np.random.default_rng(0).integers(0, 256, (24, 16, 20, 3), dtype=np.uint8))
    serial = [write_lerobot._png(img) for img in imgs]
    monkeypatch.setattr(write_lerobot.os, "cpu_count", lambda: 4)
    assert write_lerobot._pngs(imgs) == serial and write_lerobot._pngs(imgs[:1]) == serial[:1]
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(serial[5]["bytes"]))), imgs[5])


def _edit_info(src, dst, edit):
    """A copy of dataset `src` at `dst` with its meta/info.json changed by edit(info)."""
    import shutil

    root = shutil.copytree(src, dst)
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


@pytest.mark.parametrize(
    "key, edit, want",
    [
        ("fps", lambda i: i.update(fps="fast"), "frames per second, a number > 0, got 'fast'"),
        ("fps", lambda i: i.update(fps=0), "a number > 0, got 0"),
        (FRONT, lambda i: i["features"][FRONT].update(shape=[32, 48]), "expected [height, width"),
        (WRIST, lambda i: i["features"][WRIST].update(shape=[24, 24, 7]), "1, 3 or 4 channels"),
        ("data_path", lambda i: i.update(data_path="../../out/{episode_index}.parquet"), "'..'"),
        ("video_path", lambda i: i.update(video_path="/tmp/{video_key}.mp4"), "outside the"),
    ],
)
def test_bad_info_json_fails_naming_the_file_and_the_key(roots, tmp_path, key, edit, want):
    root = _edit_info(roots["v2.1"], tmp_path / "bad", edit)
    with pytest.raises(DataError) as err:
        LeRobotDataset(root)
    assert err.value.path.endswith("meta/info.json") and err.value.field == key, err.value
    assert want in str(err.value)


def test_a_feature_name_cannot_lead_a_video_path_outside_the_root(roots, tmp_path):
    def rename(info):
        info["features"]["../../../outside"] = info["features"].pop(WRIST)  # videos/chunk-000/...

    root = _edit_info(roots["v2.1"], tmp_path / "bad", rename)
    with pytest.raises(DataError, match=r"meta/info\.json: episode 0: field 'video_path'.*outside"):
        LeRobotDataset(root)


def test_state_and_action_must_be_features_of_info_json(roots, tmp_path):
    def drop_state(info):
        del info["features"]["observation.state"]

    root = _edit_info(roots["v3.0"], tmp_path / "nostate", drop_state)
    ds = LeRobotDataset(root)  # the layout alone is fine
    ds.require_features("action")
    with pytest.raises(DataError) as err:
        ds.require_features("observation.state", "action")
    assert err.value.path.endswith("meta/info.json") and err.value.field == "observation.state"
    assert "missing from features (has [" in str(err.value)
