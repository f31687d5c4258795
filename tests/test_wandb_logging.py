"""Optional Weights & Biases logging, against a fake `wandb` module (the real one is not installed):
init gets the project and the config, train/eval scalars are logged at their steps, the run is
finished on every exit path, a resumed training run continues the same W&B run,
and a missing wandb is a clear error."""

import json
import os
import sys
import types

import numpy as np
import pytest
from test_training import tiny_config

from evojax.evaluation import mjx_eval
from evojax.training import metrics_log
from evojax.training.trainer import Trainer

TASK = "place_orange_in_box"


class FakeRun:
    def __init__(self, kwargs, n):
        self.kwargs = kwargs
        self.id = kwargs.get("id") or f"fake{n}"
        self.logged = []  # (data, step)
        self.finished = []  # exit codes

    def log(self, data, step=None):
        self.logged.append((dict(data), step))

    def finish(self, exit_code=None):
        self.finished.append(exit_code)


@pytest.fixture
def fake_wandb(monkeypatch):
    mod = types.ModuleType("wandb")
    mod.runs = []

    def init(**kwargs):
        run = FakeRun(kwargs, len(mod.runs))
        mod.runs.append(run)
        return run

    mod.init = init
    monkeypatch.setitem(sys.modules, "wandb", mod)
    return mod


def wb_config(workdir, **kw):
    kw = {
        "wandb_project": "evo-test",
        "wandb_entity": "lab",
        "wandb_run_name": "tiny",
        "wandb_mode": "offline",
        "eval.every": 2,
        "mfu_estimate": True,
        **kw,
    }
    return tiny_config(workdir, **kw)


def test_wandb_logs_metrics_finishes_and_resumes_the_same_run(fake_wandb, tmp_path):
    tr = Trainer(wb_config(tmp_path))
    # the MJX rollouts have their own test; only the logging is checked here: 1 of 4 episodes
    eps = mjx_eval.Episodes(
        np.array([1, 0, 0, 0], bool),
        np.full(4, 9),
        np.array([[1, 0], [1, 1], [0, 0], [1, 0]], bool),
        {},
    )
    tr.evaluate = lambda: {TASK: mjx_eval.task_row(TASK, "default", ("reach", "grasp"), eps, 1.0)}
    first = tr.run(until=2)
    (run,) = fake_wandb.runs
    kw = run.kwargs
    assert (kw["project"], kw["entity"], kw["name"], kw["mode"]) == (
        "evo-test",
        "lab",
        "tiny",
        "offline",
    )
    assert kw["dir"] == str(tmp_path) and "id" not in kw
    cfg = kw["config"]
    assert (
        cfg["wandb_project"] == "evo-test"
        and cfg["model"]["preset"] == "tiny"
        and cfg["batch_size"] == 8
    )
    json.dumps(cfg)  # plain Python values
    train = [(d, s) for d, s in run.logged if "train/loss" in d]
    assert [s for _, s in train] == [1, 2]
    assert [d["train/loss"] for d, _ in train] == first["losses"]
    assert {"train/grad_norm", "train/lr", "train/samples_per_s", "train/skipped"} <= set(
        train[0][0]
    )
    assert "train/mfu" not in train[0][0]  # no peak FLOP/s is known for a CPU
    eval_logged = {
        f"eval/{TASK}/success": 0.25,
        f"eval/{TASK}/reached_reach": 0.75,
        f"eval/{TASK}/reached_grasp": 0.25,
    }
    assert (eval_logged, 2) in run.logged
    assert run.finished == [0]
    with open(tmp_path / metrics_log.RUN_ID_FILE) as f:
        assert f.read() == run.id
    assert os.path.isdir(tmp_path / "tb")  # TensorBoard still gets the events

    resumed = Trainer(wb_config(tmp_path, resume=True))
    calls = []

    def evaluate():  # Ctrl-C during the step-4 eval: the interrupt path must finish the W&B run too
        calls.append(1)
        raise KeyboardInterrupt

    resumed.evaluate = evaluate
    with pytest.raises(SystemExit) as exc:
        resumed.run()
    assert exc.value.code == 130 and calls == [1]
    run2 = fake_wandb.runs[1]
    assert run2.kwargs["id"] == run.id and run2.kwargs["resume"] == "allow"
    assert run2.kwargs["config"]["resume"] is True
    assert [s for d, s in run2.logged if "train/loss" in d] == [3, 4]
    assert run2.finished == [130]


def test_open_writer_fresh_run_and_other_processes(fake_wandb, tmp_path, monkeypatch):
    c = wb_config(tmp_path, wandb_entity="", wandb_run_name="", wandb_mode="")
    (tmp_path / metrics_log.RUN_ID_FILE).write_text("stale")
    w = metrics_log.open_writer(
        c, {"a": 1}
    )  # not a resume: a new W&B run, whose id replaces the stored one
    (run,) = fake_wandb.runs
    assert (
        run.kwargs["entity"] is None and run.kwargs["name"] is None and run.kwargs["mode"] is None
    )
    assert "id" not in run.kwargs and run.kwargs["config"] == {"a": 1}
    assert (tmp_path / metrics_log.RUN_ID_FILE).read_text() == run.id
    w.scalars("train", {"loss": 1.5}, 7)
    w.close(1)
    w.close(1)  # idempotent
    assert run.logged == [({"train/loss": 1.5}, 7)] and run.finished == [1]
    monkeypatch.setattr(metrics_log.jax, "process_index", lambda: 1)
    w = metrics_log.open_writer(c, {})
    assert w.wandb_run is None and len(fake_wandb.runs) == 1  # only process 0 logs to W&B
    w.close()


def test_wandb_project_without_wandb_installed_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` raises ImportError
    with pytest.raises(ImportError, match=r"wandb_project.*pip install wandb"):
        Trainer(tiny_config(tmp_path, wandb_project="evo-test"))
    with pytest.raises(ValueError, match="wandb_mode"):
        Trainer(tiny_config(tmp_path, wandb_project="evo-test", wandb_mode="sometimes"))


def test_tensorboard_logging_leaves_torch_unimported(tmp_path):
    """The TensorBoard writer loads without torch (installed here: the parity tests use it) and
    writes its events; torch imports normally afterwards."""
    import subprocess

    code = (
        "import os, sys\n"
        "from evojax.training import metrics_log\n"
        "w = metrics_log._tensorboard(sys.argv[1])\n"
        "w.add_scalar('train/loss', 0.5, 1)\n"
        "w.close()\n"
        "assert 'torch' not in sys.modules, 'tensorboardX imported torch'\n"
        "assert os.listdir(os.path.join(sys.argv[1], 'tb'))\n"
        "import torch\n"
        "print('torch', torch.__version__)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)],
        capture_output=True,
        text=True,
        env=dict(
            os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        ),
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("torch ")
