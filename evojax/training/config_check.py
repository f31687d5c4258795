"""Validation of a training config (configs/common.py) before anything is built.

`config_problems(config)` -> one line per problem, each naming the key's full path
(`config.data.config_path: ...`); `check_config(config)` raises `ConfigProblems` listing them all.
`override_problems(config, argv)` names `--config.KEY=VALUE` overrides whose key the config lacks;
`command_line_problems(config, argv)` lists every problem of a command line at once (unknown keys,
values of the wrong type, bad values).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import Any

from evojax.data.augment import augment_params
from evojax.distributed import DISTRIBUTED_MODES
from evojax.models.settings import is_int, is_real
from evojax.training.freeze import STAGE_TABLES
from evojax.training.model_config import COMPUTE_DTYPES, model_settings
from evojax.training.towers import TOWERS

DATA_SOURCES = ("synthetic", "lerobot")


class ConfigProblems(ValueError):
    """Bad training config values; `problems` holds one line per bad key."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("invalid training config:\n" + "\n".join(f"  {p}" for p in self.problems))


class _Checker:
    def __init__(self, config):
        self.config, self.problems = config, []

    def get(self, path: str, default: Any = None) -> Any:
        node = self.config
        for part in path.split("."):
            if not hasattr(node, "get") or part not in node:
                return default
            node = node[part]
        return node

    def bad(self, path: str, message: str) -> None:
        self.problems.append(f"config.{path}: {message}")

    def int_at_least(self, path: str, low: int, what: str | None = None) -> None:
        v = self.get(path)
        if not is_int(v) or v < low:
            self.bad(path, f"expected {what or f'an int >= {low}'}, got {v!r}")

    def real_in(
        self,
        path: str,
        low: float,
        high: float | None,
        *,
        low_open: bool = False,
        high_open: bool = True,
        what: str,
    ) -> None:
        v = self.get(path)
        ok = is_real(v) and (v > low if low_open else v >= low)
        if ok and high is not None:
            ok = v < high if high_open else v <= high
        if not ok:
            self.bad(path, f"expected {what}, got {v!r}")

    def choice(self, path: str, choices: Iterable) -> None:
        choices = tuple(choices)
        v = self.get(path)
        if v not in choices:
            self.bad(path, f"expected one of {choices}, got {v!r}")


# keys that moved (old path -> new path): a config or command line that sets an old one is refused
# with a message naming the new one
RENAMED_KEYS = {
    "eval_every": "eval.every",
    "eval_tasks": "eval.tasks",
    "eval_episodes": "eval.episodes",
    "eval_execute_steps": "eval.execute_steps",
    "eval_max_steps": "eval.max_steps",
    "eval_image_size": "eval.image_size",
}


def renamed_key_problem(path: str, flag: str = "config") -> str | None:
    """'config.eval_every was renamed: use config.eval.every' for a renamed key, else None."""
    new = RENAMED_KEYS.get(path)
    return None if new is None else f"{flag}.{path} was renamed: use {flag}.{new}"


