"""Building blocks shared by every model: logically partitioned dense layers, norms, attention.

Every parameter carries logical axis names (see `evojax.models.sharding_rules`); models never name
devices. Dense kernels are stored `(in..., out...)`, PyTorch Linear `(out, in)` transposed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any
InitScheme = Literal["normal", "torch", "zeros"]


def _torch_uniform(fan_in: int):
    """PyTorch's default nn.Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for kernel and bias."""
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _kernel_init(scheme: InitScheme, fan_in: int, std: float):
    if scheme == "normal":
        return nn.initializers.normal(std)
    if scheme == "torch":
        return _torch_uniform(fan_in)
    if scheme == "zeros":
        return nn.initializers.zeros_init()
    raise ValueError(f"unknown init scheme {scheme!r}; expected 'normal', 'torch' or 'zeros'")


def _bias_init(scheme: InitScheme, fan_in: int):
    return _torch_uniform(fan_in) if scheme == "torch" else nn.initializers.zeros_init()


class Dense(nn.Module):
    """Linear map contracting the last `in_dims` axes of x into `features`.

    Kernel shape `x.shape[-in_dims:] + features` with logical names `kernel_axes`; the bias has
    the names of the output part. `init`: 'normal' (std `init_std`, zero bias, for pretrained
    towers), 'torch' (PyTorch's nn.Linear default) or 'zeros'.
    """

    features: int | Sequence[int]
    kernel_axes: Sequence[str | None]
    in_dims: int = 1
    use_bias: bool = True
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    init: InitScheme = "normal"
    init_std: float = 0.02

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        features = (self.features,) if isinstance(self.features, int) else tuple(self.features)
        in_shape = tuple(x.shape[-self.in_dims :])
        shape = in_shape + features
        if len(self.kernel_axes) != len(shape):
            raise ValueError(
                f"{self.name}: kernel_axes {tuple(self.kernel_axes)} do not match "
                f"kernel shape {shape}"
            )
        fan_in, fan_out = math.prod(in_shape), math.prod(features)
        flat_init = _kernel_init(self.init, fan_in, self.init_std)

        def kernel_init(key, shape_, dtype):
            return flat_init(key, (fan_in, fan_out), dtype).reshape(shape_)

        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(kernel_init, tuple(self.kernel_axes)),
            shape,
            self.param_dtype,
        )
        x, kernel = x.astype(self.dtype), jnp.asarray(kernel, self.dtype)
        in_idx = "abcdefgh"[: self.in_dims]
        out_idx = "opqrstuv"[: len(features)]
        y = jnp.einsum(f"...{in_idx},{in_idx}{out_idx}->...{out_idx}", x, kernel)
        if self.use_bias:
            bias = self.param(
                "bias",
                nn.with_logical_partitioning(
                    _bias_init(self.init, fan_in), tuple(self.kernel_axes[self.in_dims :])
                ),
                features,
                self.param_dtype,
            )
            y = y + jnp.asarray(bias, self.dtype)
        return y


class LayerNorm(nn.Module):
    """LayerNorm over the last axis; statistics in fp32, output in `dtype`.
    Params `scale`, `bias`."""

    epsilon: float = 1e-5
    axis_name: str | None = "norm"
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param(
            "scale",
            nn.with_logical_partitioning(nn.initializers.ones_init(), (self.axis_name,)),
            (d,),
            self.param_dtype,
        )
        xf = x.astype(jnp.float32)
        mean = jnp.mean(xf, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
        y = (xf - mean) * jax.lax.rsqrt(var + self.epsilon)
        y = y * jnp.asarray(scale, jnp.float32)
        if self.use_bias:
            bias = self.param(
                "bias",
                nn.with_logical_partitioning(nn.initializers.zeros_init(), (self.axis_name,)),
                (d,),
                self.param_dtype,
            )
            y = y + jnp.asarray(bias, jnp.float32)
        return y.astype(self.dtype)


class RMSNorm(nn.Module):
    """Qwen2 RMSNorm: x / sqrt(mean(x^2) + eps) in fp32, cast back to `dtype`,
    then times `scale`."""

    epsilon: float = 1e-6
    axis_name: str | None = "norm"
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param(
            "scale",
            nn.with_logical_partitioning(nn.initializers.ones_init(), (self.axis_name,)),
            (d,),
            self.param_dtype,
        )
        xf = x.astype(jnp.float32)
        y = xf * jax.lax.rsqrt(jnp.mean(jnp.square(xf), axis=-1, keepdims=True) + self.epsilon)
        return jnp.asarray(scale, self.dtype) * y.astype(self.dtype)


def gelu_exact(x: jax.Array) -> jax.Array:
    """The erf GELU of torch.nn.GELU() (not the tanh approximation)."""
    return jax.nn.gelu(x, approximate=False)


ATTENTION_CHOICES = ("auto", "xla", "cudnn")


def resolve_attention(choice: str, dtype, backend: str | None = None) -> str | None:
    """A user's attention choice -> the `implementation` the model's layers take (None = XLA's).

    'auto' is cuDNN's fused kernel on GPUs for half-precision compute (XLA's attention materializes
    the (B, heads, T, S) scores: 66 GB at 64 rollout envs of the full model), else XLA's."""
    if choice not in ATTENTION_CHOICES:
        raise ValueError(f"attention must be one of {ATTENTION_CHOICES}, got {choice!r}")
    backend = backend or jax.default_backend()
    half = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
    if choice == "cudnn":
        if backend != "gpu":
            raise ValueError(f"attention 'cudnn' needs a GPU; the JAX backend is {backend!r}")
        if not half:
            raise ValueError(
                f"attention 'cudnn' needs bfloat16/float16 compute; the model computes in "
                f"{jnp.dtype(dtype).name}"
            )
        return "cudnn"
    return "cudnn" if choice == "auto" and backend == "gpu" and half else None


def resolve_attention_pair(
    choice: str, dtype, backend: str | None = None
) -> tuple[str | None, str | None]:
    """(towers' implementation, action expert's) for a user's choice. 'auto' keeps the expert on
    XLA's attention: its 50 queries fill one cuDNN flash tile per head, and on the H100 at batch 1
    XLA's attention made the 50-step sampler 11% faster (benchmarks/RESULTS.md, inference case
    1x3e); its score matrices are small ((B, heads, horizon, S+1))."""
    impl = resolve_attention(choice, dtype, backend)
    return impl, (None if choice == "auto" else impl)


def pad_multiple(implementation: str | None) -> int:
    """Sequence-length multiple `attention` pads to for an implementation
    (cuDNN: 8; others: none)."""
    return 8 if implementation == "cudnn" else 0


def pad_length(n: int, multiple: int) -> int:
    """How much n grows to reach a multiple of `multiple` (0 for multiple 0: no padding)."""
    return -n % multiple if multiple else 0


def pad_axis(x: jax.Array, axis: int, amount: int, mode: str = "constant") -> jax.Array:
    """x with `amount` zeros (or, mode='edge', copies of the last entry) appended along `axis`."""
    if not amount:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, amount)
    return jnp.pad(x, widths, mode=mode)


def attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    scale: float,
    mask: jax.Array | None = None,
    is_causal: bool = False,
    implementation: str | None = None,
    pad_to: int | None = None,
    key_lengths: jax.Array | int | None = None,
) -> jax.Array:
    """Scaled dot-product attention, q (B,T,N,H), k/v (B,S,K,H) with N % K == 0 -> (B,T,N,H).

    `mask` is boolean, broadcastable to (B,N,T,S), True = attend. Goes through
    `jax.nn.dot_product_attention` so GPUs may take the cuDNN fused kernel (`implementation`).
    `pad_to` (default 8 for cuDNN, whose training kernels reject odd lengths such as InternViT's
    1025 tokens) pads T and S to a multiple with masked keys and drops the padded queries; the
    result is unchanged. `key_lengths` (B,) or one int: only the first key_lengths[b] keys of sample
    b are attended (k/v padded beforehand, e.g. tokens or a cache padded once for many calls);
    not combined with `mask`.
    """
    if pad_to is None:
        pad_to = pad_multiple(implementation)
    if key_lengths is not None and mask is not None:
        raise ValueError("attention: pass either mask or key_lengths, not both")
    b, t, s = q.shape[0], q.shape[1], k.shape[1]
    tp, sp = pad_length(t, pad_to), pad_length(s, pad_to)
    lengths = None
    if key_lengths is not None:
        lengths = (
            jnp.full((b,), t, jnp.int32),
            jnp.broadcast_to(jnp.asarray(key_lengths, jnp.int32), (b,)),
        )
    if mask is not None and (tp or sp or implementation == "cudnn"):
        # cuDNN takes a mask only as a bias with full query and key lengths; padding needs them too.
        mask = jnp.broadcast_to(mask, (b, mask.shape[1], t, s))
    if tp or sp:
        q, k, v = pad_axis(q, 1, tp), pad_axis(k, 1, sp), pad_axis(v, 1, sp)
        if (
            mask is not None
        ):  # padded keys never attended; padded queries repeat the last row (dropped below)
            mask = pad_axis(pad_axis(mask, 2, tp, mode="edge"), 3, sp)
        elif lengths is None:
            lengths = (jnp.full((b,), t, jnp.int32), jnp.full((b,), s, jnp.int32))
    out = jax.nn.dot_product_attention(
        q,
        k,
        v,
        scale=scale,
        mask=mask,
        is_causal=is_causal,
        implementation=implementation,
        query_seq_lengths=None if lengths is None else lengths[0],
        key_value_seq_lengths=None if lengths is None else lengths[1],
    )
    return out[:, :t] if tp else out


def drop_path(
    x: jax.Array, rate: jax.Array | float, rng: jax.Array | None, deterministic: bool
) -> jax.Array:
    """Stochastic depth: zero whole samples (axis 0) with probability `rate`, rescale the rest."""
    if deterministic or rng is None:
        return x
    keep = 1.0 - jnp.asarray(rate, jnp.float32)
    shape = (x.shape[0],) + (1,) * (x.ndim - 1)
    mask = jax.random.bernoulli(rng, keep, shape)
    return jnp.where(mask, x / keep.astype(x.dtype), jnp.zeros_like(x))
