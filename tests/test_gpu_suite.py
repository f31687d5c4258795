"""benchmarks/gpu_suite.sh's learning-proof shrink table: what runs for the device budget left."""

import subprocess
from pathlib import Path

import pytest

SUITE = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_suite.sh"


def shrink(budget_s, tmp_path):
    cmd = f'source "{SUITE}"; eval "$(lp_shrink {budget_s})"; echo "$LP_EXECUTE_STEPS|$LP_STEPS|$LP_ABLATION"'
    out = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, check=True,
                         env={"PATH": "/usr/bin:/bin", "OUT": str(tmp_path)})
    return tuple(out.stdout.strip().splitlines()[-1].split("|"))


@pytest.mark.parametrize("budget,want", [(1800, ("4 8", "8000", "1")), (1280, ("4 8", "8000", "1")),
                                         (1279, ("4", "8000", "1")), (1140, ("4", "8000", "1")),
                                         (1139, ("4", "7000", "1")), (1054, ("4", "6000", "1")),
                                         (900, ("4", "5000", "1")), (800, ("4", "4000", "1")),
                                         (600, ("4", "4000", "0"))])
def test_lp_shrink_drops_k8_then_steps_then_the_ablation(budget, want, tmp_path):
    assert shrink(budget, tmp_path) == want
