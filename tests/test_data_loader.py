"""The grain loader: seeded shuffle, exact resume from get_state, disjoint covering host shards,
workers, batch format for the model and in-worker tokenization."""

import json

import numpy as np
import pytest

from evojax.data.dataset_config import parse_config
from evojax.data.loader import EpochShardIndices, Loader, tokenize_batch
from evojax.data.samples import SampleSource
from evojax.data.stats import compute_norm_stats
from evojax.data.write_lerobot import write_lerobot_v21, write_lerobot_v30
from evojax.testing.frames import color_frames

CAM = "observation.images.front"


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    base = tmp_path_factory.mktemp("loader")
    eps = lambda lengths, off: [
        {
            "task": f"task {off + e}",
            "observation.state": np.full((n, 2), off + e, np.float32),
            "action": np.tile(np.arange(n, dtype=np.float32)[:, None], (1, 3)),
            CAM: color_frames(np.arange(n) + 10 * e, (16, 16)),
        }
        for e, n in enumerate(lengths)
    ]
    write_lerobot_v30(base / "a", eps([6, 4, 5], 0), episodes_per_file=2)
    write_lerobot_v21(base / "b", eps([3, 7], 10))
    cfg = parse_config(
        {
            "max_action_dim": 24,
            "max_state_dim": 24,
            "max_views": 3,
            "data_groups": {
                "arm_x": {"a": {"path": str(base / "a"), "view_map": {"image_1": CAM}}},
                "arm_y": {
                    "b": {"path": str(base / "b"), "view_map": {"image_1": CAM, "image_2": CAM}}
                },
            },
        }
    )
    return SampleSource(cfg, compute_norm_stats(cfg, progress=False), horizon=4, image_size=16)


def _take(it, n):
    return [next(it) for _ in range(n)]


def test_batch_format(source):
    assert len(source) == 7 + 5 + 6 + 4 + 8
    b = next(iter(Loader(source, 4, seed=0)))
    shapes = {k: (v.shape, v.dtype.name) for k, v in b.items()}
    assert shapes["images"] == ((4, 3, 16, 16, 3), "uint8") and shapes["image_mask"] == (
        (4, 3),
        "bool",
    )
    assert shapes["state"] == ((4, 24), "float32") and shapes["state_mask"] == ((4, 24), "bool")
    assert shapes["actions"] == ((4, 4, 24), "float32") and shapes["action_mask"] == (
        (4, 4, 24),
        "bool",
    )
    assert shapes["embodiment_id"] == ((4,), "int32") and shapes["index"] == ((4,), "int32")
    assert b["prompt"].shape == (4,)
    for k in range(4):
        s = source[int(b["index"][k])]
        for key in ("images", "image_mask", "state", "actions", "action_mask", "embodiment_id"):
            np.testing.assert_array_equal(b[key][k], s[key])
        assert b["prompt"][k] == s["prompt"]


def test_shuffle_is_seeded_and_epochs_reshuffle(source):
    n = len(source)
    idx = lambda loader, k: np.concatenate([b["index"] for b in _take(iter(loader), k)])
    a, a2, c = (
        idx(Loader(source, 5, seed=3), 6),
        idx(Loader(source, 5, seed=3), 6),
        idx(Loader(source, 5, seed=4), 6),
    )
    np.testing.assert_array_equal(a, a2)
    assert not np.array_equal(a, c)
    assert sorted(a.tolist()) == list(range(n))  # first epoch: a permutation (30 = 6 batches of 5)
    second = idx(Loader(source, 5, seed=3), 12)[n:]
    assert sorted(second.tolist()) == list(range(n)) and not np.array_equal(second, a)
    np.testing.assert_array_equal(idx(Loader(source, 5, shuffle=False), 2), np.arange(10))


def test_state_round_trip_gives_same_next_batches(source):
    it = iter(Loader(source, 3, seed=7))
    _take(it, 4)
    state = json.loads(json.dumps(it.get_state()))  # JSON-serializable
    want = _take(it, 5)
    it2 = iter(Loader(source, 3, seed=7))
    it2.set_state(state)
    got = _take(it2, 5)
    for w, g in zip(want, got):
        assert set(w) == set(g)
        for k in w:
            np.testing.assert_array_equal(w[k], g[k])


