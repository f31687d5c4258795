"""MJX tabletop task suite: scenes, pure-functional envs, tasks/experts,
a pure-JAX ray-casting renderer.

env = make("place_orange_in_box", variant="default", image_size=64)
s = env.reset(key); s = env.step(s, action); obs = env.observe(s)   # one env, jit/vmap as you like
benv = BatchEnv(env); bs = benv.reset(key, 8); bs = benv.step(bs, actions)  # auto-reset + stats
"""

from evojax.xla_flags import use_cpu_mjx_flags

# read when jax's CPU backend starts, i.e. still in time unless jax has already computed
use_cpu_mjx_flags()

from evojax.envs.core import (  # noqa: E402
    ACTION_SCALE,
    BatchEnv,
    BatchState,
    State,
    TabletopEnv,
    rollout_expert,
)
from evojax.envs.tasks import TASKS, VARIANTS  # noqa: E402


def task_variants(name: str) -> tuple[str, ...]:
    """The variants (of VARIANTS, in order) that task `name` has."""
    out = []
    for v in VARIANTS:
        try:
            TASKS[name]().scene(v)
        except KeyError:
            continue
        out.append(v)
    return tuple(out)


def registry() -> list[str]:
    """All registered 'task' and 'task/variant' names."""
    return [
        name if v == "default" else f"{name}/{v}" for name in TASKS for v in task_variants(name)
    ]


def make(name: str, variant: str | None = None, **kw) -> TabletopEnv:
    """Build an env from 'task' or 'task/variant' (kw: image_size, cameras, shadows)."""
    if "/" in name:
        name, variant = name.split("/", 1)
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; have {sorted(TASKS)}")
    return TabletopEnv(TASKS[name](), variant or "default", **kw)


__all__ = [
    "ACTION_SCALE",
    "BatchEnv",
    "BatchState",
    "State",
    "TabletopEnv",
    "TASKS",
    "VARIANTS",
    "task_variants",
    "make",
    "registry",
    "rollout_expert",
]
