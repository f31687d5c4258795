"""Reference config, per-embodiment norm stats,
normalization and sample windows against hand-computed values."""

import json
import pickle
import re

import numpy as np
import pytest
import yaml

from evojax.data.dataset_config import ConfigError, load_config, parse_config
from evojax.data.lerobot import DataError
from evojax.data.normalize import load_norm_stats, normalize, pad_last, unnormalize
from evojax.data.samples import SampleSource
from evojax.data.stats import compute_norm_stats
from evojax.data.stats import main as stats_main
from evojax.data.write_lerobot import write_lerobot_v21, write_lerobot_v30
from evojax.testing.frames import color_frames, frame_value

FRONT, WRIST = "observation.images.front", "observation.images.wrist"
CAM1 = "observation.images.image_1"


def _ep(task, state, action, **cams):
    return {
        "task": task,
        "observation.state": np.asarray(state, np.float32),
        "action": np.asarray(action, np.float32),
        **cams,
    }


def build(base):
    """arm_b (id 1): v3set (v3.0: 3 episodes, front video 32x32 + wrist parquet image 24x24) and
    v21b (v2.1: 1 episode, front only). arm_a (id 0): v21a
    (v2.1, default view_map, camera image_1)."""
    t4, t3, t5 = np.arange(4), np.arange(3), np.arange(5)
    v3 = [
        _ep(
            "pick the cube",
            np.stack([t4, 10 + t4, -t4], 1),
            np.stack([2 * t4, 100 + t4], 1),
            **{FRONT: color_frames(10 + t4), WRIST: color_frames(40 + t4, (24, 24))},
        ),
        _ep(
            "place the cube",
            np.stack([5 + t3, 20 + 0 * t3, 0 * t3], 1),
            np.stack([-1 + 0 * t3, 100 - t3], 1),
            **{FRONT: color_frames(20 + t3), WRIST: color_frames(50 + t3, (24, 24))},
        ),
        _ep(
            "pick the cube",
            np.stack([t5, 30 + 0 * t5, -2 * t5], 1),
            np.stack([t5, 100 + 0 * t5], 1),
            **{FRONT: color_frames(30 + t5), WRIST: color_frames(60 + t5, (24, 24))},
        ),
    ]
    v21b = [_ep("push", [[-3, 10, 0]] * 2, [[0, 50]] * 2, **{FRONT: color_frames([70, 71])})]
    v21a = [
        _ep(
            "wave",
            np.stack([t3, -t3], 1),
            np.stack([t3, t3, t3, 1 + 0 * t3], 1),
            **{CAM1: color_frames(80 + t3)},
        ),
        _ep(
            "  bow  ",
            [[1, 1], [2, 0]],
            [[0, 0, 0, 1], [2, 0, 0, 1]],
            **{CAM1: color_frames([90, 91])},
        ),
    ]
    write_lerobot_v30(base / "v3set", v3, fps=10, video_keys=[FRONT], episodes_per_file=2)
    write_lerobot_v21(base / "v21b", v21b, fps=10)
    write_lerobot_v21(base / "v21a", v21a, fps=10)
    cfg = {  # the reference YAML, with keys we ignore left in
        "max_action_dim": 24,
        "max_state_dim": 24,
        "max_views": 3,
        "decoder_cache_size": 16,
        "data_groups": {
            "arm_b": {
                "v3set": {
                    "path": "v3set",
                    "view_map": {
                        "image_1": WRIST,
                        "image_2": "observation.images.side",
                        "image_3": FRONT,
                    },
                    "process_suite": "franka_ee_pose",
                },
                "v21b": {"path": "v21b", "view_map": {"image_1": FRONT}},
            },
            "arm_a": {"v21a": {"path": "v21a"}},
        },
    }
    (base / "config.yaml").write_text(yaml.safe_dump(cfg))
    return base / "config.yaml"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    base = tmp_path_factory.mktemp("cfg")
    cfg_path = build(base)
    cfg = load_config(cfg_path)
    stats = compute_norm_stats(cfg, progress=False, allow_missing_cameras=True)
    return cfg_path, cfg, stats


