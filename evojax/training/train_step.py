"""Train state and the jitted, sharded train step.

The stage's freeze labels split the params once, at init, into `trainable` and `frozen`: two trees
of the full param structure, each with `optax.MaskedNode()` where the other holds the leaf
(`freeze.split`). The step differentiates the loss w.r.t. `trainable` only (the frozen part is a
constant of the loss: no weight gradients for it), so the gradient, the optimizer's
`multi_transform` state (masked by the same labels) and the updates all share the structure of
`trainable`, and the updates are applied to it directly. Frozen leaves are never seen by the
optimizer and pass through bitwise, in their own dtype.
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
    trainable: PyTree  # fp32 master params being trained (MaskedNode at frozen leaves)
    frozen: PyTree  # params held fixed, may be bf16 (MaskedNode at trainable leaves)
    buffers: PyTree  # non-trainable buffers (sinusoid tables)
    opt_state: PyTree
    skipped: jax.Array  # int32: updates skipped for non-finite loss/grad
    bad_streak: jax.Array  # int32: consecutive skipped updates

    def variables(self) -> dict:
        return {"params": freeze.merge(self.trainable, self.frozen), "buffers": self.buffers}

    def to_checkpoint(self) -> TrainState:
        """The tree a train-state checkpoint holds: `trainable` and `frozen` as nested dicts of
        their own leaves (`freeze.held`), the rest as is."""
        return self.replace(trainable=freeze.held(self.trainable), frozen=freeze.held(self.frozen))

    def from_checkpoint(self, saved: TrainState) -> TrainState:
        """`saved` (a restored `to_checkpoint()` of a state like this) in this state's layout."""

        def like(mine, theirs):
            treedef = jax.tree_util.tree_structure(mine)
            leaves = jax.tree_util.tree_leaves(theirs)
            if treedef.num_leaves != len(leaves):
                raise ValueError(
                    f"checkpoint holds {len(leaves)} params where this stage has "
                    f"{treedef.num_leaves}"
                )
            return jax.tree_util.tree_unflatten(treedef, leaves)

        return saved.replace(
            trainable=like(self.trainable, saved.trainable), frozen=like(self.frozen, saved.frozen)
        )


def make_train_step(loss_fn: Callable, tx: optax.GradientTransformation, seed_key: jax.Array):
    """loss_fn(variables, batch, rng) -> (loss, aux).
    Returns step(state, batch) -> (state, metrics).

    `tx` transforms trees of `state.trainable`'s structure (`make_optimizer` of the stage's labels).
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
        updates, new_opt = tx.update(grads, state.opt_state, state.trainable)
        new_trainable = optax.apply_updates(state.trainable, updates)
        keep = lambda new, old: jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new, old)
        new_state = state.replace(
            step=state.step + 1,
            trainable=keep(new_trainable, state.trainable),
            opt_state=keep(new_opt, state.opt_state),
            skipped=state.skipped + (~ok).astype(jnp.int32),
            bad_streak=jnp.where(ok, 0, state.bad_streak + 1),
        )
        # counters copied out of the (donated) state, so the host can read them while the next
        # step runs
        metrics = {
            "loss": loss,
            "grad_norm": gnorm,
            "finite": ok,
            "skipped": new_state.skipped,
            "bad_streak": new_state.bad_streak,
        }
        return new_state, metrics

    return step


def init_train_state(
    variables: dict, labels, tx: optax.GradientTransformation, frozen_dtype: Any = None
) -> TrainState:
    """From unboxed {'params', 'buffers'}: split by labels, cast the frozen part if asked, init the
    optimizer on the trainable part (its state holds no arrays for frozen leaves)."""
    trainable, frozen = freeze.split(variables["params"], labels)
    if frozen_dtype is not None:
        frozen = jax.tree_util.tree_map(lambda x: x.astype(frozen_dtype), frozen)
    z = jnp.zeros((), jnp.int32)
    return TrainState(
        step=z,
        trainable=trainable,
        frozen=frozen,
        buffers=variables.get("buffers", {}),
        opt_state=tx.init(trainable),
        skipped=z,
        bad_streak=z,
    )
