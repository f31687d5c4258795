"""Flow-matching loss and Euler sampler of the Evo-Depth action head (pure functions, jit-friendly).

Convention (the reference's): x_t = (1 − t)·ε + t·a, so t = 0 is noise and t = 1 is data; the
network predicts v = a − ε. Noise is uniform on [−1, 1), not Gaussian.

Loss (training, `flow_matching_loss`): t ~ Beta(2, 2) (the default; `time_alpha` / `time_beta`
settings) clipped to [0.02, 0.98]; ε ⊙ action_mask;
  loss = mean_{B·H·D}((pred ⊙ m − (a − ε))²) · numel(m) / (Σm + 1e-8)
(the reference's MSELoss × scale factor: the squared error summed over every element divided by the
number of valid ones; padded elements add (a − 0)², i.e. nothing when padded actions are 0 as the
dataset makes them). Computed in fp32.

Sampling (`sample_actions`): x ~ U[−1, 1) (B, H·D) fp32; for k = 0..N−1: time index int((k/N)·1000),
v = velocity(x ⊙ mask), x ← x + (1/N)·v. x itself is never masked (padded dims are returned as they
are unless `mask_output`). The context K/V are computed once and reused by all N steps; the loop is
a `lax.fori_loop` inside one jit.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evojax.models.action_head import ActionHead

Variables = Any


def _shape_error(name: str, expected, got) -> ValueError:
    return ValueError(f"{name}: expected shape {tuple(expected)}, got {tuple(got)}")


def sample_time(
    rng: jax.Array,
    batch: int,
    *,
    t_min: float = 0.02,
    t_max: float = 0.98,
    alpha: float = 2.0,
    beta: float = 2.0,
) -> jax.Array:
    """t (B,) fp32 ~ Beta(alpha, beta) clipped to [t_min, t_max]."""
    return jnp.clip(jax.random.beta(rng, alpha, beta, (batch,), jnp.float32), t_min, t_max)


def sample_noise(rng: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """U[−1, 1) fp32 of `shape` (the reference's `rand * 2 − 1`)."""
    return jax.random.uniform(rng, shape, jnp.float32, -1.0, 1.0)


def masked_velocity_mse(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """pred, target, mask (B, N) -> scalar fp32:
    mean((pred⊙m − target)²) · numel(m) / (Σm + 1e-8)."""
    pred, target, m = (jnp.asarray(x, jnp.float32) for x in (pred, target, mask))
    return jnp.mean(jnp.square(pred * m - target)) * (m.size / (jnp.sum(m) + 1e-8))


def flow_matching_loss(
    head: ActionHead,
    variables: Variables,
    context: jax.Array,
    state: jax.Array,
    actions: jax.Array,
    action_mask: jax.Array,
    rng: jax.Array | None,
    *,
    t: jax.Array | None = None,
    noise: jax.Array | None = None,
    category_id: jax.Array | int | None = None,
    context_mask: jax.Array | None = None,
    deterministic: bool = False,
    t_dtype: Any = jnp.float32,
    t_min: float = 0.02,
    t_max: float = 0.98,
    t_alpha: float = 2.0,
    t_beta: float = 2.0,
) -> tuple[jax.Array, dict]:
    """Flow-matching loss of one batch -> (scalar fp32 loss, aux).

    head: an action head (`evojax.models.action_head`), variables its {'params', 'buffers'}; the
    loss runs `head(context, state, noisy_actions (B,H,D), t (B,), ...)` -> velocity (B, H·D).
    context (B,S,E), state (B,state_dim), actions (B,H,D), action_mask (B,H,D) bool. `t` (B,) and
    `noise` (B,H,D) may be given explicitly (parity tests); `noise` is multiplied by the mask either
    way. `t_dtype` is the dtype t is cast to before it is used (bfloat16 replicates the reference
    under DeepSpeed, whose t and t·1000 are bf16-rounded); t ~ Beta(t_alpha, t_beta) clipped to
    [t_min, t_max] when drawn (the reference: Beta(2, 2)). rng draws t, noise and attention dropout
    (`deterministic=False`); it may be None only when none of those is needed.
    aux: t (B,), noise (B,H,D), pred_velocity (B,H·D) fp32, target_velocity (B,H·D).
    """
    if actions.ndim != 3:
        raise ValueError(f"actions: expected shape (B, H, D), got {actions.shape}")
    b, h, d = actions.shape
    if action_mask.shape != actions.shape:
        raise _shape_error("action_mask", actions.shape, action_mask.shape)
    if context.ndim != 3 or context.shape[0] != b:
        raise ValueError(f"context: expected shape ({b}, S, E), got {context.shape}")
    if state.ndim != 2 or state.shape[0] != b:
        raise ValueError(f"state: expected shape ({b}, state_dim), got {state.shape}")
    if t is not None and jnp.shape(t) != (b,):
        raise _shape_error("t", (b,), jnp.shape(t))
    if noise is not None and noise.shape != actions.shape:
        raise _shape_error("noise", actions.shape, noise.shape)
    need_rng = t is None or noise is None or not deterministic
    if rng is None and need_rng:
        raise ValueError("rng: a PRNG key is required to draw t, noise or dropout")
    k_t, k_noise, k_drop = jax.random.split(rng, 3) if rng is not None else (None, None, None)

    m = action_mask.astype(jnp.float32)
    a = actions.astype(jnp.float32)
    if t is None:
        t = sample_time(k_t, b, t_min=t_min, t_max=t_max, alpha=t_alpha, beta=t_beta)
    t = jnp.asarray(t, jnp.float32)
    t = t.astype(t_dtype)
    eps = sample_noise(k_noise, actions.shape) if noise is None else jnp.asarray(noise, jnp.float32)
    eps = eps * m
    tb = t.astype(jnp.float32)[:, None, None]
    x_t = (1.0 - tb) * eps + tb * a
    kwargs = dict(category_id=category_id, context_mask=context_mask, deterministic=deterministic)
    if not deterministic:
        kwargs["rngs"] = {"dropout": k_drop}
    pred = head.apply(variables, context, state, x_t, t, **kwargs)
    if pred.shape != (b, h * d):
        raise ValueError(f"the action head returned shape {pred.shape}, expected {(b, h * d)}")
    pred = pred.astype(jnp.float32)
    target = (a - eps).reshape(b, h * d)
    loss = masked_velocity_mse(pred, target, m.reshape(b, h * d))
    return loss, {"t": t, "noise": eps, "pred_velocity": pred, "target_velocity": target}


def reference_time_indices(num_steps: int, num_positions: int = 1000) -> np.ndarray:
    """(N,) int32: int((k / N) · num_positions) in float64,
    exactly the reference's Python arithmetic."""
    if num_steps <= 0:
        raise ValueError(f"num_steps must be positive, got {num_steps}")
    return np.array([int((k / num_steps) * num_positions) for k in range(num_steps)], np.int32)


def _full_mask(action_mask: jax.Array, b: int, h: int, d: int) -> jax.Array:
    if action_mask.shape == (b, d):
        return jnp.broadcast_to(action_mask.astype(jnp.float32)[:, None, :], (b, h, d))
    if action_mask.shape == (b, h, d):
        return action_mask.astype(jnp.float32)
    raise ValueError(
        f"action_mask: expected shape {(b, d)} or {(b, h, d)}, got {action_mask.shape}"
    )


def euler_integrate(
    velocity_fn: Callable[[jax.Array, jax.Array], jax.Array],
    x0: jax.Array,
    mask: jax.Array,
    num_steps: int,
    num_positions: int = 1000,
    unroll: int | bool = 1,
) -> jax.Array:
    """x0 (B, H·D) fp32, mask (B, H, D);
    velocity_fn(x ⊙ mask (B,H,D), time_index (B,) int32) -> (B, H·D).

    N Euler steps x ← x + (1/N)·v at time indices `reference_time_indices(N)`, in a `lax.fori_loop`
    unrolled `unroll` times (True: fully; on GPUs this removes the per-iteration loop condition
    sync).
    """
    b, h, d = mask.shape
    if x0.shape != (b, h * d):
        raise _shape_error("x0", (b, h * d), x0.shape)
    table = jnp.asarray(reference_time_indices(num_steps, num_positions))
    dt = 1.0 / num_steps

    def body(k, x):
        idx = jnp.broadcast_to(table[k], (b,))
        v = velocity_fn(x.reshape(b, h, d) * mask, idx)
        # dt·v in v's dtype (as the reference under autocast), accumulated in fp32
        return x + dt * v

    return jax.lax.fori_loop(0, num_steps, body, x0.astype(jnp.float32), unroll=unroll)


@functools.partial(jax.jit, static_argnames=("head", "num_steps", "mask_output", "unroll"))
def sample_actions(
    head: ActionHead,
    variables: Variables,
    context: jax.Array,
    state: jax.Array,
    action_mask: jax.Array,
    rng: jax.Array | None = None,
    *,
    x0: jax.Array | None = None,
    num_steps: int = 50,
    category_id: jax.Array | int | None = None,
    context_mask: jax.Array | None = None,
    mask_output: bool = False,
    unroll: int | bool = 1,
) -> jax.Array:
    """Euler sampling of an action chunk -> (B, H·D) fp32, laid out h·D + d.

    head: an action head (`evojax.models.action_head`), variables its {'params', 'buffers'};
    context (B,S,E), state (B,state_dim), action_mask (B,D) (tiled over H, the reference's form) or
    (B,H,D); x0 (B,H·D) explicit start (else drawn from rng as U[−1,1)). Context K/V are computed
    once for all steps. `mask_output` zeroes the padded dims of the result
    (the reference returns them unmasked).
    """
    cfg = head.config
    if context.ndim != 3:
        raise ValueError(f"context: expected shape (B, S, {cfg.embed_dim}), got {context.shape}")
    b, h, d = context.shape[0], cfg.horizon, cfg.per_action_dim
    mask = _full_mask(action_mask, b, h, d)
    if x0 is None:
        if rng is None:
            raise ValueError("rng: a PRNG key is required when x0 is not given")
        x0 = sample_noise(rng, (b, h * d))
    elif x0.shape != (b, h * d):
        raise _shape_error("x0", (b, h * d), x0.shape)
    cache = head.apply(
        variables, context, state, category_id, context_mask, method="encode_context"
    )

    def velocity_fn(x, idx):
        return head.apply(
            variables, cache, x, time_index=idx, category_id=category_id, method="velocity"
        )

    x = euler_integrate(velocity_fn, x0, mask, num_steps, cfg.num_time_positions, unroll=unroll)
    return x * mask.reshape(b, h * d) if mask_output else x