def test_config_as_reference(setup):
    cfg_path, cfg, _ = setup
    assert (cfg.max_action_dim, cfg.max_state_dim, cfg.max_views, cfg.normalization_type) == (
        24,
        24,
        3,
        "bounds",
    )
    assert cfg.embodiments == ("arm_a", "arm_b")  # sorted group names -> embodiment ids 0, 1
    d = {s.name: s for s in cfg.datasets}
    assert d["v21a"].views == (
        CAM1,
        "observation.images.image_2",
        "observation.images.image_3",
    )  # default view_map
    assert d["v3set"].views == (WRIST, "observation.images.side", FRONT)
    assert d["v3set"].path == cfg_path.parent / "v3set"
    with pytest.raises(ConfigError, match="max_views"):
        parse_config(
            {"max_action_dim": 24, "max_state_dim": 24, "data_groups": {"a": {"d": {"path": "x"}}}}
        )
    with pytest.raises(ConfigError, match=r"data_groups\.a\.d\.view_map: 4 views > max_views 3"):
        parse_config(
            {
                "max_action_dim": 24,
                "max_state_dim": 24,
                "max_views": 3,
                "data_groups": {
                    "a": {"d": {"path": "x", "view_map": {f"image_{k}": "c" for k in range(4)}}}
                },
            }
        )
    with pytest.raises(ConfigError, match="use_delta_action"):
        parse_config(
            {
                "max_action_dim": 24,
                "max_state_dim": 24,
                "max_views": 3,
                "data_groups": {"a": {"d": {"path": "x", "use_delta_action": True}}},
            }
        )


def test_norm_stats_per_embodiment(setup):
    _, _, stats = setup
    b, a = stats["arm_b"], stats["arm_a"]
    # arm_b pools v3set and v21b; by hand from the episode formulas above.
    np.testing.assert_array_equal(b["observation.state"]["min"], [-3, 10, -8])
    np.testing.assert_array_equal(b["observation.state"]["max"], [7, 30, 0])
    np.testing.assert_array_equal(b["action"]["min"], [-1, 50])
    np.testing.assert_array_equal(b["action"]["max"], [6, 103])
    assert b["action"]["count"][0] == 4 + 3 + 5 + 2
    # arm_a: state rows [0,0],[1,-1],[2,-2],[1,1],[2,0]; action dim 0 rows 0,1,2,0,2.
    np.testing.assert_array_equal(a["observation.state"]["min"], [0, -2])
    np.testing.assert_array_equal(a["observation.state"]["max"], [2, 1])
    np.testing.assert_allclose(a["observation.state"]["mean"], [6 / 5, -2 / 5])
    np.testing.assert_allclose(a["action"]["mean"][0], 1.0)
    np.testing.assert_allclose(a["action"]["std"][0], np.sqrt((1 + 0 + 1 + 1 + 1) / 5))
    np.testing.assert_allclose(
        a["action"]["q01"][0], 0.0
    )  # quantile 0.01 of [0,0,1,2,2]: 0 + 0.04*0
    np.testing.assert_allclose(a["action"]["q99"][0], 2.0)
    np.testing.assert_allclose(
        a["observation.state"]["q99"][1], 0 + 0.96 * 1
    )  # sorted [-2,-1,0,0,1]


def test_stats_cli_writes_reference_format(setup, tmp_path, capsys):
    cfg_path, _, stats = setup
    out = tmp_path / "norm_stats.json"
    assert stats_main([str(cfg_path), "--out", str(out), "--allow-missing-cameras"]) == 0
    assert "arm_b: 14 frames" in capsys.readouterr().out
    raw = json.loads(out.read_text())
    assert set(raw) == {"arm_a", "arm_b"} and set(raw["arm_a"]) == {"observation.state", "action"}
    assert raw["arm_b"]["observation.state"]["min"] == [
        -3.0,
        10.0,
        -8.0,
    ]  # native (unpadded) length
    assert len(raw["arm_a"]["action"]["max"]) == 4
    loaded = load_norm_stats(out)
    np.testing.assert_array_equal(loaded["arm_b"]["action"]["max"], [6, 103])


