"""Multi-process (multi-host) JAX: starting the process group, and the few host-side exchanges the
trainer and the evaluator need across processes.

One JAX process runs per host (or per GPU under SLURM); together they see one global device list and
one mesh. The process group comes from the launcher, the way JAX reads it:

- `JAX_COORDINATOR_ADDRESS` (host:port of process 0), `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID` set by
  hand or by a script;
- otherwise `jax.distributed.initialize()` with no arguments detects SLURM (`srun`), Open MPI and
  Cloud TPU pod slices itself.

`mode` (`--config.distributed`): 'auto' initializes when one of those launchers says there is more
than one process, 'on' always initializes (and fails if no process group can be found), 'off' never
does. CPU processes exchange collectives through gloo, so the same code path runs on a CPU machine.

Failure bounds: a coordinator that cannot be reached fails initialization after `init_timeout_s`;
processes started with different process counts fail initialization when they compare counts (at
once for those that joined, after `init_timeout_s` for those still waiting for a process that never
comes); a process that dies, or is interrupted (SIGINT ends it at once, `exit_on_interrupt`), is
noticed by the coordination service within `heartbeat_timeout_s`, after which the survivors stop
with an error (a collective that loses its peer fails sooner).
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from typing import Any

import numpy as np

DISTRIBUTED_MODES = ("auto", "on", "off")
# environment variable -> what it holds, for error messages and docs
LAUNCH_VARIABLES = {
    "JAX_COORDINATOR_ADDRESS": "host:port of process 0's coordination service",
    "JAX_NUM_PROCESSES": "number of processes",
    "JAX_PROCESS_ID": "this process's index in [0, JAX_NUM_PROCESSES)",
}


class DistributedInitError(RuntimeError):
    """The process group could not be formed (bad variables, unreachable coordinator, wrong
    counts)."""


def _int_env(name: str, env) -> int | None:
    raw = env.get(name, "")
    if raw == "":
        return None
    try:
        return int(raw)
    except ValueError:
        raise DistributedInitError(
            f"{name}={raw!r}: expected an integer ({LAUNCH_VARIABLES[name]})"
        ) from None


def launcher_process_count(env=None) -> int | None:
    """The number of processes a launcher announces in the environment, or None when none does.

    Explicit variables first (JAX_NUM_PROCESSES, or 0 for 'some' when only JAX_COORDINATOR_ADDRESS
    is set), then SLURM's step size (set by `srun`), Open MPI's world size and a TPU slice's worker
    list.
    """
    env = os.environ if env is None else env
    n = _int_env("JAX_NUM_PROCESSES", env)
    if n is not None:
        return n
    if env.get("JAX_COORDINATOR_ADDRESS"):
        return 0  # the count is left to jax's cluster detection
    for name in ("SLURM_STEP_NUM_TASKS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        if env.get(name, "").isdigit():
            return int(env[name])
    hosts = env.get("TPU_PROCESS_ADDRESSES") or env.get("TPU_WORKER_HOSTNAMES")
    if hosts:
        return len([h for h in hosts.split(",") if h.strip()])
    return None


def check_launch_variables(env=None) -> None:
    """DistributedInitError naming the variables and their values when JAX_NUM_PROCESSES and
    JAX_PROCESS_ID are not integers, come one without the other, or the index is not in
    [0, JAX_NUM_PROCESSES): before any jax.distributed call, on every process."""
    env = os.environ if env is None else env
    num = _int_env("JAX_NUM_PROCESSES", env)
    pid = _int_env("JAX_PROCESS_ID", env)
    if (num is None) != (pid is None):
        given, missing = (
            ("JAX_PROCESS_ID", "JAX_NUM_PROCESSES")
            if num is None
            else ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
        )
        raise DistributedInitError(
            f"{given}={env[given]} is set but {missing} is not; set all three "
            f"({', '.join(LAUNCH_VARIABLES)}) or let the launcher provide them"
        )
    if num is not None and num < 1:
        raise DistributedInitError(f"JAX_NUM_PROCESSES={num}: expected at least 1")
    if num is not None and not 0 <= pid < num:
        raise DistributedInitError(
            f"JAX_PROCESS_ID={pid} is not in [0, JAX_NUM_PROCESSES={num}): each of the "
            f"{num} processes needs a distinct index 0..{num - 1}"
        )


def should_initialize(mode: str, env=None) -> bool:
    """Whether `initialize(mode)` starts a process group in this environment. Unless `mode` is
    'off', inconsistent launch variables raise DistributedInitError (`check_launch_variables`)."""
    if mode not in DISTRIBUTED_MODES:
        raise ValueError(f"distributed must be one of {DISTRIBUTED_MODES}, got {mode!r}")
    if mode == "off":
        return False
    check_launch_variables(env)
    if mode == "on":
        return True
    n = launcher_process_count(env)
    return n is not None and n != 1


def add_distributed_arg(parser) -> None:
    """`--distributed {auto,on,off}` (args.distributed): the command-line form of train.py's
    `--config.distributed`, for eval.py and the benchmarks."""
    parser.add_argument(
        "--distributed",
        choices=DISTRIBUTED_MODES,
        default="auto",
        help="auto: join a process group when the launcher's variables announce several processes "
        "(JAX_COORDINATOR_ADDRESS/JAX_NUM_PROCESSES/JAX_PROCESS_ID, srun, a TPU slice); on: "
        "always join one; off: run as a single process",
    )


def initialize(
    mode: str = "auto",
    *,
    init_timeout_s: int = 300,
    heartbeat_timeout_s: int = 100,
    shutdown_timeout_s: int = 300,
    env=None,
) -> bool:
    """Starts JAX's multi-controller runtime if `mode` and the environment ask for it (see the
    module docstring). Must run before anything touches a JAX backend. Returns whether it
    initialized.

    Raises DistributedInitError with the addresses and counts involved when the variables are
    inconsistent, the coordinator cannot be reached within `init_timeout_s`, or the process count
    JAX ends up with differs from the one the launcher announced.
    """
    global _sync_timeout_s
    env = os.environ if env is None else env
    if not should_initialize(mode, env):
        return False
    import jax

    _sync_timeout_s = max(int(init_timeout_s), 1)

    address = env.get("JAX_COORDINATOR_ADDRESS") or None
    num = _int_env("JAX_NUM_PROCESSES", env)  # checked by should_initialize
    pid = _int_env("JAX_PROCESS_ID", env)
    # CPU processes run their cross-process collectives through gloo (no effect on GPU/TPU devices)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    where = (
        f"coordinator {address or '(from the cluster environment)'}, "
        f"process {pid if pid is not None else '?'} of {num if num is not None else '?'}"
    )
    print(
        f"evojax.distributed: joining the process group ({where}, timeout {init_timeout_s} s)",
        file=sys.stderr,
        flush=True,
    )
    if address is not None and pid not in (None, 0):
        # JAX's client aborts the process (no Python exception) when it cannot register in time
        _wait_for_coordinator(address, init_timeout_s, where)
    try:
        jax.distributed.initialize(
            coordinator_address=address,
            num_processes=num,
            process_id=pid,
            initialization_timeout=int(init_timeout_s),
            heartbeat_timeout_seconds=int(heartbeat_timeout_s),
            shutdown_timeout_seconds=int(shutdown_timeout_s),
        )
        if num is not None:  # before the backend: a CPU client waits for JAX_NUM_PROCESSES peers
            _check_process_counts(num, pid, init_timeout_s, where)
        count = jax.process_count()  # forms the global device list: every process must have joined
    except DistributedInitError:
        raise
    except Exception as e:
        raise DistributedInitError(
            f"jax.distributed.initialize failed ({where}, timeout {init_timeout_s} s): {e}. "
            "Check that process 0 runs and is reachable at that address, and that every process "
            "was started with the same JAX_NUM_PROCESSES and a distinct JAX_PROCESS_ID"
        ) from e
    expected = launcher_process_count(env)
    if expected and count != expected:
        raise DistributedInitError(
            f"the launcher announced {expected} processes but JAX formed a group of "
            f"{count} ({where}): every process must be started with the same count"
        )
    local = allgather_json(jax.local_device_count())
    if len(set(local)) != 1:
        raise DistributedInitError(
            f"processes see different numbers of local devices {local}: one mesh "
            "needs the same count on every process"
        )
    exit_on_interrupt()
    sys.excepthook = _exit_on_uncaught_exception
    return True


def _exit_on_uncaught_exception(exc_type, exc, tb) -> None:
    """An uncaught exception in a process of a group: its traceback, then an immediate exit
    (status 1). A normal exit would first wait in JAX's shutdown barrier for the other processes
    (up to `shutdown_timeout_s`) while they wait for this one in their next collective; gone at
    once, it is noticed within the heartbeat time-out."""
    import jax

    sys.__excepthook__(exc_type, exc, tb)
    print(
        f"evojax.distributed: process {jax.process_index()} of {jax.process_count()} failed "
        f"({exc_type.__name__}) and exits now; the others stop once they notice it is gone",
        file=sys.stderr,
        flush=True,
    )
    sys.stdout.flush()
    os._exit(1)


def _check_process_counts(num: int, pid: int, timeout_s: float, where: str) -> None:
    """Every process publishes the JAX_NUM_PROCESSES it was started with; each compares its own with
    process 0's (the coordinator's, which the group was formed with) and process 0 with everyone's.
    DistributedInitError naming both counts on a mismatch, or after `timeout_s` when a process of
    process 0's count never publishes (it was started with another JAX_PROCESS_ID range or died)."""
    client, ms = _client(), int(1000 * timeout_s)
    key = "evojax/init/num_processes"
    client.key_value_set(f"{key}/{pid}", str(num))
    peers = range(num) if pid == 0 else [0]
    for i in peers:
        try:
            theirs = int(client.blocking_key_value_get(f"{key}/{i}", ms))
        except Exception as e:
            raise DistributedInitError(
                f"process {i} did not join within {timeout_s} s ({where}): {e}. Every process must "
                f"be started with the same JAX_NUM_PROCESSES={num} and a distinct JAX_PROCESS_ID"
            ) from None
        if theirs != num:
            raise DistributedInitError(
                f"mismatched process counts: this process (process {pid}) was started with "
                f"JAX_NUM_PROCESSES={num}, process {i} with JAX_NUM_PROCESSES={theirs} "
                f"({where}): every process must be started with the same count"
            )


