"""Where a profiled program's time goes: device (or host) op time summed by name from the Perfetto
trace that `jax.profiler.trace(DIR, create_perfetto_trace=True)` writes (`benchmarks/inference.py
--trace DIR` makes one per case).

  python benchmarks/trace_summary.py DIR [--top 25] [--chunks 3]

Prints the total busy time per trace track (GPU streams, host threads), then, on the busiest device
tracks (or host, on CPU), the time per kernel kind (GEMMs, cuDNN attention, fusions, pads, ... by
kernel name) and the top ops by summed duration: count, total ms, ms per chunk, mean µs.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys


def load_events(path: str) -> tuple[list[dict], dict[tuple[int, int], str]]:
    """Complete ('X') events and {(pid, tid): 'process / thread'} names of one
    perfetto JSON trace."""
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            procs[e["pid"]] = e["args"]["name"]
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            threads[(e["pid"], e["tid"])] = e["args"]["name"]
    names = {k: f"{procs.get(k[0], k[0])} / {v}" for k, v in threads.items()}
    return [e for e in events if e.get("ph") == "X" and "dur" in e], names


# (kind, test on the kernel name), first match wins; the rest is "elementwise / loop fusions"
KINDS = (
    ("GEMMs", lambda n: n.startswith("nvjet") or "gemm" in n.lower() or "cutlass" in n.lower()),
    ("attention (cuDNN)", lambda n: "sdpa" in n or "cudnn" in n),
    ("scatter", lambda n: "scatter" in n),
    ("pad", lambda n: "pad" in n),
    ("reduction fusions", lambda n: "reduce" in n),
    (
        "copies / memsets",
        lambda n: "memset" in n.lower() or "memcpy" in n.lower() or "copy" in n or "transpose" in n,
    ),
)


def kind_of(name: str) -> str:
    """The kernel kind of a device op's name (see KINDS)."""
    return next((kind for kind, match in KINDS if match(name)), "elementwise / loop fusions")


def summarize(path: str, top: int = 25, chunks: int = 3) -> str:
    events, names = load_events(path)
    if not events:
        raise SystemExit(f"{path}: no complete events")
    busy = collections.Counter()
    for e in events:
        busy[(e["pid"], e["tid"])] += e["dur"]
    track = lambda k: names.get(k, f"{k[0]} / {k[1]}")
    device = [k for k in busy if "/device:" in track(k).lower() or "stream" in track(k).lower()]
    xla_host = [k for k in busy if "xla" in track(k).lower()]  # CPU runs: XLA's worker threads
    focus = device or xla_host or [max(busy, key=busy.get)]
    lines = [f"{path}", "busy time per track (ms):"]
    lines += [
        f"  {busy[k] / 1e3:10.2f}  {track(k)}"
        for k in sorted(busy, key=busy.get, reverse=True)[:12]
    ]
    ops = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        if (e["pid"], e["tid"]) in focus:
            ops[e["name"]][0] += 1
            ops[e["name"]][1] += e["dur"]
    total = sum(d for _, d in ops.values())
    lines.append(
        f"top ops on {'device' if device else 'XLA host' if xla_host else 'the busiest'} tracks "
        f"({len(focus)}): "
        f"{total / 1e3:.2f} ms in {sum(n for n, _ in ops.values())} ops, "
        f"{total / 1e3 / chunks:.2f} ms per chunk"
    )
    kinds = collections.defaultdict(lambda: [0, 0.0])
    for name, (n, d) in ops.items():
        kind = kinds[kind_of(name)]
        kind[0] += n
        kind[1] += d
    lines.append(f"  by kind: {'kernels/chunk':>13} {'ms/chunk':>9} {'share':>6}")
    for kind, (n, d) in sorted(kinds.items(), key=lambda kv: kv[1][1], reverse=True):
        lines.append(
            f"  {kind:<26} {n / chunks:>7.0f} {d / 1e3 / chunks:>9.3f} {d / max(total, 1e-9):>6.1%}"
        )
    lines.append(f"  {'count':>7} {'total ms':>9} {'ms/chunk':>9} {'mean us':>8}  name")
    for name, (n, d) in sorted(ops.items(), key=lambda kv: kv[1][1], reverse=True)[:top]:
        lines.append(
            f"  {n:>7} {d / 1e3:>9.2f} {d / 1e3 / chunks:>9.3f} {d / n:>8.1f}  {name[:90]}"
        )
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("dir", help="a trace directory (searched recursively for *.trace.json.gz)")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--chunks", type=int, default=3, help="chunks the trace holds (inference.py: 3)")
    args = p.parse_args(argv)
    paths = sorted(glob.glob(os.path.join(args.dir, "**", "*.trace.json.gz"), recursive=True))
    if not paths:
        sys.exit(
            f"{args.dir}: no *.trace.json.gz "
            "(made by jax.profiler.trace(..., create_perfetto_trace=True))"
        )
    for path in paths:
        print(summarize(path, args.top, args.chunks), end="\n\n")


if __name__ == "__main__":
    main()
