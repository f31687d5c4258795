"""Train Evo-Depth:
`python train.py --config=stage3 [--config.batch_size=64 --config.workdir=DIR ...]`.

`--config` names a file in configs/ (stage1, stage2, stage3, ...) or a path; `--config.KEY=VALUE`
overrides any field. Unknown keys, wrong types and bad values are errors reported one line per key
(exit status 2) before anything is built.
"""

import os
import sys

from evojax.xla_flags import use_cpu_mjx_flags

use_cpu_mjx_flags()  # before jax is imported

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from evojax.distributed import (  # noqa: E402
    DistributedInitError,
    initialize_from_config,
    is_primary,
)
from evojax.training.config_check import command_line_problems, config_problems  # noqa: E402

_HERE = os.path.dirname(os.path.abspath(__file__))


def _resolve_config_arg(argv):
    out = []
    for a in argv:
        if a.startswith("--config=") and not a[len("--config=") :].endswith(".py"):
            name = a[len("--config=") :]
            path = os.path.join(_HERE, "configs", f"{name}.py")
            if not os.path.exists(path):
                choices = sorted(
                    f[:-3]
                    for f in os.listdir(os.path.join(_HERE, "configs"))
                    if f.endswith(".py") and not f.startswith("_") and f != "common.py"
                )
                sys.exit(f"--config={name}: no configs/{name}.py (choices: {', '.join(choices)})")
            a = f"--config={path}"
        out.append(a)
    return out


_CONFIG = config_flags.DEFINE_config_file("config", None, "training config file", lock_config=True)


def _exit_invalid(problems):
    print("invalid training config:\n" + "\n".join(f"  {p}" for p in problems), file=sys.stderr)
    sys.exit(2)


def _default_config(argv):
    """The config that --config names, before any override (None when it cannot be loaded)."""
    import runpy

    for a in argv:
        if a.startswith("--config="):
            path, _, arg = a[len("--config=") :].partition(":")
            try:
                get_config = runpy.run_path(path)["get_config"]
                return get_config(arg) if arg else get_config()
            except Exception:  # the flag parser's own error is reported instead
                return None
    return None


def _parse_flags(argv):
    """absl's flag parsing. When it fails (a key the config lacks, a value of the wrong type), every
    problem of the command line is listed, one line each (unknown keys, wrong types, bad values),
    and train.py exits 2."""
    try:
        return flags.FLAGS(argv)
    except (flags.Error, AttributeError, KeyError, ValueError, TypeError, OSError) as err:
        config = _default_config(argv)
        problems = command_line_problems(config, argv) if config is not None else []
        _exit_invalid(problems or [str(err)])


def main(_):
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every file operation at INFO
    if "pretrain" in _CONFIG.value:  # configs/pretrain_*.py: a tower on the simulator's truth
        # lazy: it imports mujoco and the model; a bad config is reported before that cost
        from evojax.training import pretrain

        problems = pretrain.pretrain_problems(_CONFIG.value)
        if problems:
            _exit_invalid(problems)
        summary = pretrain.run(_CONFIG.value)
        print(f"done: {summary['steps']} steps, final loss {summary['final_loss']:#.4g}")
        return
    problems = config_problems(_CONFIG.value)
    if problems:
        _exit_invalid(problems)
    try:
        # multi-host: one process per host, from the launcher's env
        initialize_from_config(_CONFIG.value)
    except DistributedInitError as e:
        sys.exit(f"distributed: {e}")
    # lazy: it imports mujoco and the model; a bad config is reported before that cost
    from evojax.training.trainer import Trainer

    try:
        trainer = Trainer(_CONFIG.value)
    except KeyboardInterrupt:  # Ctrl-C before training started: nothing to save
        sys.exit(130)
    summary = trainer.run()  # SIGINT / SIGTERM: a checkpoint, then exit 130 / 143
    if is_primary():
        loss = summary["final_loss"]
        print(
            f"done: {summary['steps']} steps, "
            f"final loss {'-' if loss is None else f'{loss:#.4g}'}, "
            f"skipped {summary['skipped']}"
        )


if __name__ == "__main__":
    sys.path.insert(0, _HERE)
    flags.mark_flag_as_required("config")
    app.run(main, argv=_resolve_config_arg(sys.argv), flags_parser=_parse_flags)