# Exit status of a process of a group stopped by SIGINT (Ctrl-C): 128 + SIGINT, as shells report it.
INTERRUPT_EXIT_CODE = 130


def exit_on_interrupt() -> None:
    """SIGINT (Ctrl-C) ends this process at once with INTERRUPT_EXIT_CODE, from a watcher thread, so
    also while the main thread waits inside a collective or a barrier. A process of a group cannot
    save a checkpoint or leave cleanly on its own (both need every process), and waiting for that
    would hang the group; without it, the others notice the lost process within the heartbeat
    time-out (sooner when a collective loses its peer, at once when process 0, which runs the
    coordination service, is the one stopped) and exit with an error. Runs resume from their last
    periodic checkpoint."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return  # signal handlers can only be installed from the main thread
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.signal(signal.SIGINT, lambda *_: None)  # the watcher below acts; the main thread goes on
    signal.set_wakeup_fd(write_fd)

    def watch():
        while True:
            signum = os.read(read_fd, 1)
            if signum and signum[0] == signal.SIGINT:
                import jax

                print(
                    f"evojax.distributed: interrupted (SIGINT): process {jax.process_index()} of "
                    f"{jax.process_count()} exits with status {INTERRUPT_EXIT_CODE}; the others "
                    "stop once they notice it is gone",
                    file=sys.stderr,
                    flush=True,
                )
                sys.stdout.flush()
                os._exit(INTERRUPT_EXIT_CODE)

    threading.Thread(target=watch, name="evojax-sigint", daemon=True).start()


def _wait_for_coordinator(address: str, timeout_s: float, where: str) -> None:
    """Returns once a TCP connection to `address` (host:port) succeeds; DistributedInitError after
    `timeout_s` seconds of refused or unanswered connections."""
    host, _, port = address.rpartition(":")
    host = host.strip("[]")
    deadline = time.monotonic() + float(timeout_s)
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=max(0.1, min(5.0, timeout_s))):
                return
        except OSError as e:
            if time.monotonic() >= deadline:
                raise DistributedInitError(
                    f"the coordinator cannot be reached ({where}) within {timeout_s} s: {e}. "
                    f"Check that process 0 runs and that this host can reach {address}"
                ) from None
            time.sleep(0.2)


def initialize_from_config(config) -> bool:
    """`initialize` with the config's `distributed*` fields (configs/common.py)."""
    get = lambda k, default: config.get(k, default)
    return initialize(
        get("distributed", "auto"),
        init_timeout_s=get("distributed_init_timeout_s", 300),
        heartbeat_timeout_s=get("distributed_heartbeat_timeout_s", 100),
        shutdown_timeout_s=get("distributed_shutdown_timeout_s", 300),
    )