def config_problems(config) -> list[str]:
    """Every problem of `config` (a ConfigDict of configs/common.py), one line each."""
    ck = _Checker(config)
    for old in RENAMED_KEYS:  # a config file written for the old layout
        if ck.get(old) is not None:
            ck.problems.append(renamed_key_problem(old))
    ck.choice("stage", sorted(STAGE_TABLES))
    ck.int_at_least("batch_size", 1, "a positive int")
    ck.int_at_least("num_steps", 1, "a positive int")
    ck.int_at_least("warmup_steps", 0)
    ck.int_at_least("log_every", 1, "a positive int")
    ck.int_at_least("ckpt_every", 1, "a positive int")
    ck.int_at_least("keep_checkpoints", 1, "a positive int")
    ck.int_at_least("max_bad_steps", 1, "a positive int")
    ck.int_at_least("eval.every", 0, "an int >= 0 (0: no evaluation)")
    ck.real_in("lr", 0.0, None, low_open=True, what="a finite learning rate > 0")
    ck.real_in("weight_decay", 0.0, None, what="a finite value >= 0")
    ck.real_in("clip_norm", 0.0, None, what="a finite value >= 0 (0: no clipping)")
    for b in ("b1", "b2"):
        ck.real_in(b, 0.0, 1.0, what="a value in [0, 1)")
    ck.real_in("eps", 0.0, None, low_open=True, what="a finite value > 0")
    ck.choice("frozen_dtype", ("",) + COMPUTE_DTYPES)
    ck.choice("distributed", DISTRIBUTED_MODES)
    for k in (
        "distributed_init_timeout_s",
        "distributed_heartbeat_timeout_s",
        "distributed_shutdown_timeout_s",
    ):
        ck.int_at_least(k, 1, "a positive number of seconds")
    ck.real_in("peak_tflops_per_device", 0.0, None, low_open=True, what="a finite value > 0")
    mesh = ck.get("mesh_shape")
    if (
        not isinstance(mesh, (tuple, list))
        or len(mesh) != 3
        or not all(is_int(m) and (m > 0 or m == -1) for m in mesh)
        or sum(m == -1 for m in mesh) > 1
    ):
        ck.bad(
            "mesh_shape", f"expected 3 ints (data, fsdp, tensor), each > 0 or one -1, got {mesh!r}"
        )
    if ck.get("resume") and ck.get("overwrite"):
        ck.bad("overwrite", "cannot be combined with resume=True (it deletes what resume reads)")
    if ck.get("eval.every"):
        ck.int_at_least("eval.episodes", 1, "a positive int")
        ck.int_at_least("eval.num_envs", 1, "a positive int")
        ck.int_at_least("eval.execute_steps", 1, "a positive int")
        ck.int_at_least("eval.max_steps", 0, "an int >= 0 (0: the task's own limit)")
        ck.int_at_least("eval.image_size", 1, "a positive int")
        if not str(ck.get("eval.tasks", "")).split():
            ck.bad("eval.tasks", "no task named (space-separated MJX task names)")
    ck.int_at_least("holdout_every", 0, "an int >= 0 (0: no held-out metric)")
    every = ck.get("holdout_every")
    if is_int(every) and every > 0:
        ck.int_at_least("holdout_samples", 1, "a positive int")
        if not ck.get("eval.every"):
            ck.int_at_least("eval.execute_steps", 1, "a positive int")
        if ck.get("data.holdout_episodes") == 0:
            ck.bad(
                "holdout_every",
                f"{every} measures held-out episodes, but config.data.holdout_episodes is 0: "
                "set it > 0 (the last N episodes of each dataset are held out) or "
                "config.holdout_every=0",
            )
    _augment_problems(ck)
    _init_towers_problems(ck)
    _data_problems(ck)
    _model_problems(ck)
    return ck.problems


def _augment_problems(ck: _Checker) -> None:
    """config.augment: the keys of `augment_params`, each in torchvision's range."""
    section = ck.get("augment")
    if section is None:
        return
    if not hasattr(section, "keys"):
        ck.bad("augment", f"expected a section of augmentation parameters, got {section!r}")
        return
    known = augment_params()
    for key in sorted(set(section.keys()) - set(known)):
        ck.bad(f"augment.{key}", f"unknown key (config.augment has: {', '.join(sorted(known))})")
    ck.real_in("augment.p", 0.0, 1.0, high_open=False, what="a probability in [0, 1]")
    ck.real_in("augment.degrees", 0.0, None, what="a finite value >= 0")
    for k in ("brightness", "contrast", "saturation"):
        ck.real_in(f"augment.{k}", 0.0, None, what="a finite value >= 0")
    ck.real_in("augment.hue", 0.0, 0.5, high_open=False, what="a value in [0, 0.5]")
    for k in ("scale", "ratio"):
        v = ck.get(f"augment.{k}")
        if (
            not isinstance(v, (tuple, list))
            or len(v) != 2
            or not all(is_real(x) and x > 0 for x in v)
            or v[0] > v[1]
        ):
            ck.bad(f"augment.{k}", f"expected (low, high) with 0 < low <= high, got {v!r}")


def _init_towers_problems(ck: _Checker) -> None:
    """config.init_towers: tower names of `evojax.training.towers.TOWERS`, each a checkpoint path
    (a string; '' keeps the init)."""
    section = ck.get("init_towers")
    if section is None:
        return
    if not hasattr(section, "keys"):
        ck.bad(
            "init_towers",
            f"expected a section of tower checkpoint paths ({', '.join(TOWERS)}), got {section!r}",
        )
        return
    for key in sorted(section.keys()):
        if key not in TOWERS:
            ck.bad(
                f"init_towers.{key}", f"unknown tower (config.init_towers has: {', '.join(TOWERS)})"
            )
        elif not isinstance(section[key], str):
            ck.bad(
                f"init_towers.{key}",
                f"expected a checkpoint path (a string; '' keeps the init), got {section[key]!r}",
            )


