"""The held-out metric: its arithmetic (per action dim, per stage, masking, the executed steps),
and a tiny training on LeRobot data with held-out episodes that logs it, the same on 8 devices."""

import numpy as np
import pytest
import yaml
from test_training import tiny_config

from evojax.training import holdout, metrics_log
from evojax.training.holdout import holdout_mse
from evojax.training.trainer import Trainer

CAM = "observation.images.front"


def test_mse_per_dim_per_stage_over_the_executed_unmasked_entries():
    actions = np.zeros((3, 4, 3))
    chunk = np.zeros((3, 4, 3))
    chunk[:, :, 0] = [[1.0], [2.0], [3.0]]  # dim 0 errs by n + 1 in window n
    chunk[:, :, 1] = 10.0  # dim 1: masked out
    chunk[0, :, 2] = [2.0, 2.0, 99.0, 99.0]  # steps 2, 3 are not executed (K = 2)
    chunk[2, :, 2] = -4.0
    mask = np.ones((3, 3), bool)
    mask[:, 1] = False
    mask[1, 2] = False  # window 1 has two native dims
    got = holdout_mse(chunk, actions, mask, 2, stages=["reach", None, "grasp"])
    want = {
        "mse": (2 * (1 + 4) + 2 * (9 + 16) + 2 * 4) / 10,
        "mse_dim0": (1 + 4 + 9) / 3,
        "mse_dim2": (4 + 16) / 2,
        "mse_reach": (1 + 4) / 2,
        "mse_grasp": (9 + 16) / 2,
    }
    assert got.keys() == want.keys()  # no dim 1 (never native), no stage for window 1
    for k, v in want.items():
        assert got[k] == pytest.approx(v), k
    # valid rows only; a (N, H, D) mask; a stage without valid rows is left out
    got = holdout_mse(
        chunk, actions, np.broadcast_to(mask[:, None], (3, 4, 3)), 2, ["reach", None, "grasp"],
        valid=[True, True, False],
    )  # fmt: skip
    assert got == pytest.approx({"mse": 3.0, "mse_dim0": 2.5, "mse_dim2": 4.0, "mse_reach": 2.5})
    assert holdout_mse(chunk, actions, mask, 9)["mse_dim2"] == pytest.approx(
        (2 * 4 + 2 * 99**2 + 4 * 16) / 8
    )  # K beyond the horizon: every step
    assert holdout.describe(got) == "mse 3 (dims 2.5 4; reach 2.5)"
    with pytest.raises(ValueError, match="no valid"):
        holdout_mse(chunk, actions, np.zeros((3, 3), bool), 2)


def _episodes(lengths, state_dim, action_dim, names, seed):
    rng = np.random.default_rng(seed)
    return [
        {
            "task": f"task {e % 2}",
            "observation.state": rng.normal(size=(n, state_dim)).astype(np.float32),
            "action": rng.uniform(-1, 1, (n, action_dim)).astype(np.float32),
            **({"stage": np.minimum(np.arange(n) // 2, len(names) - 1)} if names else {}),
            CAM: rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8),
        }
        for e, n in enumerate(lengths)
    ]


@pytest.fixture(scope="module")
def data_yaml(tmp_path_factory):
    """Three datasets with 2 held-out episodes each: stages reach/grasp/place (v3.0), reach/push
    (v2.1, 3 action dims), none (v3.0)."""
    from evojax.data.write_lerobot import write_lerobot_v21, write_lerobot_v30

    base = tmp_path_factory.mktemp("holdout")
    kw = dict(video_keys=[])
    names = {"a": ["reach", "grasp", "place"], "b": ["reach", "push"]}
    write_lerobot_v30(
        base / "a", _episodes([6, 7, 5, 8, 6], 4, 4, names["a"], 0),
        feature_names={"stage": names["a"]}, **kw,
    )  # fmt: skip
    write_lerobot_v21(
        base / "b", _episodes([5, 6, 4], 4, 3, names["b"], 1),
        feature_names={"stage": names["b"]}, **kw,
    )  # fmt: skip
    write_lerobot_v30(base / "c", _episodes([5, 4, 6], 4, 4, None, 2), **kw)
    groups = {
        "arm": {k: {"path": str(base / k), "view_map": {"image_1": CAM}} for k in ("a", "c")},
        "arm3": {"b": {"path": str(base / "b"), "view_map": {"image_1": CAM}}},
    }
    path = base / "data.yaml"
    path.write_text(
        yaml.safe_dump(
            {"max_action_dim": 24, "max_state_dim": 24, "max_views": 3, "data_groups": groups}
        )
    )
    return path


def holdout_config(workdir, data_yaml, **kw):
    return tiny_config(
        workdir,
        **{
            "data.source": "lerobot",
            "data.config_path": str(data_yaml),
            "data.num_workers": 0,
            "data.holdout_episodes": 2,
            "holdout_every": 3,
            "holdout_samples": 12,  # 2 batches of 8, the last padded
            "eval.execute_steps": 3,
            "model.num_inference_steps": 2,
            "ckpt_every": 100,
            **kw,
        },
    )


@pytest.fixture(scope="module")
def trained(data_yaml, tmp_path_factory):
    """A 4-step tiny training with holdout_every=3 (measured at steps 3 and 4, the last), and the
    metric of its initial weights; the logged scalars."""
    logged = []
    scalars = metrics_log.MetricsWriter.scalars

    def record(self, prefix, values, step):
        logged.append((prefix, dict(values), step))
        return scalars(self, prefix, values, step)

    mp = pytest.MonkeyPatch()
    mp.setattr(metrics_log.MetricsWriter, "scalars", record)
    try:
        tr = Trainer(holdout_config(tmp_path_factory.mktemp("wd1"), data_yaml))
        initial = tr.holdout_metrics()
        tr.run()
    finally:
        mp.undo()
    return tr, initial, logged


def test_training_logs_the_held_out_metric(trained, capfd):
    tr, initial, logged = trained
    keys = {"mse", *(f"mse_dim{d}" for d in range(4))}
    keys |= {f"mse_{s}" for s in ("reach", "grasp", "place", "push")}
    assert initial.keys() == keys and all(np.isfinite(v) and v > 0 for v in initial.values())
    assert [s for s, _ in tr.holdout_history] == [3, 4]
    for _, m in tr.holdout_history:
        assert m.keys() == keys and all(np.isfinite(v) for v in m.values())
    assert [(s, v) for p, v, s in logged if p == "holdout"] == tr.holdout_history
    src = tr.source.holdout
    assert len(src.episodes) == 6 and len(src) == (9 + 7) + (7 + 5) + (5 + 7)  # N + 1 each
    assert sorted(e.ep.index for e in src.episodes) == [1, 1, 2, 2, 3, 4]
    assert sorted(e.ep.index for e in tr.source.loader.source.episodes) == [0, 0, 0, 1, 2]
    ks, stages, valid, _ = tr._holdout
    assert len(ks) == 16 and valid.sum() == 12 and len(set(ks[valid].tolist())) == 12
    assert {src.locate(int(k))[0] for k in ks} == set(range(6))  # spread over every episode


def test_held_out_metric_is_the_same_on_8_devices(trained, data_yaml, tmp_path):
    _, initial, _ = trained
    tr8 = Trainer(holdout_config(tmp_path, data_yaml, mesh_shape=(2, 2, 2)))
    got = tr8.holdout_metrics()
    assert got.keys() == initial.keys()
    for k, v in initial.items():
        assert got[k] == pytest.approx(v, rel=1e-4), k