def is_primary() -> bool:
    """Process 0: the one that logs, prints and writes run-level files."""
    import jax

    return jax.process_index() == 0


# Host-side exchanges (barriers, gathered JSON) go through the coordination service rather than a
# device collective: a CPU (gloo) collective whose peer is late fails after gloo's own fixed
# time-out, shorter than the time by which processes can drift apart (one compiles while another
# hits its cache, one evaluates more tasks).
_sync_timeout_s = 300
_exchange_count = 0


def _client():
    from jax._src import distributed as jax_distributed  # the client orbax's barriers use as well

    client = jax_distributed.global_state.client
    if client is None:
        raise RuntimeError(
            "several JAX processes but no jax.distributed client: call "
            "evojax.distributed.initialize first"
        )
    return client


def _next_id(name: str) -> str:
    global _exchange_count
    _exchange_count += 1  # every process makes the same sequence of exchanges
    return f"evojax/{name}/{_exchange_count}"


def sync(name: str, timeout_s: float | None = None) -> None:
    """A barrier of all processes (no-op for one), e.g. so that no process leaves before process 0
    has written the run's files. Fails after `timeout_s` (default: the initialization time-out)."""
    import jax

    if jax.process_count() > 1:
        _client().wait_at_barrier(_next_id(name), int(1000 * (timeout_s or _sync_timeout_s)))