def _data_problems(ck: _Checker) -> None:
    ck.choice("data.source", DATA_SOURCES)
    ck.int_at_least("data.num_views", 1, "a positive int")
    ck.int_at_least("data.seq_len", 1, "a positive int")
    ck.int_at_least("data.action_dims", 1, "a positive int")
    ck.int_at_least("data.num_workers", 0)
    ck.int_at_least("data.num_threads", 1, "a positive int")
    ck.int_at_least("data.holdout_episodes", 0)
    if ck.get("data.source") != "lerobot":
        held = ck.get("data.holdout_episodes")
        if is_int(held) and held > 0:
            ck.bad("data.holdout_episodes", "needs data.source='lerobot' (episodes to hold out)")
        return
    path = ck.get("data.config_path")
    if not path:
        ck.bad("data.config_path", "required with data.source='lerobot' (the dataset YAML)")
    elif not os.path.isfile(str(path)):
        ck.bad("data.config_path", f"no such file {path!r}")
    stats = ck.get("data.norm_stats_path")
    if stats and not os.path.isfile(str(stats)):
        ck.bad("data.norm_stats_path", f"no such file {stats!r}")


def _model_problems(ck: _Checker) -> None:
    """Each model setting's own check (`evojax.models.settings`); absent keys take the default."""
    settings = model_settings()
    section = ck.get("model")
    if not hasattr(section, "keys"):
        ck.bad("model", f"expected a section of model settings, got {section!r}")
        return
    for key in sorted(set(section.keys()) - set(settings)):
        ck.bad(f"model.{key}", f"unknown key (config.model has: {', '.join(sorted(settings))})")
    for key, s in settings.items():
        v = section.get(key, s.section_default)
        if not s.expected.ok(v):
            ck.bad(f"model.{key}", f"expected {s.expected.phrase()}, got {v!r}")


def check_config(config) -> None:
    """Raises ConfigProblems naming every bad key of `config`."""
    problems = config_problems(config)
    if problems:
        raise ConfigProblems(problems)


def override_problems(config, argv: Iterable[str], flag: str = "config") -> list[str]:
    """`--config.KEY=VALUE` (or `--config.KEY VALUE`) arguments whose KEY path `config` lacks."""
    problems = []
    prefix = f"--{flag}."
    for arg in argv:
        if not arg.startswith(prefix):
            continue
        path = arg[len(prefix) :].split("=", 1)[0]
        renamed = renamed_key_problem(path, flag)
        if renamed is not None:
            problems.append(renamed)
            continue
        node, walked = config, []
        for part in path.split("."):
            if not hasattr(node, "keys") or part not in node:
                known = sorted(node.keys()) if hasattr(node, "keys") else []
                where = ".".join([flag, *walked]) or flag
                hint = (
                    f" ({where} has: {', '.join(known)})"
                    if known
                    else f" ({where} is not a section)"
                )
                problems.append(f"{flag}.{path}: unknown key{hint}")
                break
            node = node[part]
            walked.append(part)
    return problems


def _override_args(argv: list[str], flag: str):
    """(index, KEY path, VALUE or None) of each `--flag.KEY=VALUE` / `--flag.KEY VALUE` /
    `--flag.KEY` argument (VALUE None: the next argument, or a bare boolean switch)."""
    prefix = f"--{flag}."
    for i, arg in enumerate(argv):
        if arg.startswith(prefix):
            path, eq, value = arg[len(prefix) :].partition("=")
            yield i, path, value if eq else None


def command_line_problems(config, argv: Iterable[str], flag: str = "config") -> list[str]:
    """Every problem of a command line's `--config.KEY=VALUE` overrides of `config` (the config
    file's, before any override), one line each, all at once: unknown keys (`override_problems`),
    values that do not parse as their key's type (`--config.batch_size=abc`), then the
    `config_problems` of the config with every override that parsed applied."""
    import copy

    from absl import flags as absl_flags
    from ml_collections.config_flags import tuple_parser

    argv = list(argv)
    problems = override_problems(config, argv, flag)
    config = copy.deepcopy(config)
    parsers = {
        bool: (absl_flags.BooleanParser(), "true or false"),
        int: (absl_flags.IntegerParser(), "an int"),
        float: (absl_flags.FloatParser(), "a number"),
        str: (absl_flags.ArgumentParser(), "a string"),
        tuple: (tuple_parser.TupleParser(), "a tuple such as (1,2,3)"),
    }
    for i, path, value in _override_args(argv, flag):
        *parents, key = path.split(".")
        holder = config
        for part in parents:
            holder = holder[part] if hasattr(holder, "keys") and part in holder else None
        if not hasattr(holder, "get_type") or key not in holder:
            continue  # an unknown key, reported above
        kind = holder.get_type(key)
        if kind not in parsers:
            continue
        parser, what = parsers[kind]
        if value is None:  # `--config.KEY VALUE`, or a boolean switch `--config.KEY`
            value = "true" if kind is bool else (argv[i + 1] if i + 1 < len(argv) else "")
        try:
            holder[key] = parser.parse(value)
        except (ValueError, TypeError, absl_flags.Error):
            problems.append(f"{flag}.{path}: expected {what}, got {value!r}")
    return problems + config_problems(config)
