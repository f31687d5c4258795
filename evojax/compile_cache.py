"""JAX's persistent compilation cache for evojax's entry points: `config.compilation_cache_dir`
(train.py) and `--compilation-cache-dir` (eval.py, the server) name a directory where every compiled
program is written, so a second start of the same program (same model, shapes, mesh, flags and jax
version) loads it instead of compiling it again.

'' leaves JAX's own setting as it is: the `JAX_COMPILATION_CACHE_DIR` environment variable, else no
cache. Programs that compile in under `MIN_COMPILE_TIME_S` are not written (XLA's small programs are
cheaper to compile than to read back).
"""

from __future__ import annotations

import os

import jax

MIN_COMPILE_TIME_S = 1.0
HELP = (
    "directory of JAX's persistent compilation cache (a second start loads its compiled programs "
    "from there); '' = the JAX_COMPILATION_CACHE_DIR environment variable, else none"
)


def enable(path: str) -> str | None:
    """Use `path` (~ expanded, created) as the persistent compilation cache; '' changes nothing.
    -> the cache directory in use afterwards, or None."""
    if path:
        path = os.path.abspath(os.path.expanduser(path))
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return jax.config.jax_compilation_cache_dir or None