def allgather_json(obj: Any, timeout_s: float | None = None) -> list:
    """Every process's `obj` (JSON-serializable), as a list indexed by process; identical on all."""
    import jax

    if jax.process_count() == 1:
        return [json.loads(json.dumps(obj))]
    key, client = _next_id("gather"), _client()
    client.key_value_set(f"{key}/{jax.process_index()}", json.dumps(obj))
    ms = int(1000 * (timeout_s or _sync_timeout_s))
    out = [
        json.loads(client.blocking_key_value_get(f"{key}/{i}", ms))
        for i in range(jax.process_count())
    ]
    sync(f"{key}/read", timeout_s)  # all have read: the keys could be deleted now
    return out


def fetch(tree: Any) -> Any:
    """Numpy copies of a tree of global jax.Arrays on every process (gathers arrays whose shards
    live on other processes; a collective, so every process must call it)."""
    import jax

    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.sharding import NamedSharding, PartitionSpec

    meshes = {
        x.sharding.mesh
        for x in jax.tree_util.tree_leaves(tree)
        if isinstance(x.sharding, NamedSharding)
    }
    if len(meshes) != 1:
        raise ValueError(f"fetch: expected arrays on one mesh, got {len(meshes)}")
    repl = NamedSharding(meshes.pop(), PartitionSpec())
    # one program replicates every leaf (a gather per leaf would compile once per shape)
    out_sh = jax.tree_util.tree_map(lambda _: repl, tree)
    gather = jax.jit(lambda t: t, out_shardings=out_sh).lower(tree).compile()
    # the gather is a device collective: start it together, once this process's inputs are computed
    # (processes finish the computations before it at different times, gloo waits 30 s at most)
    jax.block_until_ready(tree)
    sync("fetch")
    return jax.tree_util.tree_map(np.asarray, gather(tree))


def replicate(tree: Any, mesh) -> Any:
    """Host values that are the same on every process (numpy arrays, local jax.Arrays, PRNG keys)
    -> global jax.Arrays replicated on `mesh` (which may span every process's devices), each process
    filling its own devices (`jax.make_array_from_callback`). What a jitted function over a
    multi-process mesh takes instead of process-local arrays."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    repl = NamedSharding(mesh, PartitionSpec())

    def one(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = one(jax.random.key_data(x))
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, repl, lambda index: host[index])

    return jax.tree_util.tree_map(one, tree)


def check_process_rows(sharding, global_rows: int) -> None:
    """The trainer's sources give process i rows [i·R, (i+1)·R) of each global batch (R = rows per
    process); raises if the batch sharding gives this process other rows (a device order in which
    processes do not own contiguous, ordered blocks of the batch axis)."""
    import jax

    n, i = jax.process_count(), jax.process_index()
    if n == 1:
        return
    if global_rows % n:
        raise ValueError(f"global batch {global_rows} is not divisible by {n} processes")
    per = global_rows // n
    idx = sharding.addressable_devices_indices_map((global_rows,))
    starts = sorted({(s[0].start or 0) for s in idx.values()})
    stops = sorted({(s[0].stop if s[0].stop is not None else global_rows) for s in idx.values()})
    if starts[0] != i * per or stops[-1] != (i + 1) * per:
        raise ValueError(
            f"process {i} of {n} holds batch rows [{starts[0]}, {stops[-1]}) but reads rows "
            f"[{i * per}, {(i + 1) * per}): the mesh must order devices by process"
        )


def data_state_for_process(meta: dict, index: int, count: int, *, global_position: bool) -> dict:
    """The data-iterator state process `index` of `count` resumes from, out of a checkpoint's meta.

    A checkpoint holds one state per process that wrote it (`data_shards`) and `data` (process 0's,
    the only one of single-process checkpoints). Same count: each process takes its own. Another
    count: only for a source whose position is global (`global_position`: the same global batch
    index on every process, as the synthetic source's), else a ValueError saying why; a sharded
    loader's position counts samples of its own shard, which another shard count splits otherwise.
    """
    shards = meta.get("data_shards") or [meta["data"]]
    if len(shards) == count:
        return shards[index]
    if global_position and all(s == shards[0] for s in shards):
        return shards[0]
    raise ValueError(
        f"the checkpoint's data positions are per process for {len(shards)} processes; this "
        f"run has {count} and its data source's positions are per shard, so they cannot be "
        f"mapped. Resume with {len(shards)} processes"
    )
