"""The persistent compilation cache (evojax.compile_cache): a second process compiling the same
program loads it from the directory instead of compiling it."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# one process: enable the cache at `path`, compile a program, print the cache hits and misses
# that JAX's monitoring events reported
PROGRAM = """
import sys
import jax, jax.numpy as jnp
from evojax import compile_cache
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
print("dir", compile_cache.enable(sys.argv[1]))
f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum() * 3.0)
f(jnp.ones((8, 8))).block_until_ready()
print("hits", sum("compilation_cache/cache_hits" in e for e in events))
print("misses", sum("compilation_cache/cache_misses" in e for e in events))
"""


def _run(path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAX_PLATFORMS="cpu", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    r = subprocess.run(
        [sys.executable, "-c", PROGRAM, str(path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return dict(line.split(" ", 1) for line in r.stdout.splitlines())


def test_a_second_process_loads_the_compiled_program_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    first = _run(cache)
    assert first["dir"] == str(cache) and os.listdir(cache), first  # created and written
    assert first["hits"] == "0" and int(first["misses"]) >= 1, first  # jnp.ones's programs too
    second = _run(cache)
    assert (second["hits"], second["misses"]) == (first["misses"], "0"), second


def test_an_empty_path_leaves_jax_s_own_setting(tmp_path, monkeypatch):
    import jax

    from evojax import compile_cache

    before = jax.config.jax_compilation_cache_dir
    assert compile_cache.enable("") == (before or None)
    assert jax.config.jax_compilation_cache_dir == before


def test_train_py_and_eval_py_take_the_cache_directory():
    sys.path.insert(0, ROOT)
    import eval as eval_cli
    from configs.common import base_config

    assert base_config("stage3", num_steps=1).compilation_cache_dir == ""
    assert eval_cli.parse(["--compilation-cache-dir", "/x"]).compilation_cache_dir == "/x"