def test_normalize_formulas():
    st = {"min": [-3.0, 10.0, -8.0], "max": [7.0, 30.0, 0.0]}
    y = normalize(np.asarray([[1.0, 11.0, -1.0], [100.0, -100.0, -8.0]]), st)
    np.testing.assert_allclose(
        y, [[-0.2, -0.9, 0.75], [1.0, -1.0, -1.0]], atol=1e-6
    )  # clamped to [-1, 1]
    np.testing.assert_allclose(unnormalize(y[:1], st), [[1.0, 11.0, -1.0]], atol=1e-5)
    # the reference's eps: a constant dim maps to -1 and inverts back to its value
    np.testing.assert_allclose(normalize(np.asarray([5.0]), {"min": [5.0], "max": [5.0]}), [-1.0])
    np.testing.assert_allclose(unnormalize(np.asarray([-1.0]), {"min": [5.0], "max": [5.0]}), [5.0])
    np.testing.assert_allclose(
        normalize(np.asarray([3.0]), {"mean": [1.0], "std": [4.0]}, "normal"), [0.5]
    )
    np.testing.assert_allclose(
        normalize(np.asarray([0.0]), {"q01": [-1.0], "q99": [3.0]}, "bounds_q99"), [-0.5]
    )
    import jax
    import jax.numpy as jnp

    x = np.asarray([[1.0, 11.0, -1.0], [100.0, -100.0, -8.0]], np.float32)
    for kind, stk in (
        ("bounds", st),
        ("normal", {"mean": [1.0, 2.0, 3.0], "std": [4.0, 5.0, 6.0]}),
    ):
        # the rollout's traced path
        on_device = jax.jit(lambda v: normalize(v, stk, kind, xp=jnp))(x)  # noqa: B023
        np.testing.assert_allclose(
            np.asarray(on_device), normalize(x, stk, kind), rtol=1e-6, atol=1e-7
        )
        np.testing.assert_allclose(
            np.asarray(unnormalize(on_device, stk, kind, xp=jnp)),
            unnormalize(normalize(x, stk, kind), stk, kind),
            rtol=1e-6,
        )
    from evojax.data.normalize import select_embodiment

    assert select_embodiment({"a": st}) == ("a", st)
    assert select_embodiment({"a": st, "b": {}}, "b") == ("b", {})
    with pytest.raises(ValueError, match="2 embodiments"):
        select_embodiment({"a": st, "b": {}})
    with pytest.raises(ValueError, match="'c' not in norm_stats"):
        select_embodiment({"a": st}, "c")
    x, m = pad_last(np.asarray([[0.5, -1.0]]), 4)
    np.testing.assert_array_equal(x, [[0.5, -1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(m, [[True, True, False, False]])
    with pytest.raises(ValueError, match="25 dims exceed the configured maximum 24"):
        pad_last(np.zeros(25), 24)


def test_windows_padding_masks_prompts_views(setup):
    _, cfg, stats = setup
    src = SampleSource(cfg, stats, horizon=3, image_size=32, allow_missing_cameras=True)
    assert len(src) == (4 + 1) + (3 + 1) + (5 + 1) + (2 + 1) + (3 + 1) + (
        2 + 1
    )  # N + 1 windows per episode
    # windows follow config order (arm_b's datasets, then arm_a's); find them by episode.
    by = {(src.datasets[e.ds][0].name, e.ep.index): j for j, e in enumerate(src.episodes)}
    start = {key: int(src._starts[j]) for key, j in by.items()}

    s = src[start[("v3set", 0)] + 2]  # episode 0 of v3set, window i = 2
    sn = lambda v: (
        2
        * (np.asarray(v, np.float64) - [-3, 10, -8])
        / (np.asarray([7, 30, 0]) - [-3, 10, -8] + 1e-8)
        - 1
    )
    an = lambda v: (
        2 * (np.asarray(v, np.float64) - [-1, 50]) / (np.asarray([6, 103]) - [-1, 50] + 1e-8) - 1
    )
    np.testing.assert_allclose(s["state"][:3], sn([2, 12, -2]), atol=1e-6)
    np.testing.assert_array_equal(s["state"][3:], 0)
    np.testing.assert_array_equal(s["state_mask"], np.arange(24) < 3)
    np.testing.assert_allclose(
        s["actions"][:, :2], an([[4, 102], [6, 103], [6, 103]]), atol=1e-6
    )  # end padded
    np.testing.assert_array_equal(s["actions"][:, 2:], 0)
    np.testing.assert_array_equal(
        s["action_mask"], np.broadcast_to(np.arange(24) < 2, (3, 24))
    )  # padding unmasked
    assert (
        s["prompt"] == "pick the cube"
        and s["embodiment_id"] == 1
        and s["index"] == start[("v3set", 0)] + 2
    )
    # views: wrist (parquet image 24 -> 32 resized), side (absent: skipped), front (video);
    # then black
    assert s["images"].shape == (3, 32, 32, 3) and s["images"].dtype == np.uint8
    np.testing.assert_array_equal(s["image_mask"], [True, True, False])
    assert (
        abs(frame_value(s["images"][0]) - 42) < 1e-9 and abs(frame_value(s["images"][1]) - 12) < 1.5
    )
    assert not s["images"][2].any()

    last = src[start[("v3set", 1)] + 3]  # window i = N = 3: all padding rows (state = last row)
    np.testing.assert_allclose(last["state"][:3], sn([7, 20, 0]), atol=1e-6)
    np.testing.assert_allclose(last["actions"][:, :2], an([[-1, 98]] * 3), atol=1e-6)
    assert (
        last["prompt"] == "place the cube" and abs(frame_value(last["images"][1]) - 22) < 1.5
    )  # v3 offset 0.4 s

    a = src[start[("v21a", 1)] + 0]  # arm_a, prompt stripped later by the prompt builder
    assert a["prompt"] == "  bow  " and a["embodiment_id"] == 0
    np.testing.assert_array_equal(a["image_mask"], [True, False, False])
    assert abs(frame_value(a["images"][0]) - 90) < 1.5
    np.testing.assert_allclose(
        a["state"][:2], [2 * (1 - 0) / 2 - 1, 2 * (1 + 2) / 3 - 1], atol=1e-6
    )
    np.testing.assert_array_equal(a["state_mask"], np.arange(24) < 2)
    np.testing.assert_array_equal(a["action_mask"][0], np.arange(24) < 4)


def test_cached_frames_equal_decoded_frames_and_decode_once(setup):
    _, cfg, stats = setup
    plain = SampleSource(cfg, stats, horizon=3, image_size=32, allow_missing_cameras=True)
    cached = SampleSource(
        cfg, stats, horizon=3, image_size=32, allow_missing_cameras=True, cache_frames=True
    )
    order = np.random.default_rng(0).permutation(len(plain))
    for k in order:
        a, b = plain[int(k)], cached[int(k)]
        np.testing.assert_array_equal(a["images"], b["images"])
        np.testing.assert_array_equal(a["image_mask"], b["image_mask"])
    decoded = cached.decoder.frames_decoded
    assert decoded > 0 and cached._frames  # videos were decoded into the cache
    for k in order:  # a second epoch decodes nothing
        cached[int(k)]
    assert cached.decoder.frames_decoded == decoded
    assert (
        pickle.loads(pickle.dumps(cached))._frames == {}
    )  # worker processes start with an empty cache


def test_bad_episodes_error_or_skip(setup, tmp_path):
    _, cfg, stats = setup
    import shutil

    for name in ("v3set", "v21b", "v21a"):
        shutil.copytree(cfg.datasets[0].path.parent / name, tmp_path / name)
    (tmp_path / "config.yaml").write_text((cfg.datasets[0].path.parent / "config.yaml").read_text())
    bad_cfg = load_config(tmp_path / "config.yaml")
    (tmp_path / "v21a/videos/chunk-000" / CAM1 / "episode_000001.mp4").write_bytes(b"garbage")
    with pytest.raises(
        DataError, match=rf"episode_000001\.mp4: episode 1: field '{CAM1}': corrupt"
    ):
        SampleSource(bad_cfg, stats, horizon=3, image_size=32, allow_missing_cameras=True)
    src = SampleSource(
        bad_cfg, stats, horizon=3, image_size=32, allow_missing_cameras=True, skip_bad_episodes=True
    )
    assert (
        len(src.bad_episodes) == 1
        and src.bad_episodes[0][1] == 1
        and "corrupt" in src.bad_episodes[0][2]
    )
    assert len(src) == 25 - 3  # episode 1 of v21a (2 rows, 3 windows) left out
    # a dimension above the maximum names file, episode and field
    write_lerobot_v21(
        tmp_path / "wide",
        [_ep("x", np.zeros((2, 25)), np.zeros((2, 2)), **{CAM1: color_frames([1, 2])})],
    )
    wide = parse_config(
        {
            "max_action_dim": 24,
            "max_state_dim": 24,
            "max_views": 3,
            "data_groups": {"w": {"wide": {"path": str(tmp_path / "wide")}}},
        }
    )
    with pytest.raises(
        DataError,
        match=(
            r"episode_000000\.parquet: episode 0: "
            r"field 'observation.state': 25 dims > maximum 24"
        ),
    ):
        compute_norm_stats(wide, progress=False)
    # an episode shorter than episodes.jsonl says (the corrupt video restored first)
    shutil.copy(
        cfg.datasets[0].path.parent / "v21a/videos/chunk-000" / CAM1 / "episode_000001.mp4",
        tmp_path / "v21a/videos/chunk-000" / CAM1 / "episode_000001.mp4",
    )
    lines = (
        (tmp_path / "v21b/meta/episodes.jsonl").read_text().replace('"length": 2', '"length": 3')
    )
    (tmp_path / "v21b/meta/episodes.jsonl").write_text(lines)
    with pytest.raises(
        DataError,
        match=r"v21b/data/chunk-000/episode_000000\.parquet: episode 0: .*shorter than expected",
    ):
        SampleSource(
            bad_cfg,
            stats,
            horizon=3,
            image_size=32,
            allow_missing_cameras=True,
            skip_bad_episodes=False,
        )


def test_task_without_text_gets_the_empty_prompt(setup, tmp_path, caplog):
    """As the reference's dataset: a task_index with no task (or an empty one) gives the empty
    prompt, counted per dataset and warned about once; strict_prompts rejects it, naming file,
    episode and row."""
    import logging
    import shutil

    _, cfg, stats = setup
    shutil.copytree(cfg.datasets[0].path.parent / "v21a", tmp_path / "v21a")
    (tmp_path / "v21a/meta/tasks.jsonl").write_text(
        '{"task_index": 0, "task": "wave"}\n{"task_index": 1, "task": "   "}\n'
    )
    one = parse_config(
        {
            "max_action_dim": 24,
            "max_state_dim": 24,
            "max_views": 3,
            "data_groups": {"arm_a": {"v21a": {"path": str(tmp_path / "v21a")}}},
        }
    )
    with caplog.at_level(logging.WARNING, logger="evojax.data.samples"):
        src = SampleSource(one, stats, horizon=3, image_size=32)
    assert src.empty_prompts == {str(tmp_path / "v21a"): 2}  # episode 1's two rows
    assert sum("empty prompt" in r.getMessage() for r in caplog.records) == 1
    prompts = [src.lowdim(k)["prompt"] for k in range(len(src))]
    assert prompts == ["wave"] * 4 + [""] * 3
    with pytest.raises(
        DataError,
        match=r"episode_000001\.parquet: episode 1: field 'task_index': "
        r"row 0: task_index 1 has no task",
    ):
        SampleSource(one, stats, horizon=3, image_size=32, strict_prompts=True)


def test_view_map_camera_absent_from_the_dataset_fails_at_load_listing_its_cameras(setup):
    """v3set's view_map names observation.images.side, which the dataset lacks (its views would be
    skipped silently); a dataset with no view_map and none of the default cameras would train on
    black views only. Both fail at load (stats and samples), listing the dataset's cameras."""
    cfg_path, cfg, stats = setup
    cams = re.escape(str(sorted([FRONT, WRIST])))
    side = "camera 'observation.images.side'"
    with pytest.raises(
        ConfigError,
        match=rf"data_groups\.arm_b\.v3set\.view_map: {side} not in "
        rf"the dataset \(dataset .*v3set has cameras {cams}\)",
    ):
        compute_norm_stats(cfg, progress=False)
    with pytest.raises(ConfigError, match=rf"v3set\.view_map: {side} not in"):
        SampleSource(cfg, stats, horizon=3, image_size=32)
    v21b = next(s for s in cfg.datasets if s.name == "v21b")
    no_map = parse_config(
        {
            "max_action_dim": 24,
            "max_state_dim": 24,
            "max_views": 3,
            "data_groups": {"arm_b": {"v21b": {"path": str(v21b.path)}}},
        }
    )
    with pytest.raises(
        ConfigError,
        match=r"data_groups\.arm_b\.v21b\.view_map: missing, and none "
        r"of the default cameras .* exists \(dataset .*v21b has "
        rf"cameras \['{FRONT}'\]\)",
    ):
        SampleSource(no_map, stats, horizon=3, image_size=32)
    named = parse_config(
        {
            "max_action_dim": 24,
            "max_state_dim": 24,
            "max_views": 3,
            "data_groups": {
                "arm_b": {"v21b": {"path": str(v21b.path), "view_map": {"image_1": FRONT}}}
            },
        }
    )
    mask = SampleSource(named, stats, horizon=3, image_size=32)[0]["image_mask"]
    assert mask.tolist() == [True, False, False]


def _overwrite_float32(path, old: float, new: float) -> None:
    """Rewrites `path` uncompressed (same values), then replaces the bytes of float32 `old` (once)
    by `new`'s: a change inside the data pages, footer intact (parquet keeps no checksum here)."""
    import pyarrow.parquet as pq

    pq.write_table(pq.read_table(path), path, compression="NONE", use_dictionary=False)
    raw = path.read_bytes()
    pattern = np.float32(old).tobytes()
    assert raw.count(pattern) == 1
    path.write_bytes(raw.replace(pattern, np.float32(new).tobytes()))


@pytest.mark.parametrize("layout", ["v2.1", "v3.0", "dataset stats only"])
def test_changed_parquet_bytes_leave_the_recorded_bounds_and_name_the_episode(tmp_path, layout):
    """Parquet bytes changed after writing load silently (no checksum): the state values then leave
    the bounds the dataset recorded (per episode, else meta/stats.json), which stats computation and
    sample indexing check, naming file, episode and field."""
    import pyarrow.parquet as pq

    t = np.arange(6, dtype=np.float32)
    eps = [
        _ep("a", np.stack([10 + t, -t], 1), np.stack([t, t], 1), **{FRONT: color_frames(t)}),
        _ep("b", np.stack([20 + t, 0.25 * t], 1), np.stack([t, -t], 1), **{FRONT: color_frames(t)}),
    ]
    root = tmp_path / "ds"
    (write_lerobot_v30 if layout == "v3.0" else write_lerobot_v21)(root, eps, fps=10)
    cfg = parse_config(
        {
            "max_action_dim": 24,
            "max_state_dim": 24,
            "max_views": 3,
            "data_groups": {"arm": {"ds": {"path": str(root), "view_map": {"image_1": FRONT}}}},
        }
    )
    stats = compute_norm_stats(cfg, progress=False)  # the intact dataset passes
    (data_file,) = [
        p
        for p in root.rglob("*.parquet")
        if "data" in p.parts
        and "observation.state" in pq.read_schema(p).names
        and 22.0 in np.concatenate(pq.read_table(p).column("observation.state").to_pylist())
    ]
    _overwrite_float32(data_file, 22.0, 2200.0)  # episode 1, row 2, dim 0
    if layout == "dataset stats only":  # as v2.0: meta/stats.json, no per-episode stats
        per_episode = (root / "meta" / "episodes_stats.jsonl").read_text().splitlines()
        recs = [json.loads(line)["stats"]["observation.state"] for line in per_episode]
        lo, hi = np.min([r["min"] for r in recs], 0), np.max([r["max"] for r in recs], 0)
        (root / "meta" / "stats.json").write_text(
            json.dumps({"observation.state": {"min": lo.tolist(), "max": hi.tolist()}})
        )
        (root / "meta" / "episodes_stats.jsonl").unlink()
        recorded, episode_bounds_hit = "meta/stats.json", False
    else:
        recorded = "episodes" if layout == "v3.0" else "episodes_stats.jsonl"
        episode_bounds_hit = True
    want = (
        rf"{re.escape(data_file.name)}: episode 1: field 'observation.state': 1 of 6 rows "
        rf"outside the bounds recorded in .*{recorded} \(row 2 dim 0: 2200 not in \[20, 25\]\)"
    )
    if not episode_bounds_hit:  # the whole dataset's state dim 0 spans [10, 25]
        want = want.replace(r"\[20, 25\]", r"\[10, 25\]")
    with pytest.raises(DataError, match=want):
        compute_norm_stats(cfg, progress=False)
    with pytest.raises(DataError, match=want):
        SampleSource(cfg, stats, horizon=3, image_size=16)
    src = SampleSource(cfg, stats, horizon=3, image_size=16, skip_bad_episodes=True)
    assert [b[1] for b in src.bad_episodes] == [1] and len(src) == 7
