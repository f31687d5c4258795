"""benchmarks/trace_summary.py on a small synthetic Perfetto trace: busy time per track,
time per kernel kind."""

import gzip
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def write_trace(path):
    meta = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
        {
            "ph": "M",
            "name": "thread_name",
            "pid": 1,
            "tid": 7,
            "args": {"name": "Stream #7(Compute)"},
        },
        {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
        {"ph": "M", "name": "thread_name", "pid": 2, "tid": 1, "args": {"name": "python3"}},
    ]
    kernels = (
        [("nvjet_sm90_tst_128x256", 300.0)] * 4
        + [("cudnn_generated_sdpa_fprop", 100.0)] * 2
        + [("loop_pad_fusion_3", 10.0)] * 6
        + [("input_add_reduce_fusion", 20.0)] * 2
        + [("loop_multiply_fusion_7", 40.0)] * 3
        + [("input_scatter_fusion_1", 500.0)]
    )
    events = [
        {"ph": "X", "pid": 1, "tid": 7, "ts": 1000.0 * i, "dur": d, "name": n}
        for i, (n, d) in enumerate(kernels)
    ]
    events.append({"ph": "X", "pid": 2, "tid": 1, "ts": 0.0, "dur": 99999.0, "name": "host work"})
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": meta + events}, f)


def test_kinds_and_tracks(tmp_path):
    d = tmp_path / "case" / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    write_trace(d / "vm.trace.json.gz")
    out = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "benchmarks", "trace_summary.py"),
            str(tmp_path),
            "--chunks",
            "2",
            "--top",
            "3",
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "/device:GPU:0 / Stream #7(Compute)" in out and "/host:CPU / python3" in out
    total = 4 * 300 + 2 * 100 + 6 * 10 + 2 * 20 + 3 * 40 + 500  # µs, device track only
    assert f"{total / 1e3:.2f} ms in 18 ops, {total / 2e3:.2f} ms per chunk" in out
    lines = out.splitlines()
    first = lines.index("  by kind: kernels/chunk  ms/chunk  share") + 1
    rows = lines[first : first + 6]
    kinds = {line[:28].strip(): line[28:].split() for line in rows}
    assert list(kinds) == [
        "GEMMs",
        "scatter",
        "attention (cuDNN)",
        "elementwise / loop fusions",
        "pad",
        "reduction fusions",
    ]  # by time, largest first
    assert kinds["GEMMs"] == ["2", "0.600", f"{1200 / total:.1%}"]
    assert kinds["attention (cuDNN)"] == ["1", "0.100", f"{200 / total:.1%}"]
    assert kinds["scatter"][1] == "0.250" and kinds["pad"][:2] == ["3", "0.030"]
    assert (
        kinds["reduction fusions"][1] == "0.020"
        and kinds["elementwise / loop fusions"][1] == "0.060"
    )
    assert "nvjet_sm90_tst_128x256" in lines[first + 7]  # then the top ops, largest first
