"""Launching N JAX processes on this machine (127.0.0.1, a free port), each with M CPU devices, the
way a multi-host launcher would: JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID.

`python tests/multiprocess.py OUT.json KEY=VALUE ...` is the worker: it forms the process group with
evojax.distributed (as train.py does), trains the tiny preset with the overrides (values are Python
literals); process 0 appends each logged step's loss to OUT.json.steps as it goes and writes the
losses to OUT.json at the end, the params are the run's WORKDIR/final. `then_workdir=W then_out=O`:
the same processes then train the same overrides in workdir W too (a second Trainer in the same
group), its results in O.

`python tests/multiprocess.py --group READY INIT_TIMEOUT_S HEARTBEAT_S` only forms the group (as
train.py and eval.py do, with those time-outs), writes READY.pI and waits for a key that no process
sets: for the start-up and interrupt failure tests.
"""

from __future__ import annotations

import ast
import json
import os
import socket
import subprocess
import sys
import time

from evojax.xla_flags import without_flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_env(num_processes: int, process_id: int, local_devices: int, port: int) -> dict:
    env = dict(os.environ)
    flags = without_flags(env.get("XLA_FLAGS", ""), ["--xla_force_host_platform_device_count"])
    env.update(
        JAX_PLATFORMS="cpu",
        PYTHONPATH=ROOT + os.pathsep + env.get("PYTHONPATH", ""),
        XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={local_devices}".strip(),
        JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
        JAX_NUM_PROCESSES=str(num_processes),
        JAX_PROCESS_ID=str(process_id),
    )
    return env


def launch(
    argv: list[str],
    num_processes: int,
    local_devices: int,
    log_prefix: str,
    port: int | None = None,
) -> list[subprocess.Popen]:
    """Starts `python argv...` as process 0..N-1 of one group; stdout+stderr to
    LOG_PREFIX.pI.log."""
    port = port or free_port()
    procs = []
    for i in range(num_processes):
        with open(f"{log_prefix}.p{i}.log", "w") as log:  # the child keeps its own descriptor
            procs.append(
                subprocess.Popen(
                    [sys.executable, *argv],
                    cwd=ROOT,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=process_env(num_processes, i, local_devices, port),
                )
            )
    return procs


def wait_all(procs: list[subprocess.Popen], timeout: float) -> list[int]:
    """Return codes of all processes; kills the survivors and raises after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=max(1.0, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            for q in procs:
                if q.poll() is None:
                    q.kill()
            raise
    return codes


def log_tail(log_prefix: str, num_processes: int, chars: int = 3000) -> str:
    out = []
    for i in range(num_processes):
        with open(f"{log_prefix}.p{i}.log") as f:
            lines = [ln for ln in f if "[Gloo]" not in ln and "spmd_partitioner" not in ln]
        out.append(f"--- process {i} ---\n" + "".join(lines)[-chars:])
    return "\n".join(out)


def tiny_mp_config(workdir: str, **kw):
    """The tiny preset, stage 1, global batch 8 on a (data=2, fsdp=4) mesh, 4 steps, a checkpoint
    every 2 steps; short distributed time-outs so that a lost process ends the run in seconds."""
    sys.path.insert(0, ROOT)
    from configs.common import base_config

    c = base_config("stage1", num_steps=4)
    c.model.preset, c.model.dtype, c.model.remat, c.model.dropout = "tiny", "float32", "none", 0.0
    c.batch_size, c.lr, c.warmup_steps = 8, 1e-4, 1
    c.log_every, c.ckpt_every, c.async_checkpoints = 1, 2, False
    c.workdir, c.data.seq_len, c.progress, c.use_augmentation = str(workdir), 64, False, False
    c.mesh_shape = (2, 4, 1)
    c.distributed_init_timeout_s, c.distributed_heartbeat_timeout_s = 300, 10
    c.distributed_shutdown_timeout_s = 120
    for k, v in kw.items():
        node = c
        *parents, leaf = k.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = v
    return c


def _worker(out_path: str, overrides: list[str]) -> None:
    """Trains tiny_mp_config(**overrides) (`until=K` stops after step K; `hold_after_save=K` makes
    process 1 write OUT.json.heldK and sleep once the step-K checkpoint is saved, to be killed);
    then, with `then_workdir=W then_out=O`, the same overrides in workdir W (results in O)."""
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")  # as tests/conftest.py
    from evojax import distributed

    kw = {}
    for item in overrides:
        k, v = item.split("=", 1)
        kw[k] = ast.literal_eval(v)
    until, hold = kw.pop("until", None), kw.pop("hold_after_save", None)
    then_workdir, then_out = kw.pop("then_workdir", None), kw.pop("then_out", None)
    config = tiny_mp_config(**kw)
    distributed.initialize_from_config(config)
    from evojax.training import metrics_log

    current = {"out": out_path}
    if jax.process_index() == 0:  # each logged step as it happens, also of a run that gets killed
        scalars = metrics_log.MetricsWriter.scalars

        def record(self, prefix, values, step):
            scalars(self, prefix, values, step)
            if prefix == "train":
                with open(current["out"] + ".steps", "a") as f:
                    f.write(json.dumps({"step": step, "loss": values["loss"]}) + "\n")

        metrics_log.MetricsWriter.scalars = record

    _train(out_path, config, until, hold)
    if then_workdir is not None:
        current["out"] = then_out
        _train(then_out, tiny_mp_config(**dict(kw, workdir=then_workdir)), until, None)


def _train(out_path: str, config, until, hold) -> None:
    import jax

    from evojax import distributed
    from evojax.training.trainer import Trainer

    trainer = Trainer(config)
    if hold is not None and jax.process_index() == 1:
        save = trainer.ckpts.save

        def save_then_hold(step, *a, **k):
            out = save(step, *a, **k)
            if step == hold:
                trainer.ckpts.wait()
                open(f"{out_path}.held{hold}", "w").close()
                time.sleep(600)
            return out

        trainer.ckpts.save = save_then_hold
    summary = trainer.run(until=until)
    if jax.process_index() == 0:  # the params: the run's final/ (written by process 0)
        with open(out_path, "w") as f:
            json.dump(
                {
                    "losses": summary["losses"],
                    "steps": summary["steps"],
                    "start_step": trainer.start_step,
                    "process_count": jax.process_count(),
                    "device_count": jax.device_count(),
                },
                f,
            )
    distributed.sync("worker_results_written")


def read_steps(out_path: str) -> dict[int, float]:
    """The losses process 0 logged, by step (OUT.json.steps)."""
    with open(out_path + ".steps") as f:
        return {r["step"]: r["loss"] for r in map(json.loads, f)}


def _group_worker(ready: str, init_timeout_s: str, heartbeat_s: str) -> None:
    from evojax import distributed

    try:
        distributed.initialize(
            "auto", init_timeout_s=int(init_timeout_s), heartbeat_timeout_s=int(heartbeat_s)
        )
    except distributed.DistributedInitError as e:
        sys.exit(f"distributed: {e}")
    import jax

    open(f"{ready}.p{jax.process_index()}", "w").close()
    # blocked in the coordination service's client (C++, not the interpreter) on a key nobody sets
    distributed._client().blocking_key_value_get("tests/never_set", 600 * 1000)


if __name__ == "__main__":
    if sys.argv[1] == "--group":
        _group_worker(*sys.argv[2:])
    else:
        _worker(sys.argv[1], sys.argv[2:])
