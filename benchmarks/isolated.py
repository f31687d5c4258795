"""Benchmark cases in child processes, so each case's peak device memory and compile are its own.

The child prints one `RESULT <json>` line (or `ERROR <json message>` and exits 1); the parent
streams the child's stderr, parses stdout and appends rows to a JSON-lines file. Launched as a
process group, benchmarks run their cases in the launched process instead
(benchmarks/process_group.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import traceback
from collections.abc import Callable

# the repository root, so `python benchmarks/X.py` imports evojax from this checkout without an
# install
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)


def xla_temp_gb(compiled) -> float:
    """XLA's temp memory (GB) of a compiled program (nan where the backend does not say)."""
    mem = compiled.memory_analysis()
    return (
        getattr(mem, "temp_size_in_bytes", float("nan")) if mem is not None else float("nan")
    ) / 1e9


def check_fits(compiled, what: str, hint: str) -> float:
    """`xla_temp_gb(compiled)`; raises where it exceeds the device memory left beside what is
    allocated already (the state, the batch), so a case that cannot fit fails right after compiling
    instead of at the allocation."""
    import jax

    temp = xla_temp_gb(compiled) * 1e9
    stats = jax.local_devices()[0].memory_stats() or {}
    limit, used = stats.get("bytes_limit"), stats.get("bytes_in_use", 0)
    if limit and temp + used > limit:
        raise RuntimeError(
            f"{what} needs {temp / 1e9:.1f} GB of XLA temp memory beside the {used / 1e9:.1f} GB "
            f"in use, the device has {limit / 1e9:.1f} GB ({hint})"
        )
    return temp / 1e9


def emit_result(case: Callable[[], dict]) -> None:
    """In the child: run `case` and print its row, or the error's first line for the parent."""
    try:
        row = case()
    except Exception as e:  # e.g. RESOURCE_EXHAUSTED at a large batch: tell the parent why
        traceback.print_exc()
        msg = str(e).strip()
        print(
            "ERROR "
            + json.dumps(
                f"{type(e).__name__}: {msg.splitlines()[0][:300]}" if msg else type(e).__name__
            ),
            flush=True,
        )
        raise SystemExit(1) from None
    print("RESULT " + json.dumps(row), flush=True)


def run_isolated(cmd: list[str], env: dict | None = None) -> tuple[dict | None, int, str]:
    """In the parent: run `cmd` (stderr streams through; `env`: the child's environment, default
    ours) -> (row or None, exit code, error message)."""
    proc = subprocess.run(
        cmd, stdout=subprocess.PIPE, text=True, env=env if env is not None else os.environ.copy()
    )
    out = proc.stdout.splitlines()
    rows = [json.loads(ln[len("RESULT ") :]) for ln in out if ln.startswith("RESULT ")]
    if proc.returncode == 0 and rows:
        return rows[0], 0, ""
    errs = [json.loads(ln[len("ERROR ") :]) for ln in out if ln.startswith("ERROR ")]
    if not errs:
        print(proc.stdout[-3000:], file=sys.stderr)
    return (
        None,
        proc.returncode,
        errs[0] if errs else "no result (crashed or killed; see stderr above)",
    )


def append_jsonl(path: str | None, row: dict) -> None:
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(row) + "\n")