def test_two_hosts_disjoint_and_cover_the_epoch(source):
    n = len(source)
    per = n // 2
    shards = [
        np.concatenate(
            [
                b["index"]
                for b in _take(
                    iter(Loader(source, 3, seed=1, shard_index=h, shard_count=2)), per // 3
                )
            ]
        )
        for h in (0, 1)
    ]
    assert len(shards[0]) == len(shards[1]) == per
    assert not set(shards[0]) & set(shards[1])
    assert sorted(set(shards[0]) | set(shards[1])) == list(range(n))
    # uneven split: 3 hosts over 10 samples take 3 each, disjoint, from one permutation
    idx = [
        [
            EpochShardIndices(10, seed=5, shard_index=h, shard_count=3, num_epochs=1)[j]
            for j in range(3)
        ]
        for h in range(3)
    ]
    flat = sum(idx, [])
    assert len(set(flat)) == 9 and set(flat) <= set(range(10))
    with pytest.raises(ValueError, match="shard_index"):
        EpochShardIndices(10, shard_index=2, shard_count=2)


def test_workers_match_resume_and_tokenize(source):
    from evojax.data.prompt import PromptBuilder
    from evojax.data.tokenizer import load_tokenizer

    builder = PromptBuilder(load_tokenizer(), num_views=3, tokens_per_image=4, max_length=48)
    loader = Loader(source, 4, seed=2, num_workers=2, prompt_builder=builder)
    with iter(loader) as it:
        first = _take(it, 3)
        state = json.loads(json.dumps(it.get_state()))
        want = _take(it, 3)
    with iter(loader) as it2:
        it2.set_state(state)
        got = _take(it2, 3)
    for w, g in zip(want, got):
        np.testing.assert_array_equal(w["index"], g["index"])
        np.testing.assert_array_equal(w["images"], g["images"])
    b = first[0]
    assert (
        "prompt" not in b and b["input_ids"].shape == (4, 48) and b["input_ids"].dtype == np.int32
    )
    prompts = [source[int(i)]["prompt"] for i in b["index"]]
    enc = builder.encode(prompts, b["image_mask"])
    np.testing.assert_array_equal(b["input_ids"], enc["input_ids"])
    np.testing.assert_array_equal(b["attention_mask"], enc["attention_mask"])
    for k in range(4):
        np.testing.assert_array_equal(b["images"][k], source[int(b["index"][k])]["images"])
    # masked views hide their IMG_CONTEXT tokens: arm_x has one view, arm_y two
    ref = tokenize_batch(next(iter(Loader(source, 8, seed=2))), builder)
    ctx = builder.image_context_positions
    assert sorted(set(ref["image_mask"].sum(1).tolist())) == [1, 2]
    for k in range(8):
        views = int(ref["image_mask"][k].sum())
        assert (
            ref["attention_mask"][k][ctx[:views]].all()
            and not ref["attention_mask"][k][ctx[views:]].any()
        )


def _write_dataset_yaml(source, path) -> None:
    """The dataset YAML of `source`'s datasets (each with its view_map), written to `path`."""
    import yaml

    groups = {
        s.embodiment: {
            s.name: {
                "path": str(s.path),
                "view_map": {f"image_{k + 1}": v for k, v in enumerate(s.views)},
            }
        }
        for s in source.cfg.datasets
    }
    path.write_text(
        yaml.safe_dump(
            {"max_action_dim": 24, "max_state_dim": 24, "max_views": 3, "data_groups": groups}
        )
    )


