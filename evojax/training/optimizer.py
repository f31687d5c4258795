"""The reference optimizer: AdamW on trainable params (no decay for biases, 1-D params and norms),
global-norm clipping, linear warm-up then cosine decay; frozen params through `optax.set_to_zero()`.

The `multi_transform` labels are the stage's freeze labels (`freeze.label_params`). It is applied
to the train state's `trainable` tree, whose frozen leaves are `optax.MaskedNode`: the AdamW state
holds moments for the trainable leaves only, the frozen branch's state is `EmptyState`."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax

from evojax.training.freeze import FROZEN, TRAINABLE, path_str


def lr_schedule(base_lr: float, warmup_steps: int, max_steps: int):
    """λ(s) = s / warmup for s < warmup, else max(0, ½(1 + cos(π (s − w) / (max − w))));
    lr = base · λ. The first update (s = 0) has lr 0, as the reference's LambdaLR."""

    def fn(step):
        s = jnp.asarray(step, jnp.float32)
        warm = s / max(warmup_steps, 1)
        prog = (s - warmup_steps) / max(max_steps - warmup_steps, 1)
        cos = jnp.maximum(0.0, 0.5 * (1.0 + jnp.cos(math.pi * prog)))
        return base_lr * jnp.where(s < warmup_steps, warm, cos)

    return fn


def decays(path, leaf) -> bool:
    """Weight decay applies unless the name has 'bias' or 'norm',
    or the param is 1-D (per layer)."""
    s = path_str(path)
    # scanned params carry a leading layer axis
    ndim = leaf.ndim - (1 if "/layers/" in f"/{s}/" else 0)
    return not ("bias" in s or "norm" in s or ndim <= 1)


def make_optimizer(
    labels,
    *,
    lr: float,
    warmup_steps: int,
    max_steps: int,
    weight_decay: float,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    clip_norm: float | None = 1.0,
):
    adamw = optax.adamw(
        lr_schedule(lr, warmup_steps, max_steps),
        b1=b1,
        b2=b2,
        eps=eps,
        weight_decay=weight_decay,
        mask=lambda p: jax.tree_util.tree_map_with_path(decays, p),
    )
    chain = optax.chain(optax.clip_by_global_norm(clip_norm), adamw) if clip_norm else adamw
    return optax.multi_transform({TRAINABLE: chain, FROZEN: optax.set_to_zero()}, labels)
