"""Test setup: CPU-only JAX with 8 simulated devices, fp32 matmuls at full precision, a compile cache."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Append (never clobber) the XLA flags the suite needs: 8 simulated devices, and MJX's CPU fast path.
if "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
    ).strip()

from evojax.xla_flags import use_cpu_mjx_flags

use_cpu_mjx_flags()
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# Identical programs (e.g. a resumed run's train step) compile once per machine; subprocesses share it.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "evojax-jax-tests")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")

import jax  # noqa: E402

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


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: others keep order