def test_training_loader_feeds_jax_arrays(source, tmp_path):
    import types

    import jax
    import ml_collections
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from evojax.data.loader import make_training_loader

    _write_dataset_yaml(source, tmp_path / "data.yaml")
    c = ml_collections.ConfigDict(
        {
            "batch_size": 8,
            "seed": 0,
            "workdir": str(tmp_path / "run"),
            "data": {
                "source": "lerobot",
                "config_path": str(tmp_path / "data.yaml"),
                "num_views": 3,
                "seq_len": 48,
                "num_workers": 0,
            },
        }
    )
    ns = types.SimpleNamespace
    model_cfg = ns(backbone=ns(vision=ns(image_size=16, tokens_per_image=4)), expert=ns(horizon=4))
    tl = make_training_loader(c, model_cfg)
    assert (tmp_path / "run/norm_stats.json").exists()  # stored for the checkpoint
    first = next(tl)
    state = tl.get_state()
    b = next(tl)
    assert set(b) == {
        "images",
        "image_mask",
        "input_ids",
        "attention_mask",
        "state",
        "state_mask",
        "actions",
        "action_mask",
        "embodiment_id",
        "index",
    }
    mesh = Mesh(np.asarray(jax.devices()[:8]).reshape(8), ("data",))
    arrays = {
        k: jax.make_array_from_process_local_data(NamedSharding(mesh, PartitionSpec("data")), v)
        for k, v in b.items()
    }
    assert arrays["images"].shape == (8, 3, 16, 16, 3) and arrays["actions"].shape == (8, 4, 24)
    np.testing.assert_array_equal(np.asarray(arrays["state"]), b["state"])
    tl.set_state(state)
    np.testing.assert_array_equal(next(tl)["index"], b["index"])
    np.testing.assert_array_equal(tl.batch(0)["index"], first["index"])  # single-process order


def test_held_out_episodes_never_reach_training_batches(source, tmp_path):
    """holdout_episodes=1: the last episode of each dataset (a: episode 2, "task 2"; b: episode 1,
    "task 11") forms the held-out source; no training window, batch or epoch shows it; the norm
    stats still cover every episode."""
    import types

    import ml_collections

    from evojax.data.loader import make_training_loader

    stats = compute_norm_stats(source.cfg, progress=False)
    kw = dict(horizon=4, image_size=16, holdout_episodes=1)
    train = SampleSource(source.cfg, stats, split="train", **kw)
    held = SampleSource(source.cfg, stats, split="holdout", **kw)
    eps = lambda src: sorted((str(src.datasets[e.ds][0].path), e.ep.index) for e in src.episodes)
    a, b = (str(spec.path) for spec, _ in source.datasets)
    assert eps(held) == sorted([(a, 2), (b, 1)]) and eps(train) == sorted([(a, 0), (a, 1), (b, 0)])
    assert len(train) + len(held) == len(source)
    seen = {str(p) for batch in _take(iter(Loader(train, 4, seed=0)), 6) for p in batch["prompt"]}
    assert seen == {"task 0", "task 1", "task 10"}  # 1.5 epochs of the 16 training windows
    assert {held[k]["prompt"] for k in range(len(held))} == {"task 2", "task 11"}

    _write_dataset_yaml(source, tmp_path / "data.yaml")
    data = {"source": "lerobot", "config_path": str(tmp_path / "data.yaml"), "num_views": 3}
    data.update(seq_len=48, num_workers=0, holdout_episodes=1)
    c = ml_collections.ConfigDict({"batch_size": 4, "seed": 0, "workdir": "", "data": data})
    ns = types.SimpleNamespace
    model_cfg = ns(backbone=ns(vision=ns(image_size=16, tokens_per_image=4)), expert=ns(horizon=4))
    tl = make_training_loader(c, model_cfg)
    assert eps(tl.loader.source) == eps(train) and eps(tl.holdout) == eps(held)
    assert json.dumps(tl.norm_stats, default=np.ndarray.tolist) == json.dumps(
        stats, default=np.ndarray.tolist
    )
    # each episode's state is constant and its own: no training batch holds a held-out one
    held_states = {
        (float(w["state"][0]), int(w["embodiment_id"]))
        for w in (tl.holdout[k] for k in range(len(tl.holdout)))
    }
    batches = [next(tl) for _ in range(6)]
    trained = {
        (float(s[0]), int(e)) for b in batches for s, e in zip(b["state"], b["embodiment_id"])
    }
    assert len(held_states) == 2 and len(trained) == 3 and not trained & held_states
    batch, ok = tl.holdout_batch([0, len(tl.holdout) - 1])
    assert ok.all() and batch["input_ids"].shape == (2, 48) and "prompt" not in batch
    with pytest.raises(ValueError, match="holdout_episodes=2 holds out all of its 2 episodes"):
        SampleSource(source.cfg, stats, split="train", **dict(kw, holdout_episodes=2))


