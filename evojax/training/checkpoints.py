"""Orbax checkpoints of a training run: `WORKDIR/checkpoints/<step>/{state, meta}`, and its export.

`state` holds the TrainState arrays; `meta` (JSON) holds the data-iterator state, the config, norm
stats and the run's counters. Saves are asynchronous and atomic (orbax writes to a temporary
directory and renames it when complete); keep-last-K plus the final step.

A finished run's weights go to `WORKDIR/final/` (`FINAL`), an evojax checkpoint directory written
atomically by `evojax.checkpoint.Checkpoint.save`. `claim_workdir` refuses a fresh run in a workdir
that holds an earlier run's results, unless told to delete them.
"""

from __future__ import annotations

import os
import shutil
from typing import Any

import jax
import orbax.checkpoint as ocp

from evojax.checkpoint import FINAL, register_array_handler
from evojax.training.metrics_log import RUN_ID_FILE

# What a run's results are in its workdir, deleted by `overwrite` (norm_stats.json is kept: it may
# be the input data.norm_stats_path, and a run that computes stats rewrites it).
RUN_OUTPUTS = ("checkpoints", FINAL, "summary.json", "tb", RUN_ID_FILE)


class WorkdirInUse(RuntimeError):
    """A fresh run was started in a workdir that holds an earlier run's checkpoints or export."""


def checkpoint_steps(workdir: str) -> list[int]:
    """Steps of the complete orbax checkpoints under WORKDIR/checkpoints (sorted)."""
    root = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(root):
        return []
    return sorted(
        int(n) for n in os.listdir(root) if n.isdigit() and os.path.isdir(os.path.join(root, n))
    )


def claim_workdir(workdir: str, *, resume: bool, overwrite: bool) -> None:
    """Before a run starts: a fresh run (not `resume`) refuses a workdir holding checkpoints or a
    `final/` of an earlier run (orbax would skip every save older than the existing steps and the
    run would end without results); with `overwrite` those outputs are deleted first (process 0)."""
    if resume:
        return
    steps = checkpoint_steps(workdir)
    has_final = os.path.isdir(os.path.join(workdir, FINAL))
    if not steps and not has_final:
        return
    if not overwrite:
        found = [f"checkpoints at steps {steps}"] if steps else []
        found += ["final/"] if has_final else []
        raise WorkdirInUse(
            f"workdir {os.path.abspath(workdir)} holds an earlier run's "
            f"{' and '.join(found)}: pass --config.resume=True to continue "
            "that run, choose another --config.workdir, or pass "
            "--config.overwrite=True to delete them"
        )
    links = [
        n
        for n in RUN_OUTPUTS
        if os.path.islink(os.path.join(workdir, n)) and os.path.isdir(os.path.join(workdir, n))
    ]
    if links:  # shutil.rmtree refuses them; deleting what a link points to is not ours to decide
        found = ", ".join(f"{n}/ -> {os.readlink(os.path.join(workdir, n))}" for n in links)
        raise WorkdirInUse(
            f"workdir {os.path.abspath(workdir)}: overwrite=True would delete the earlier run's "
            f"results, but {found} {'is a symbolic link' if len(links) == 1 else 'are links'}: "
            "delete what it points to yourself (or the link), or choose another --config.workdir"
        )
    if jax.process_index() == 0:
        for name in RUN_OUTPUTS:
            path = os.path.join(workdir, name)
            if os.path.isdir(path):
                shutil.rmtree(path)
            elif os.path.exists(path):
                os.remove(path)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("evojax.claim_workdir")


class RunCheckpoints:
    def __init__(
        self, workdir: str, *, keep: int = 2, save_every: int = 1000, async_save: bool = True
    ):
        self.directory = os.path.abspath(os.path.join(workdir, "checkpoints"))
        register_array_handler()
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=keep,
                save_interval_steps=save_every,
                enable_async_checkpointing=async_save,
                create=True,
            ),
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state: Any, meta: dict, *, force: bool = False) -> bool:
        """Saves step (every `save_every` steps, or any step with `force`); a step already saved (a
        run resumed from its last step) is not saved again."""
        if step in self.manager.all_steps():
            return False
        return self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            force=force,
        )

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, dict, int]:
        """abstract_state: a tree of jax.ShapeDtypeStruct (with shardings) or arrays giving the
        layout."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, abstract_state)
        out = self.manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return out["state"], out["meta"], step

    def restore_meta(self, step: int | None = None) -> dict:
        step = self.latest_step() if step is None else step
        return self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))[
            "meta"
        ]

    def wait(self):
        self.manager.wait_until_finished()

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()
