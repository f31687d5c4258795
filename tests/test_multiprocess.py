"""Multi-process JAX (evojax/distributed.py). MULTI-PROCESS tests: they launch 2 JAX processes × 4 CPU
devices on 127.0.0.1 (tests/multiprocess.py) and compare them with the 1-process × 8-device run of the
same config in this pytest process: same (data=2, fsdp=4) mesh, global batch, seed and steps.
The rest are unit tests of the launcher-variable handling and of the data-position mapping."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from multiprocess import ROOT, free_port, launch, log_tail, process_env, tiny_mp_config, wait_all

from evojax import distributed

RUN_TIMEOUT_S = 900  # a guard against a hung group only; runs take well under it
# A killed peer is detected by the heartbeat (10 s in tiny_mp_config) or sooner by a failed collective;
# the survivor's exit includes that and its own teardown.
LOST_PROCESS_BOUND_S = 60


# ---------------------------------------------------------------- unit tests (no process group)


def test_should_initialize_follows_mode_and_launcher_variables():
    assert not distributed.should_initialize("auto", {})
    assert not distributed.should_initialize("auto", {"SLURM_NTASKS": "1"})
    assert distributed.should_initialize("auto", {"SLURM_STEP_NUM_TASKS": "4"})
    assert distributed.should_initialize("auto", {"JAX_COORDINATOR_ADDRESS": "h:1234"})
    assert distributed.should_initialize("auto", {"TPU_WORKER_HOSTNAMES": "w0,w1,w2,w3"})
    assert distributed.should_initialize("on", {})
    assert not distributed.should_initialize("off", {"JAX_COORDINATOR_ADDRESS": "h:1234"})
    with pytest.raises(ValueError, match="distributed must be one of"):
        distributed.should_initialize("yes", {})


@pytest.mark.parametrize(
    "env, message",
    [
        (
            {
                "JAX_COORDINATOR_ADDRESS": "127.0.0.1:1",
                "JAX_NUM_PROCESSES": "2",
                "JAX_PROCESS_ID": "2",
            },
            r"JAX_PROCESS_ID=2 is not in \[0, JAX_NUM_PROCESSES=2\)",
        ),
        (
            {"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1", "JAX_NUM_PROCESSES": "2"},
            "JAX_PROCESS_ID is not",
        ),
        (
            {
                "JAX_COORDINATOR_ADDRESS": "127.0.0.1:1",
                "JAX_NUM_PROCESSES": "two",
                "JAX_PROCESS_ID": "0",
            },
            "JAX_NUM_PROCESSES='two': expected an integer",
        ),
    ],
)
def test_inconsistent_launcher_variables_fail_before_connecting(env, message):
    with pytest.raises(distributed.DistributedInitError, match=message):
        distributed.initialize("auto", env=env)


def test_data_positions_map_across_process_counts_or_fail_clearly():
    state = distributed.data_state_for_process
    same = {"data": {"index": 3}, "data_shards": [{"index": 3}, {"index": 3}]}
    assert state(same, 0, 1, global_position=True) == {"index": 3}
    single = {"data": {"index": 5}}  # a checkpoint written before per-process positions existed
    assert state(single, 2, 4, global_position=True) == {"index": 5}
    sharded = {"data": {"pos": 1}, "data_shards": [{"pos": 1}, {"pos": 9}]}
    assert state(sharded, 1, 2, global_position=False) == {"pos": 9}
    # equal per-shard positions still mean other samples under another shard count
    for meta in (sharded, same):
        with pytest.raises(
            ValueError, match="per process for 2 processes; this run has 1.*cannot be mapped"
        ):
            state(meta, 0, 1, global_position=False)


# ---------------------------------------------------------------- multi-process runs


def _flat(params):
    import jax

    return {
        "/".join(str(getattr(k, "key", k)) for k in path): np.asarray(x)
        for path, x in jax.tree_util.tree_flatten_with_path(params)[0]
    }


def _load(out_json, workdir):
    """The worker's losses and the run's exported final/ params (written by process 0)."""
    from evojax.checkpoint import load_checkpoint

    with open(out_json) as f:
        res = json.load(f)
    res["params"] = _flat(load_checkpoint(os.path.join(workdir, "final"))[1]["params"])
    return res


def _run_group(tmp, name, timeout=RUN_TIMEOUT_S, **overrides):
    """Runs the worker as 2 processes × 4 devices; returns its results (losses, params)."""
    out = str(tmp / f"{name}.json")
    argv = ["tests/multiprocess.py", out] + [f"{k}={v!r}" for k, v in overrides.items()]
    t0 = time.monotonic()
    procs = launch(argv, 2, 4, str(tmp / name))
    codes = wait_all(procs, timeout)
    assert codes == [0, 0], log_tail(str(tmp / name), 2)
    res = _load(out, overrides["workdir"])
    res["wall_s"] = time.monotonic() - t0
    assert (res["process_count"], res["device_count"]) == (2, 8)
    return res


def _flat_params(trainer):
    import jax

    return _flat(jax.device_get(trainer.state.variables()["params"]))


# 2 processes vs 1 is not bitwise: gloo's cross-process all-reduce adds the two processes' partial sums
# of the gradients (and of the loss) in another order than the in-process all-reduce of 8 devices, so
# the fp32 loss differs by ~1e-7 relative (measured 1.2e-7) and, after 4 Adam steps at lr 1e-4, the
# trained fp32 params by up to 9.3e-7 absolute. The frozen (bf16, never updated) params are bitwise.
LOSS_RTOL, PARAM_ATOL = 1e-5, 1e-5


def _assert_losses_close(a, b):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=LOSS_RTOL, atol=0)


def _assert_params_equal(a, b, atol=PARAM_ATOL):
    """fp32 params within `atol`; other dtypes (the frozen bf16 params) bitwise."""
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype == np.float32:
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=atol, err_msg=k)
        else:
            assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k


@pytest.fixture(scope="module")
def init_dir(tmp_path_factory):
    """The random init of tiny_mp_config as an evojax params dir: every run below starts from it
    (init_from), so no process compiles the random init (minutes on a loaded 2-core machine)."""
    import jax

    from evojax.checkpoint import save_checkpoint
    from evojax.training.trainer import Trainer

    tmp = tmp_path_factory.mktemp("mp_init")
    trainer = Trainer(tiny_mp_config(tmp / "unused"))
    return save_checkpoint(
        str(tmp / "init"),
        trainer.model_cfg,
        jax.device_get(trainer.state.variables()),
        prompt_length=64,
    )


@pytest.fixture(scope="module")
def one_process(init_dir, tmp_path_factory):
    """The reference: 1 process × 8 devices, same mesh and config, in this pytest process."""
    from evojax.training.trainer import Trainer

    wd = tmp_path_factory.mktemp("mp_ref")
    trainer = Trainer(tiny_mp_config(wd, init_from=init_dir))
    summary = trainer.run()
    return {
        "workdir": wd,
        "losses": summary["losses"],
        "params": _flat_params(trainer),
        "init": init_dir,
    }


@pytest.fixture(scope="module")
def two_process(one_process, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mp_two")
    return _run_group(tmp, "run", workdir=str(tmp / "wd"), init_from=one_process["init"])


def test_two_processes_train_as_one(one_process, two_process):
    assert len(two_process["losses"]) == 4
    _assert_losses_close(two_process["losses"], one_process["losses"])
    _assert_params_equal(two_process["params"], one_process["params"])
    print(f"2-process run: {two_process['wall_s']:.1f} s")


def test_killed_process_stops_the_other_and_resume_reproduces_the_run(one_process, tmp_path):
    wd = tmp_path / "wd"
    out = str(tmp_path / "killed.json")
    argv = [
        "tests/multiprocess.py",
        out,
        f"workdir={str(wd)!r}",
        "hold_after_save=2",
        f"init_from={one_process['init']!r}",
    ]
    procs = launch(argv, 2, 4, str(tmp_path / "killed"))
    held = out + ".held2"
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while not os.path.exists(held):
        assert all(p.poll() is None for p in procs), log_tail(str(tmp_path / "killed"), 2)
        assert time.monotonic() < deadline, "process 1 never reached its step-2 checkpoint"
        time.sleep(0.5)
    os.kill(procs[1].pid, signal.SIGKILL)
    t_kill = time.monotonic()
    try:
        code0 = procs[0].wait(timeout=LOST_PROCESS_BOUND_S)
    except subprocess.TimeoutExpired:
        procs[0].kill()
        pytest.fail(f"process 0 still running {LOST_PROCESS_BOUND_S} s after process 1 was killed")
    lost_s = time.monotonic() - t_kill
    assert code0 != 0, log_tail(str(tmp_path / "killed"), 2)
    print(f"process 0 exited {code0} {lost_s:.1f} s after process 1 was killed")
    shutil.copytree(wd, tmp_path / "wd_copy")  # the step-2 checkpoint, for the 2 -> 1 restore below

    resumed = _run_group(
        tmp_path, "resumed", workdir=str(wd), resume=True, init_from=one_process["init"]
    )
    assert resumed["start_step"] == 2
    _assert_losses_close(resumed["losses"], one_process["losses"][2:])
    _assert_params_equal(resumed["params"], one_process["params"])

    # 2 -> 1: the 2-process step-2 checkpoint resumed by one process with 8 devices
    from evojax.training.trainer import Trainer

    single = Trainer(
        tiny_mp_config(tmp_path / "wd_copy", resume=True, init_from=one_process["init"])
    )
    assert single.start_step == 2
    summary = single.run()
    _assert_losses_close(summary["losses"], one_process["losses"][2:])
    _assert_params_equal(_flat_params(single), one_process["params"])


def test_one_process_checkpoint_resumes_in_two(one_process, tmp_path):
    wd = tmp_path / "wd"
    shutil.copytree(one_process["workdir"], wd)
    shutil.rmtree(wd / "checkpoints" / "4")  # keep the step-2 checkpoint only
    shutil.rmtree(wd / "final")
    resumed = _run_group(
        tmp_path, "resumed", workdir=str(wd), resume=True, init_from=one_process["init"]
    )
    assert resumed["start_step"] == 2
    _assert_losses_close(resumed["losses"], one_process["losses"][2:])
    _assert_params_equal(resumed["params"], one_process["params"])


def test_unreachable_coordinator_fails_at_start_with_a_clear_error(tmp_path):
    env = process_env(2, 1, 4, free_port())  # process 1 of 2; nobody runs process 0
    t0 = time.monotonic()
    r = subprocess.run(
        [
            sys.executable,
            "train.py",
            "--config=stage1",
            "--config.distributed_init_timeout_s=3",
            f"--config.workdir={tmp_path}",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    elapsed = time.monotonic() - t0
    assert r.returncode != 0
    assert "distributed: the coordinator cannot be reached" in r.stderr, r.stderr[-2000:]
    assert "process 1 of 2" in r.stderr and "within 3 s" in r.stderr
    assert elapsed < 60, elapsed
