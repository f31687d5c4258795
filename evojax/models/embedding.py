"""Embedding lookup whose gradient sums repeated ids by sorting instead of with atomic adds.

`jnp.take(table, ids)` differentiates into a scatter-add of every looked-up row's cotangent. In a
VLM batch one id repeats thousands of times (the IMG_CONTEXT token: 256 per view, and the padding
token), and the GPU's atomic adds to one row serialize: on the H100 the stage-3 step spent 43 ms of
its 754 ms in that one scatter. Here the backward pass sorts the ids, sums each run of equal ids
with a segmented scan (in fp32), and writes every distinct row once; the same algorithm PyTorch's
CUDA embedding backward uses. The forward pass is the plain gather.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def embedding_lookup(table: jax.Array, ids: jax.Array, dtype) -> jax.Array:
    """table (V, D), ids (...) int in [0, V) -> table[ids] cast to `dtype`, shape (..., D)."""
    return jnp.take(table, ids, axis=0).astype(dtype)


def _fwd(table, ids, dtype):
    return embedding_lookup(table, ids, dtype), (ids, table)  # the table is a live param: no copy


def _segment_sum(flags_a, sums_a, flags_b, sums_b):
    """Combine of an inclusive segmented scan: a run restarts where b starts a segment."""
    return flags_a | flags_b, jnp.where(flags_b[:, None], sums_b, sums_a + sums_b)


def _bwd(dtype, res, g):
    ids, table = res
    vocab, dim = table.shape
    flat = ids.reshape(-1)
    order = jnp.argsort(flat, stable=True)
    sorted_ids = flat[order]
    rows = g.reshape(-1, dim)[order].astype(jnp.float32)
    new = sorted_ids[1:] != sorted_ids[:-1]
    starts = jnp.concatenate([jnp.ones((1,), bool), new])
    ends = jnp.concatenate([new, jnp.ones((1,), bool)])
    _, sums = jax.lax.associative_scan(lambda a, b: _segment_sum(*a, *b), (starts, rows))
    # each run's total sits on its last row;
    # every other row goes to index `vocab`, out of bounds, dropped
    target = jnp.where(ends, sorted_ids, vocab)
    grad = jnp.zeros((vocab, dim), jnp.float32).at[target].set(sums, mode="drop")
    return grad.astype(table.dtype), None


embedding_lookup.defvjp(_fwd, _bwd)
