"""Scalar metrics of a training run, written by process 0 only (the values are global): TensorBoard
events (when tensorboardX is installed) and, when `config.wandb_project` is set,
a Weights & Biases run.

W&B is imported lazily and only when asked for; its run id is kept in WORKDIR/wandb_run_id so that a
`--config.resume=True` run continues the same W&B run.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from typing import Any

import jax

RUN_ID_FILE = "wandb_run_id"
WANDB_MODES = ("", "online", "offline", "disabled")


def wandb_requested(config) -> bool:
    return bool(config.get("wandb_project", ""))


def _import_wandb(config):
    try:
        import wandb
    except ImportError as e:
        raise ImportError(
            f"config.wandb_project={config.wandb_project!r} asks for Weights & Biases logging, "
            "but the `wandb` package is not installed: `pip install wandb`, or leave "
            "config.wandb_project empty to log to TensorBoard only"
        ) from e
    return wandb


def check_config(config) -> None:
    """Fails fast (before any compile) on a W&B setting that `open_writer` could not honour."""
    if not wandb_requested(config):
        return
    mode = config.get("wandb_mode", "")
    if mode not in WANDB_MODES:
        raise ValueError(f"config.wandb_mode must be one of {WANDB_MODES}, got {mode!r}")
    if jax.process_index() == 0:
        _import_wandb(config)


class MetricsWriter:
    """Fans `scalars(...)` out to a TensorBoard writer and a W&B run,
    either of which may be None."""

    def __init__(self, tb=None, wandb_run=None):
        self.tb = tb
        self.wandb_run = wandb_run

    def scalars(self, prefix: str, values: Mapping[str, float], step: int) -> None:
        """Logs `{prefix}/{key}` = value at `step` to every sink."""
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(f"{prefix}/{k}", v, step)
        if self.wandb_run is not None:
            self.wandb_run.log({f"{prefix}/{k}": v for k, v in values.items()}, step=step)

    def close(self, exit_code: int = 0) -> None:
        """Flushes TensorBoard and finishes the W&B run (a nonzero exit code marks it failed)."""
        if self.tb is not None:
            self.tb.close()
            self.tb = None
        if self.wandb_run is not None:
            run, self.wandb_run = self.wandb_run, None
            run.finish(exit_code=exit_code)


def _tensorboard(workdir: str):
    try:
        summary_writer = _summary_writer_class()
    except ImportError:
        return None
    return summary_writer(os.path.join(workdir, "tb"))


def _summary_writer_class():
    """tensorboardX's SummaryWriter, imported without importing torch: tensorboardX imports torch
    where it is installed (2 s of every train.py start) only to accept torch tensors, and the
    writer here logs Python floats. torch stays importable afterwards."""
    hide_torch = "torch" not in sys.modules
    if hide_torch:
        sys.modules["torch"] = None  # `import torch` raises ImportError while tensorboardX loads
    try:
        from tensorboardX import SummaryWriter
    finally:
        if hide_torch and sys.modules.get("torch", ...) is None:
            del sys.modules["torch"]
    return SummaryWriter


def _wandb_run(config, config_dict: dict[str, Any]):
    wandb = _import_wandb(config)
    workdir = config.workdir
    os.makedirs(workdir, exist_ok=True)
    id_path = os.path.join(workdir, RUN_ID_FILE)
    run_id = None
    if config.get("resume", False) and os.path.exists(id_path):
        with open(id_path) as f:
            run_id = f.read().strip() or None
    kwargs = dict(
        project=config.wandb_project,
        entity=config.get("wandb_entity", "") or None,
        name=config.get("wandb_run_name", "") or None,
        mode=config.get("wandb_mode", "") or None,
        config=config_dict,
        dir=workdir,
    )
    if run_id is not None:
        kwargs.update(id=run_id, resume="allow")
    run = wandb.init(**kwargs)
    if getattr(run, "id", None):
        with open(id_path, "w") as f:
            f.write(str(run.id))
    return run


def open_writer(config, config_dict: dict[str, Any]) -> MetricsWriter:
    """TensorBoard under WORKDIR/tb, plus W&B on process 0 when `config.wandb_project` is set.
    `config_dict` is the config as plain (JSON-able) Python values,
    recorded as the W&B run's config."""
    tb = _tensorboard(config.workdir) if jax.process_index() == 0 else None
    run = None
    if wandb_requested(config) and jax.process_index() == 0:
        try:
            run = _wandb_run(config, config_dict)
        except BaseException:
            if tb is not None:
                tb.close()
            raise
    return MetricsWriter(tb, run)
