"""Train state and the jitted, sharded train step.

Params are partitioned by the stage's freeze labels: gradients are taken w.r.t. the trainable part
only (the frozen part is a constant of the loss), the optimizer is an `optax.multi_transform` whose
frozen branch is `set_to_zero()` (no state), and the frozen part is passed through bitwise.
A non-finite loss or gradient norm skips the update (state unchanged but for the counters).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from evojax.training import freeze

PyTree = Any


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: updates attempted so far
    trainable: PyTree  # fp32 master params being trained
    frozen: PyTree  # params held fixed (may be bf16)
    buffers: PyTree  # non-trainable buffers (sinusoid tables)
    opt_state: PyTree
    skipped: jax.Array  # int32: updates skipped for non-finite loss/grad
    bad_streak: jax.Array  # int32: consecutive skipped updates

    def variables(self) -> dict:
        return {"params": freeze.merge(self.trainable, self.frozen), "buffers": self.buffers}


def _zeros_like_tree(t):
    return jax.tree_util.tree_map(jnp.zeros_like, t)


def make_train_step(loss_fn: Callable, tx: optax.GradientTransformation, seed_key: jax.Array):
    """loss_fn(variables, batch, rng) -> (loss, aux). Returns step(state, batch) -> (state, metrics).

    The step's RNG is fold_in(seed_key, state.step), so a resumed run draws the same randomness.
    """

    def step(state: TrainState, batch: dict):
        rng = jax.random.fold_in(seed_key, state.step)

        def objective(trainable):
            v = {"params": freeze.merge(trainable, state.frozen), "buffers": state.buffers}
            loss, _ = loss_fn(v, batch, rng)
            return loss

        loss, grads = jax.value_and_grad(objective)(state.trainable)
        gnorm = optax.tree.norm(grads)
        ok = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        full_grads = freeze.merge(grads, _zeros_like_tree(state.frozen))
        full_params = freeze.merge(state.trainable, state.frozen)
        updates, new_opt = tx.update(full_grads, state.opt_state, full_params)
        upd_t, _ = freeze.split(updates, _labels_like(updates, state.trainable))
        new_trainable = optax.apply_updates(state.trainable, upd_t)
        keep = lambda new, old: jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new, old)
        new_state = state.replace(
            step=state.step + 1,
            trainable=keep(new_trainable, state.trainable),
            opt_state=keep(new_opt, state.opt_state),
            skipped=state.skipped + (~ok).astype(jnp.int32),
            bad_streak=jnp.where(ok, 0, state.bad_streak + 1),
        )
        # counters copied out of the (donated) state, so the host can read them while the next step runs
        metrics = {
            "loss": loss,
            "grad_norm": gnorm,
            "finite": ok,
            "skipped": new_state.skipped,
            "bad_streak": new_state.bad_streak,
        }
        return new_state, metrics

    return step


def _labels_like(full_tree, trainable):
    """Labels tree for `full_tree`: 'trainable' where `trainable` has a leaf, else 'frozen'."""

    def lab(path, _):
        node = trainable
        for k in path:
            key = getattr(k, "key", None)
            if not isinstance(node, dict) or key not in node:
                return freeze.FROZEN
            node = node[key]
        return freeze.TRAINABLE

    return jax.tree_util.tree_map_with_path(lab, full_tree)


def init_train_state(
    variables: dict, labels, tx: optax.GradientTransformation, frozen_dtype: Any = None
) -> TrainState:
    """From unboxed {'params', 'buffers'}: split by labels, cast the frozen part if asked, init the optimizer."""
    trainable, frozen = freeze.split(variables["params"], labels)
    if frozen_dtype is not None:
        frozen = jax.tree_util.tree_map(lambda x: x.astype(frozen_dtype), frozen)
    full = freeze.merge(trainable, frozen)
    z = jnp.zeros((), jnp.int32)
    return TrainState(
        step=z,
        trainable=trainable,
        frozen=frozen,
        buffers=variables.get("buffers", {}),
        opt_state=tx.init(full),
        skipped=z,
        bad_streak=z,
    )
