"""Multi-process JAX (evojax/distributed.py). MULTI-PROCESS tests: they launch 2 JAX processes × 4
CPU devices on 127.0.0.1 (tests/multiprocess.py) and compare them with the 1-process × 8-device run
of the same config in this pytest process: training (same (data=2, fsdp=4) mesh, global batch, seed
and steps; killed, resumed and restored across process counts) and eval.py --suite=mjx (the scripted
experts and a model checkpoint). Start-up and interrupt failures use groups that only form (1 device
each), as does a benchmark run as 2 processes; the rest are unit tests of the launcher-variable
handling and of the data-position mapping."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from multiprocess import (
    ROOT,
    free_port,
    launch,
    log_tail,
    process_env,
    read_steps,
    tiny_mp_config,
    wait_all,
)

from evojax import distributed

RUN_TIMEOUT_S = 900  # a guard against a hung group only; runs take well under it
# A killed or interrupted peer is detected by the heartbeat (10 s in tiny_mp_config, 5 s in the
# groups below) or sooner by a failed collective; the survivor's exit includes its own teardown.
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


def _run_group(tmp, name, timeout=RUN_TIMEOUT_S, then_workdir=None, **overrides):
    """Runs the worker as 2 processes × 4 devices; returns its results (losses, params). With
    `then_workdir`, the same group then runs the same overrides in that workdir too: its results
    are res["then"]."""
    out = str(tmp / f"{name}.json")
    if then_workdir is not None:
        overrides = dict(overrides, then_workdir=str(then_workdir), then_out=out + ".then.json")
    argv = ["tests/multiprocess.py", out] + [f"{k}={v!r}" for k, v in overrides.items()]
    t0 = time.monotonic()
    procs = launch(argv, 2, 4, str(tmp / name))
    codes = wait_all(procs, timeout)
    assert codes == [0, 0], log_tail(str(tmp / name), 2)
    res = _load(out, overrides["workdir"])
    res["wall_s"] = time.monotonic() - t0
    if then_workdir is not None:
        res["then"] = _load(overrides["then_out"], then_workdir)
    for r in (res, res.get("then", res)):
        assert (r["process_count"], r["device_count"]) == (2, 8)
    return res


def _flat_params(trainer):
    import jax

    return _flat(jax.device_get(trainer.state.variables()["params"]))


# 2 processes vs 1 is not bitwise: gloo's cross-process all-reduce adds the two processes' partial
# sums of the gradients (and of the loss) in another order than the in-process all-reduce of 8
# devices, so the fp32 loss differs by ~1e-7 relative (measured 1.2e-7) and, after 4 Adam steps at
# lr 1e-4, the trained fp32 params by up to 9.3e-7 absolute. The frozen (bf16, never updated) params
# are bitwise.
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
def one_process(tmp_path_factory):
    """The reference: 1 process × 8 devices, same mesh and config, in this pytest process, from the
    random init of tiny_mp_config. That init is saved first as an evojax params dir (`init`): every
    other run starts from it (init_from), so no process compiles the random init (minutes on a
    loaded 2-core machine)."""
    import jax

    from evojax.checkpoint import save_checkpoint
    from evojax.training.trainer import Trainer

    wd = tmp_path_factory.mktemp("mp_ref")
    trainer = Trainer(tiny_mp_config(wd))
    init = save_checkpoint(
        str(tmp_path_factory.mktemp("mp_init") / "init"),
        trainer.model_cfg,
        jax.device_get(trainer.state.variables()),
        prompt_length=64,
    )
    summary = trainer.run()
    return {
        "workdir": wd,
        "losses": summary["losses"],
        "params": _flat_params(trainer),
        "init": init,
    }


@pytest.fixture(scope="module")
def killed_and_resumed(one_process, tmp_path_factory):
    """One 2-process run, killed and resumed, serves the equality, kill and resume tests: it trains
    to its step-2 checkpoint, process 1 is then killed (SIGKILL, by its PID), process 0 must exit
    non-zero within LOST_PROCESS_BOUND_S; a new 2-process run resumes the checkpoint (steps 3-4).
    The same resuming group then resumes the 1-process run's step-2 checkpoint (1 -> 2, a second
    Trainer in those processes): `one_resumed_in_two`."""
    tmp = tmp_path_factory.mktemp("mp_killed")
    one_wd = tmp / "one_wd"  # the 1-process run's workdir with its step-2 checkpoint only
    shutil.copytree(one_process["workdir"], one_wd)
    shutil.rmtree(one_wd / "checkpoints" / "4")
    shutil.rmtree(one_wd / "final")
    wd = tmp / "wd"
    out = str(tmp / "killed.json")
    argv = [
        "tests/multiprocess.py",
        out,
        f"workdir={str(wd)!r}",
        "hold_after_save=2",
        f"init_from={one_process['init']!r}",
    ]
    t0 = time.monotonic()
    procs = launch(argv, 2, 4, str(tmp / "killed"))
    held = out + ".held2"
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while not os.path.exists(held):
        assert all(p.poll() is None for p in procs), log_tail(str(tmp / "killed"), 2)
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
    killed_wall_s = time.monotonic() - t0
    shutil.copytree(wd, tmp / "wd_copy")  # the step-2 checkpoint, for the 2 -> 1 restore
    resumed = _run_group(
        tmp,
        "resumed",
        then_workdir=one_wd,
        workdir=str(wd),
        resume=True,
        init_from=one_process["init"],
    )
    return {
        "code0": code0,
        "lost_s": lost_s,
        "log": log_tail(str(tmp / "killed"), 2),
        "before_kill": read_steps(out),
        "resumed": resumed,
        "one_resumed_in_two": resumed.pop("then"),
        "step2_copy": tmp / "wd_copy",
        "wall_s": killed_wall_s + resumed["wall_s"],
    }


def test_two_processes_train_as_one(one_process, killed_and_resumed):
    """Steps 1-2 of the 2-process run (before the kill) and steps 3-4 (resumed from its step-2
    checkpoint) against the uninterrupted 1-process run; the final params after step 4."""
    before, resumed = killed_and_resumed["before_kill"], killed_and_resumed["resumed"]
    assert sorted(before)[:2] == [1, 2] and resumed["start_step"] == 2
    _assert_losses_close([before[1], before[2]] + resumed["losses"], one_process["losses"])
    _assert_params_equal(resumed["params"], one_process["params"])
    print(f"2-process runs (killed + resumed): {killed_and_resumed['wall_s']:.1f} s")


def test_killed_process_stops_the_other_within_the_bound(killed_and_resumed):
    assert killed_and_resumed["code0"] != 0, killed_and_resumed["log"]
    print(f"process 0 exited {killed_and_resumed['lost_s']:.1f} s after process 1 was killed")


def test_two_process_checkpoint_resumes_in_one(one_process, killed_and_resumed):
    """2 -> 1: the 2-process step-2 checkpoint resumed by one process with 8 devices."""
    from evojax.training.trainer import Trainer

    single = Trainer(
        tiny_mp_config(killed_and_resumed["step2_copy"], resume=True, init_from=one_process["init"])
    )
    assert single.start_step == 2
    summary = single.run()
    _assert_losses_close(summary["losses"], one_process["losses"][2:])
    _assert_params_equal(_flat_params(single), one_process["params"])


def test_one_process_checkpoint_resumes_in_two(one_process, killed_and_resumed):
    """1 -> 2: the 1-process step-2 checkpoint (its later checkpoint and final/ removed) resumed by
    2 processes × 4 devices (the resuming group of killed_and_resumed, its second Trainer)."""
    resumed = killed_and_resumed["one_resumed_in_two"]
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


# ---------------------------------------------------------------- start-up and interrupt failures
# These groups form (or fail to form) a process group and do nothing else: 1 device per process.

GROUP_INIT_TIMEOUT_S = 5
GROUP_HEARTBEAT_S = 5
# a start-up failure: the init time-out and the processes' start and teardown
START_FAILURE_BOUND_S = 60


def _start_group(tmp, name, envs, init_timeout_s=GROUP_INIT_TIMEOUT_S):
    """`tests/multiprocess.py --group` as one process per environment in `envs`."""
    argv = ["--group", str(tmp / name), str(init_timeout_s), str(GROUP_HEARTBEAT_S)]
    procs = []
    for i, env in enumerate(envs):
        with open(tmp / f"{name}.p{i}.log", "w") as log:
            procs.append(
                subprocess.Popen(
                    [sys.executable, "tests/multiprocess.py", *argv],
                    cwd=ROOT,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=env,
                )
            )
    return procs


def test_mismatched_process_counts_fail_at_start_with_a_clear_error(tmp_path):
    """Two groups at once: process 0 started for 2 processes with (a) process 1 started for 3: both
    fail naming both counts; (b) process 2 of 3: JAX's coordinator refuses it at once and process 0
    aborts after the init time-out. Every process exits non-zero within START_FAILURE_BOUND_S."""
    port_a, port_b = free_port(), free_port()
    t0 = time.monotonic()
    a = _start_group(
        tmp_path, "counts", [process_env(2, 0, 1, port_a), process_env(3, 1, 1, port_a)]
    )
    b = _start_group(
        tmp_path, "index", [process_env(2, 0, 1, port_b), process_env(3, 2, 1, port_b)]
    )
    codes = wait_all(a + b, START_FAILURE_BOUND_S)
    elapsed = time.monotonic() - t0
    logs = log_tail(str(tmp_path / "counts"), 2)
    assert all(c != 0 for c in codes), logs
    assert logs.count("mismatched process counts") == 2, logs
    assert "started with JAX_NUM_PROCESSES=3, process 0 with JAX_NUM_PROCESSES=2" in logs, logs
    assert "started with JAX_NUM_PROCESSES=2, process 1 with JAX_NUM_PROCESSES=3" in logs, logs
    index_logs = log_tail(str(tmp_path / "index"), 2)
    assert "process 2 of 3" in index_logs and "Unexpected task registered" in index_logs
    assert not any(tmp_path.glob("*.p[0-9]")), "a process formed a group"
    print(f"mismatched counts: every process failed within {elapsed:.1f} s")


def test_interrupted_process_exits_and_the_other_stops_within_the_bound(tmp_path):
    """SIGINT (Ctrl-C) of process 1 while both wait inside the coordination service's client: it
    exits at once with status 130, and process 0 exits non-zero within LOST_PROCESS_BOUND_S."""
    port = free_port()
    envs = [process_env(2, i, 1, port) for i in range(2)]
    procs = _start_group(tmp_path, "sigint", envs, init_timeout_s=120)
    ready = [tmp_path / f"sigint.p{i}" for i in range(2)]
    deadline = time.monotonic() + START_FAILURE_BOUND_S
    while not all(r.exists() for r in ready):
        assert all(p.poll() is None for p in procs), log_tail(str(tmp_path / "sigint"), 2)
        assert time.monotonic() < deadline, "the group did not form"
        time.sleep(0.2)
    time.sleep(0.5)  # into the blocking wait
    os.kill(procs[1].pid, signal.SIGINT)
    t_int = time.monotonic()
    try:
        code1 = procs[1].wait(timeout=10)
        code0 = procs[0].wait(timeout=LOST_PROCESS_BOUND_S)
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(
            "a process still ran after the interrupt:\n" + log_tail(str(tmp_path / "sigint"), 2)
        )
    lost_s = time.monotonic() - t_int
    logs = log_tail(str(tmp_path / "sigint"), 2)
    assert code1 == distributed.INTERRUPT_EXIT_CODE, logs
    assert "interrupted (SIGINT): process 1 of 2 exits with status 130" in logs, logs
    assert code0 != 0, logs
    print(f"process 0 exited {code0} {lost_s:.1f} s after process 1 was interrupted")


def test_eval_every_with_several_processes_fails_at_start(tmp_path, monkeypatch):
    import jax

    from evojax.training.trainer import Trainer

    monkeypatch.setattr(jax, "process_count", lambda: 2)
    with pytest.raises(ValueError, match="eval.every=2 with 2 processes.*eval.py --suite=mjx"):
        Trainer(tiny_mp_config(tmp_path / "wd", **{"eval.every": 2}))
    assert not (tmp_path / "wd").exists()  # nothing built


# ---------------------------------------------------------------- eval.py --suite=mjx

EVAL_FLAGS = [
    "--policy", "expert", "--tasks", "press_button", "--episodes-per-task", "8",
    "--num-envs", "8", "--max-steps", "21", "--image-size", "16", "--videos", "8",
]  # fmt: skip
# a model checkpoint in the loop: 2 chunks of 3 steps, 2 Euler steps per chunk
MODEL_EVAL_FLAGS = [
    "--tasks", "press_button", "--episodes-per-task", "8", "--num-envs", "8",
    "--execute-steps", "3", "--max-steps", "6", "--image-size", "16",
    "--num-inference-steps", "2", "--videos", "1",
]  # fmt: skip


def _tiny_checkpoint(path) -> str:
    """A checkpoint of the tiny model with random weights, shaped for the MJX tasks (4 action and
    6 state dims) and norm stats for them."""
    import dataclasses

    from evojax.models import evo_depth as ed
    from evojax.testing.random_weights import example_norm_stats, write_random_checkpoint

    cfg = ed.EvoDepthConfig.tiny()
    cfg = dataclasses.replace(
        cfg, expert=dataclasses.replace(cfg.expert, per_action_dim=4, state_dim=6)
    )
    return write_random_checkpoint(
        str(path), cfg, norm_stats=example_norm_stats(4, 4), prompt_length=64
    )


def test_two_process_eval_reports_the_one_process_successes(tmp_path):
    """eval.py as 2 processes × 4 devices against the 1-process × 8-device run, with the scripted
    experts (both outcomes) and with a model checkpoint (its weights replicated over both
    processes' devices): one rollout over all 8 devices, the same episodes (seeds), each counted
    once, the same per-task results; process 0 alone prints and writes. The two groups run at once,
    beside the 1-process runs in this process."""
    import eval as eval_cli

    ckpt = _tiny_checkpoint(tmp_path / "ckpt")
    runs = {"expert": EVAL_FLAGS, "model": MODEL_EVAL_FLAGS + ["--checkpoint", ckpt]}
    t0 = time.monotonic()
    groups = {
        name: launch(
            ["eval.py", *flags, "--out", str(tmp_path / f"{name}_two")], 2, 4, str(tmp_path / name)
        )
        for name, flags in runs.items()
    }
    one = {
        name: eval_cli.run_mjx(eval_cli.parse(flags + ["--out", str(tmp_path / f"{name}_one")]))
        for name, flags in runs.items()
    }
    for name, procs in groups.items():
        assert wait_all(procs, RUN_TIMEOUT_S) == [0, 0], log_tail(str(tmp_path / name), 2)
    print(
        f"2-process evals (expert, model) beside the 1-process ones: {time.monotonic() - t0:.1f} s"
    )
    key = lambda r: (r["name"], r["episodes"], r["successes"], r["mean_length"])
    gifs = lambda d: {p.name: p.read_bytes() for p in (tmp_path / d).glob("*.gif")}
    for name in runs:
        with open(tmp_path / f"{name}_two" / "results.json") as f:
            two = json.load(f)
        assert (two["processes"], two["env_devices"]) == (2, 8), name
        assert two["checkpoint"] == one[name]["checkpoint"], name
        assert two["episodes"] == one[name]["episodes"] == 8, name
        assert [key(r) for r in two["rows"]] == [key(r) for r in one[name]["rows"]], name
        with open(tmp_path / f"{name}.p0.log") as f:
            assert "press_button/default" in f.read(), name  # process 0 prints the table
        with open(tmp_path / f"{name}.p1.log") as f:
            assert "press_button" not in f.read(), name  # process 1 prints nothing of it
    assert 0 < one["expert"]["successes"] < one["expert"]["episodes"], (
        "the test wants both outcomes"
    )
    assert sorted(gifs("expert_two")) == sorted(gifs("expert_one"))
    assert len(gifs("expert_one")) == 2
    # the model-driven episode recorded (env 0, on process 0's devices): the same frames
    assert gifs("model_two") == gifs("model_one") and len(gifs("model_one")) == 1
    assert one["model"]["checkpoint"] == ckpt


# ---------------------------------------------------------------- launch-variable checks


@pytest.mark.parametrize(
    "env, message",
    [
        ({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "-1"}, r"JAX_PROCESS_ID=-1 is not in \[0, "),
        ({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "one"}, "JAX_PROCESS_ID='one': expected an"),
        ({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1.0"}, "JAX_PROCESS_ID='1.0': expected an"),
        (
            {"JAX_NUM_PROCESSES": "0", "JAX_PROCESS_ID": "0"},
            "JAX_NUM_PROCESSES=0: expected at least",
        ),
        # one process announced: no group would form, yet index 1 of 1 is a launch mistake
        ({"JAX_NUM_PROCESSES": "1", "JAX_PROCESS_ID": "1"}, r"JAX_PROCESS_ID=1 is not in \[0, "),
        ({"JAX_PROCESS_ID": "0"}, "JAX_PROCESS_ID=0 is set but JAX_NUM_PROCESSES is not"),
    ],
)
def test_bad_process_index_fails_before_any_jax_distributed_call(env, message, monkeypatch):
    import jax

    def unexpected(*a, **k):
        raise AssertionError("jax.distributed.initialize was called")

    monkeypatch.setattr(jax.distributed, "initialize", unexpected)
    for mode in ("auto", "on"):
        with pytest.raises(distributed.DistributedInitError, match=message):
            distributed.initialize(mode, env=env)
    assert not distributed.should_initialize("off", env)  # 'off' ignores the launcher


def test_process_index_error_names_the_count_and_the_valid_indices():
    env = {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "4"}
    with pytest.raises(distributed.DistributedInitError) as e:
        distributed.check_launch_variables(env)
    assert str(e.value) == (
        "JAX_PROCESS_ID=4 is not in [0, JAX_NUM_PROCESSES=4): each of the 4 processes needs a "
        "distinct index 0..3"
    )
    for pid in ("0", "3"):
        distributed.check_launch_variables(dict(env, JAX_PROCESS_ID=pid))  # valid: no error
    distributed.check_launch_variables({})  # no launcher variables: one process


# ---------------------------------------------------------------- benchmarks as 2 processes


def test_benchmark_runs_as_two_processes_and_process_0_reports_every_row(tmp_path):
    """benchmarks/data_loader.py (no device work: its group only exchanges results) as 2 processes
    through benchmarks/process_group.py, as the other benchmarks run in a group: process 0 writes
    the dataset before the others look for it, each process times its loader on its own shard,
    process 0 alone prints and appends every process's row to --out (both are given the file)."""
    out = tmp_path / "rows.jsonl"
    argv = [
        "benchmarks/data_loader.py", "--data", str(tmp_path / "data"), "--episodes", "2",
        "--frames", "8", "--size", "32", "--batch", "2", "--batches", "2", "--workers", "0",
        "--out", str(out),
    ]  # fmt: skip
    t0 = time.monotonic()
    procs = launch(argv, 2, 1, str(tmp_path / "bench"))
    assert wait_all(procs, RUN_TIMEOUT_S) == [0, 0], log_tail(str(tmp_path / "bench"), 2)
    print(f"2-process data_loader benchmark: {time.monotonic() - t0:.1f} s")
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["process"], r["workers"]) for r in rows] == [(0, 0), (1, 0)], rows
    assert all(r["samples_per_s"] > 0 and r["samples"] == rows[0]["samples"] for r in rows)
    logs = [(tmp_path / f"bench.p{i}.log").read_text() for i in range(2)]
    assert "2 processes, one shard each" in logs[0]
    assert "workers=0 threads=1 (process 0 of 2):" in logs[0]
    rates = ", ".join(f"{r['samples_per_s']:.1f}" for r in rows)
    assert f"every process: {rates}; sum" in logs[0], logs[0]
    assert logs[0].count("wrote ") == 1 and "wrote " not in logs[1]  # process 0's dataset, found
    assert "samples/s" not in logs[1]


def test_one_process_benchmarks_refuse_a_process_group(tmp_path):
    env = process_env(2, 0, 1, free_port())
    r = subprocess.run(
        [sys.executable, "benchmarks/serving.py", "--preset", "tiny"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode != 0
    assert "serving.py runs as one process (a policy server is one process on one host)" in r.stderr
    assert "2 processes" in r.stderr and "--distributed off" in r.stderr