_BAD_VIDEO_WITH_WORKERS = """
import sys
from pathlib import Path

import numpy as np

from evojax.data.dataset_config import parse_config
from evojax.data.loader import Loader
from evojax.data.samples import SampleSource
from evojax.data.stats import compute_norm_stats
from evojax.data.write_lerobot import write_lerobot_v21
from evojax.testing.frames import color_frames

CAM = "observation.images.front"
if __name__ == "__main__":
    root = Path(sys.argv[1])
    write_lerobot_v21(root, [{"task": "t", "observation.state": np.zeros((4, 2), np.float32),
                              "action": np.zeros((4, 3), np.float32),
                              CAM: color_frames(np.arange(4), (16, 16))}])
    cfg = parse_config({"max_action_dim": 24, "max_state_dim": 24, "max_views": 3, "data_groups": {
        "arm": {"d": {"path": str(root), "view_map": {"image_1": CAM}}}}})
    source = SampleSource(cfg, compute_norm_stats(cfg, progress=False), horizon=4, image_size=16)
    for video in root.rglob("*.mp4"):
        video.write_bytes(b"not a video")  # indexed fine, fails when a worker decodes a frame
    with iter(Loader(source, 2, num_workers=1)) as it:
        next(it)
"""


def test_training_config_passes_strict_prompts_to_the_samples(source, tmp_path, monkeypatch):
    """data.strict_prompts (default False: the reference's empty prompt) reaches SampleSource."""
    import types

    import ml_collections

    from evojax.data import loader

    _write_dataset_yaml(source, tmp_path / "data.yaml")
    seen = []

    class Stop(Exception):
        pass

    def recorder(*args, **kwargs):
        seen.append(kwargs["strict_prompts"])
        raise Stop

    monkeypatch.setattr(loader, "SampleSource", recorder)
    ns = types.SimpleNamespace
    model_cfg = ns(backbone=ns(vision=ns(image_size=16, tokens_per_image=4)), expert=ns(horizon=4))
    for strict in (None, True):
        data = {
            "source": "lerobot",
            "config_path": str(tmp_path / "data.yaml"),
            "num_views": 3,
            "seq_len": 48,
            "num_workers": 0,
        }
        if strict is not None:
            data["strict_prompts"] = strict
        c = ml_collections.ConfigDict({"batch_size": 8, "seed": 0, "workdir": "", "data": data})
        with pytest.raises(Stop):
            loader.make_training_loader(c, model_cfg)
    assert seen == [False, True]


def test_data_error_pickles_and_reaches_the_user_from_a_loader_worker(tmp_path):
    """A DataError raised in a loader worker arrives in the main process naming file, episode and
    field (it used to fail to unpickle there: TypeError, and leaked shared memory)."""
    import pickle
    import subprocess
    import sys

    from evojax.data.lerobot import DataError

    err = pickle.loads(pickle.dumps(DataError("/d/x.parquet", 3, "action", "non-finite values")))
    assert isinstance(err, DataError)
    assert (err.path, err.episode, err.field) == ("/d/x.parquet", 3, "action")
    assert str(err) == "/d/x.parquet: episode 3: field 'action': non-finite values"
    script = tmp_path / "bad_video.py"
    script.write_text(_BAD_VIDEO_WITH_WORKERS)
    r = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "ds")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode != 0
    last = r.stderr.strip().splitlines()
    (line,) = [ln for ln in last if ln.startswith("evojax.data.video.DataError: ")]
    assert (
        "episode_000000.mp4: episode 0: field 'observation.images.front': "
        "corrupt or truncated video"
    ) in line
    assert "TypeError" not in r.stderr and "leaked" not in r.stderr
