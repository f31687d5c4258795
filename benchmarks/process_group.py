"""Benchmarks launched as several JAX processes (one per host of a TPU slice or a GPU cluster, or
several on one machine), the way train.py and eval.py are: the same command on every process, the
process group from the launcher (evojax.distributed: JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
JAX_PROCESS_ID, srun, a TPU slice), and `--distributed {auto,on,off}` (`add_distributed_arg`).

In a process group:
- a benchmark's cases run one after another in the launched process, not in a child process each
  (isolated.run_isolated): each child would form a new group on the coordinator's port while the
  previous case's group shuts down there. A case's peak device memory then includes what earlier
  cases left behind: launch one case at a time for its own.
- results are printed and appended to `--out` by process 0 only.
- train_step.py times one global step over every process's devices; inference.py, rollout.py and
  envs.py time each process's first local device, data_loader.py each process's loader on its own
  shard, and process 0 reports every process's rows (`gather_rows`, a `process` column).
- serving.py and convert_full.py are one process by nature and refuse a group (`refuse_group`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable

from isolated import append_jsonl  # isolated puts the repository root on sys.path

from evojax import distributed
from evojax.distributed import add_distributed_arg

__all__ = [
    "add_distributed_arg",
    "by_process",
    "forms_group",
    "gather_rows",
    "join",
    "refuse_group",
    "run_in_group",
]


def forms_group(args) -> bool:
    """Whether this launch forms a process group (`args.distributed` and the launcher's variables;
    no JAX backend is touched); exits naming the variables when they are inconsistent."""
    try:
        return distributed.should_initialize(args.distributed)
    except distributed.DistributedInitError as e:
        sys.exit(f"distributed: {e}")


_joined = False


def join(args) -> bool:
    """Joins the process group if `args.distributed` and the launcher ask for one (before anything
    touches a JAX backend; once per process, a later call returns the first one's answer); exits
    with evojax.distributed's message when it cannot be formed."""
    global _joined
    if not _joined:
        try:
            _joined = distributed.initialize(args.distributed)
        except distributed.DistributedInitError as e:
            sys.exit(f"distributed: {e}")
    return _joined


def refuse_group(args, name: str, why: str) -> None:
    """Exits with a clear message when `name` (a one-process benchmark, for reason `why`) is
    launched as a process group."""
    if forms_group(args):
        n = distributed.launcher_process_count()
        sys.exit(
            f"{name} runs as one process ({why}), but this launch forms a process group "
            f"({f'{n} processes' if n else 'from the cluster environment'}, "
            f"--distributed {args.distributed}): run it once per host without "
            f"{', '.join(distributed.LAUNCH_VARIABLES)}, or with --distributed off"
        )


def gather_rows(rows: list[dict]) -> list[dict]:
    """Every process's result rows, each with its `process` index, in process order (the same list
    on every process; one process: `rows` with process 0)."""
    import jax

    mine = [dict(r, process=jax.process_index()) for r in rows]
    return [r for per_process in distributed.allgather_json(mine) for r in per_process]


def by_process(rows: list[dict]) -> list[tuple[int, list[dict]]]:
    """(process, its rows) in process order, for one table per process."""
    procs = sorted({r.get("process", 0) for r in rows})
    return [(i, [r for r in rows if r.get("process", 0) == i]) for i in procs]


def run_in_group(
    args,
    cases: Iterable,
    run_case: Callable[[object], dict],
    report: Callable[[list[dict]], None],
    *,
    per_process: bool,
) -> None:
    """A benchmark's cases in a process group: joins it (if not yet joined), runs `run_case(case)`
    for each case in this process; process 0 appends the rows to `args.out` and `report`s them, and
    no process leaves before it has. `per_process`: each process timed its own devices, the rows of
    every process are gathered (`gather_rows`); else the rows are of global programs, the same on
    every process, and process 0's are reported. A case that fails raises, which ends the group
    (the cases run in step on every process)."""
    join(args)
    rows = [run_case(c) for c in cases]
    if per_process:
        rows = gather_rows(rows)
    if distributed.is_primary():
        for row in rows:
            append_jsonl(getattr(args, "out", None), row)
        report(rows)
    distributed.sync("benchmark_results_written")
