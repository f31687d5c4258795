"""Test setup: CPU-only JAX with 8 simulated devices, fp32 matmuls at full precision, a compile
cache; the `slow` marks and the work units of `--dist loadfile`."""

import atexit
import os
import shutil
import subprocess
import sys
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from evojax.xla_flags import add_xla_flags, flag_name, use_cpu_mjx_flags, without_flags

# Append (never clobber) the XLA flags the suite needs: 8 simulated devices, MJX's CPU fast path.
add_xla_flags("--xla_force_host_platform_device_count=8")
use_cpu_mjx_flags()

# The suite compiles hundreds of small programs and runs each a few times, so compilation dominates
# it: XLA's CPU backend skips its LLVM optimization passes (the suite takes a third less CPU time)
# and generates each program's code as one LLVM module (split in parallel parts, it costs 12% more
# compile CPU time, on two cores that are already busy). Results stay within every test's
# tolerance; bitwise comparisons of two different programs may not hold without the passes, so
# tests marked `default_xla` run in a subprocess without these flags (`pytest_pyfunc_call` below).
# EVOJAX_TEST_DEFAULT_XLA=1 runs the whole session without them.
FAST_COMPILE_XLA_FLAGS = (
    "--xla_backend_optimization_level=0",
    "--xla_llvm_disable_expensive_passes=true",
    "--xla_cpu_parallel_codegen_split_count=1",
)
DEFAULT_XLA_ENV = "EVOJAX_TEST_DEFAULT_XLA"
FAST_COMPILE = os.environ.get(DEFAULT_XLA_ENV) != "1"
if FAST_COMPILE:
    add_xla_flags(*FAST_COMPILE_XLA_FLAGS)
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# Read by jax at import, here and in every subprocess a test starts (they inherit the environment).
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
# One compilation cache for the session, shared by both xdist workers (they inherit the controller's
# environment) and the subprocesses: a program is compiled once, whichever process or Trainer asks
# for it again reads it. Every program is cached (no minimum compile time or size). A cache dir
# given in the environment is used as it is and kept; the session's own is removed at exit.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache_dir = tempfile.mkdtemp(prefix="evojax-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache_dir
    atexit.register(shutil.rmtree, _cache_dir, ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

# The costliest files (minutes each on 2 cores), heaviest first. `make test` runs each file whole on
# one of two workers (`--dist loadfile --no-loadscope-reorder`, files in collection order), so these
# start first and the short files fill in around them: both workers finish at about the same time.
HEAVY_FILES_FIRST = (
    "test_multiprocess.py",
    "test_training.py",
    "test_eval.py",
    "test_envs_warp.py",
    "test_envs_tasks.py",
    "test_train_eval_inputs.py",
    "test_evo_depth.py",
)


# Tests that must take minutes on 2 cores (2-process groups that train or roll out, each compiling
# its programs), marked `slow` here rather than in their file. `-m "not slow"` leaves them out; the
# default run includes them.
SLOW_TESTS = {
    "test_multiprocess.py": (
        "test_two_processes_train_as_one",
        "test_killed_process_stops_the_other_within_the_bound",
        "test_two_process_checkpoint_resumes_in_one",
        "test_one_process_checkpoint_resumes_in_two",
        "test_two_process_eval_reports_the_one_process_successes",
    ),
}

# `--dist loadfile` gives each file to one worker whole (its module fixtures are built once). A file
# named here is two work units, so both workers can take a share of it: the tests named (sharing no
# module fixture with the rest of the file) form the second unit.
SPLIT_FILES = {
    "test_multiprocess.py": (
        "test_should_initialize_follows_mode_and_launcher_variables",
        "test_inconsistent_launcher_variables_fail_before_connecting",
        "test_data_positions_map_across_process_counts_or_fail_clearly",
        "test_unreachable_coordinator_fails_at_start_with_a_clear_error",
        "test_mismatched_process_counts_fail_at_start_with_a_clear_error",
        "test_interrupted_process_exits_and_the_other_stops_within_the_bound",
        "test_eval_every_with_several_processes_fails_at_start",
        "test_two_process_eval_reports_the_one_process_successes",
        "test_bad_process_index_fails_before_any_jax_distributed_call",
        "test_process_index_error_names_the_count_and_the_valid_indices",
        "test_benchmark_runs_as_two_processes_and_process_0_reports_every_row",
        "test_one_process_benchmarks_refuse_a_process_group",
    ),
}


def _test_name(nodeid: str) -> str:
    """'tests/f.py::test_x[a-b]' -> 'test_x'."""
    return nodeid.split("::")[-1].split("[")[0]


def work_unit(nodeid: str) -> str:
    """The `--dist loadfile` work unit of a test: its file, or the file's second unit."""
    path = nodeid.split("::", 1)[0]
    if _test_name(nodeid) in SPLIT_FILES.get(os.path.basename(path), ()):
        return path + "::split"
    return path


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class SplitFileScheduling(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return work_unit(nodeid)

    return SplitFileScheduling(config, log)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: others keep order
    for item in items:
        if _test_name(item.nodeid) in SLOW_TESTS.get(item.path.name, ()):
            item.add_marker(pytest.mark.slow)


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem):
    """A `default_xla` test, in a session with FAST_COMPILE_XLA_FLAGS, runs in a pytest subprocess
    without them (its fixtures are built there again); its output is shown if it fails."""
    if not FAST_COMPILE or pyfuncitem.get_closest_marker("default_xla") is None:
        return None
    env = dict(os.environ, **{DEFAULT_XLA_ENV: "1"})
    env["XLA_FLAGS"] = without_flags(env["XLA_FLAGS"], map(flag_name, FAST_COMPILE_XLA_FLAGS))
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
         pyfuncitem.nodeid],
        cwd=pyfuncitem.config.rootpath, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    if r.returncode != 0:
        pytest.fail(
            f"{pyfuncitem.nodeid} without {' '.join(FAST_COMPILE_XLA_FLAGS)} "
            f"(exit {r.returncode}):\n{r.stdout[-6000:]}\n{r.stderr[-3000:]}",
            pytrace=False,
        )
    return True
