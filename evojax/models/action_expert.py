"""Flow-matching action expert of Evo-Depth (reference `FlowmatchingActionHead`),
with a context K/V cache.

Velocity v(x, t | context, state), B samples, E embed, H horizon, D per-action dim, S context
tokens:
  state token   s = state_encoder(state)                            (B, 1, E)   fc1, ReLU, fc2
  context       c = [context; s]                                    (B, S+1, E) (not normed)
  time          te = pe_time[floor(1000·t)]                         (B, E)      no learned time MLP
  actions       a = W3(ReLU(W2(ReLU(W1(x)) + pe_pos)))              (B, H, E)
  block k       a = a + MHA(q=LN1(a), k=v=c);  a = a + FF(LN2(a) + te)
                FF = Linear, exact GELU, Linear
  output        v = mlp_head(seq_pool_proj(flatten(norm_out(a))))    (B, H·D)    index h·D + d

Variables: 'params' (trainable) and 'buffers' (the two sinusoid tables, `time_pos_enc/pe` (1000, E)
and `action_encoder/pos_encoding/pe` (H, E); never trained, not counted as params). They are
initialised with the reference formula; a converted checkpoint brings its own (bf16-rounded) tables,
which are loaded instead, so that the checkpoint's exact values are used. Apply with
`{'params': ..., 'buffers': ...}`; `sinusoid_buffers(config)` builds the buffer tree without `init`.

Cross-attention K/V of the context do not depend on x or t: `encode_context` computes them once
(`ContextKV`), `velocity` consumes them, and `__call__` = velocity(encode_context(...)). Where the
attention implementation wants padded lengths (cuDNN: multiples of 8) the cache is padded once
there, with the padded keys excluded, instead of in every denoising step; likewise `velocity` pads
the action tokens once before the blocks and drops the padded rows after them, not in every block.
Attention dropout (`config.dropout`, on the probabilities as in torch.nn.MultiheadAttention) is
active only with `deterministic=False` and needs the 'dropout' rng.

With `num_categories` C > 1 the encoders and the head use category-specific linears: weight
(C, in, out) and bias (C, out) picked by each sample's category id (the reference
`CategorySpecificLinear`, whose weight is *not* transposed like nn.Linear). With C = 1 they are
plain Dense layers named `linear`.

Precision: Dense layers compute in `dtype`; LayerNorms output fp32 and the time embedding is added
in fp32 (the reference's bf16 autocast semantics); the velocity is returned in `dtype`.

Logical axes: embed, embed_out, heads, head_dim, mlp (block FF), hidden (head/state MLPs), action
(D), action_out (H·D), state, action_seq (H·E of seq_pool_proj), category.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from evojax.models.action_head import head_setting, register_action_head
from evojax.models.layers import (
    Dense,
    LayerNorm,
    attention,
    gelu_exact,
    pad_axis,
    pad_length,
    pad_multiple,
)
from evojax.models.settings import POSITIVE_INT, PROBABILITY, setting
from evojax.models.stack import RematPolicy, remat_setting

CategoryInit = Literal["xavier", "randn"]


@register_action_head("action_expert")
@dataclasses.dataclass(frozen=True)
class ActionExpertConfig:
    embed_dim: int = 896
    num_heads: int = 8
    ff_dim: int = 3584
    num_layers: int = 8
    hidden_dim: int = 1024  # mlp_head hidden
    state_hidden_dim: int = 1024  # state_encoder hidden
    horizon: int = head_setting("horizon", 50)
    per_action_dim: int = head_setting("per_action_dim", 24)
    state_dim: int = head_setting("state_dim", 24)
    num_categories: int = setting(
        1, "embodiments with their own encoder/head weights", expected=POSITIVE_INT
    )
    dropout: float = setting(
        0.2, "on the head's attention probabilities, training only", expected=PROBABILITY
    )
    # key-padding mask over the context (the reference has none)
    use_context_mask: bool = head_setting("use_context_mask", False)
    num_time_positions: int = 1000
    norm_eps: float = 1e-5
    category_init: CategoryInit = (
        "xavier"  # C > 1 only; 'randn' = the reference's N(0,1) weight and bias
    )
    remat: RematPolicy = remat_setting("expert")
    attention_impl: str | None = None
    context_pad_to: int | None = None  # K/V cache length multiple; None = what attention_impl needs
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def kv_pad_to(self) -> int:
        """Length multiple of the cached context K/V and of the action tokens in the blocks;
        0 = none."""
        return (
            pad_multiple(self.attention_impl)
            if self.context_pad_to is None
            else self.context_pad_to
        )

    @property
    def action_dim(self) -> int:
        return self.horizon * self.per_action_dim

    def build(self) -> ActionExpert:
        """The head's module (the `evojax.models.action_head` interface)."""
        return ActionExpert(self)

    @classmethod
    def full(cls, **kw) -> ActionExpertConfig:
        return cls(**kw)

    @classmethod
    def tiny(cls, **kw) -> ActionExpertConfig:
        base = dict(
            embed_dim=32,
            num_heads=4,
            ff_dim=128,
            num_layers=2,
            hidden_dim=40,
            state_hidden_dim=24,
            horizon=5,
            per_action_dim=3,
            state_dim=6,
        )
        return cls(**{**base, **kw})

    def validate(self) -> None:
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}"
            )
        if self.embed_dim % 2:
            raise ValueError(
                f"embed_dim must be even for the sinusoid tables, got {self.embed_dim}"
            )
        if self.num_categories < 1:
            raise ValueError(f"num_categories must be >= 1, got {self.num_categories}")
        if self.category_init not in ("xavier", "randn"):
            raise ValueError(
                f"category_init must be 'xavier' or 'randn', got {self.category_init!r}"
            )
        if self.context_pad_to is not None and (
            not isinstance(self.context_pad_to, int) or self.context_pad_to < 0
        ):
            raise ValueError(
                f"context_pad_to must be None or an int >= 0, got {self.context_pad_to!r}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")


class ContextKV(NamedTuple):
    """Per-block cross-attention keys/values, each (B, L, heads, head_dim) with L = S+1 rounded up
    to the config's pad multiple; mask (B, L) bool or None; lengths (B,) int = S+1 when padded
    without a mask (keys from there on are padding), else None."""

    keys: tuple[jax.Array, ...]
    values: tuple[jax.Array, ...]
    mask: jax.Array | None
    lengths: jax.Array | None = None


def sinusoid_table(length: int, dim: int) -> np.ndarray:
    """(length, dim) fp32: [p, 2i] = sin(p·10000^(-2i/dim)), [p, 2i+1] = cos(same),
    as the reference computes it."""
    div = np.exp(np.arange(0, dim, 2, dtype=np.float32) * np.float32(-(math.log(10000.0) / dim)))
    ang = np.arange(length, dtype=np.float32)[:, None] * div[None, :]
    pe = np.zeros((length, dim), np.float32)
    pe[:, 0::2], pe[:, 1::2] = np.sin(ang), np.cos(ang)
    return pe


def sinusoid_buffers(config: ActionExpertConfig) -> dict:
    """The 'buffers' collection of `ActionExpert(config)` computed from the formula."""
    return {
        "time_pos_enc": {
            "pe": jnp.asarray(sinusoid_table(config.num_time_positions, config.embed_dim))
        },
        "action_encoder": {
            "pos_encoding": {"pe": jnp.asarray(sinusoid_table(config.horizon, config.embed_dim))}
        },
    }


def time_to_index(t: jax.Array, num_positions: int = 1000) -> jax.Array:
    """Reference time index `(t * 1000).long()`: floor of the product in t's dtype,
    clipped to the table."""
    idx = jnp.floor(t * jnp.asarray(num_positions, t.dtype)).astype(jnp.int32)
    return jnp.clip(idx, 0, num_positions - 1)


class SinusoidTable(nn.Module):
    """Non-trainable (length, dim) table in the 'buffers' collection, variable `pe`, always fp32."""

    length: int
    dim: int

    def setup(self):
        self.pe = self.variable(
            "buffers", "pe", lambda: jnp.asarray(sinusoid_table(self.length, self.dim))
        )

    def __call__(self) -> jax.Array:
        pe = self.pe.value
        if pe.shape != (self.length, self.dim):
            raise ValueError(
                f"buffer {self.name}/pe: expected shape {(self.length, self.dim)}, got {pe.shape}"
            )
        return pe


class CategoryLinear(nn.Module):
    """x (B, ..., in) -> (B, ..., features). C = 1: Dense `linear`; C > 1: weight
    (C, in, out)[category_id]."""

    features: int
    num_categories: int
    axes: tuple[str, str]
    category_init: CategoryInit = "xavier"
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, category_id: jax.Array) -> jax.Array:
        if self.num_categories == 1:
            return Dense(
                self.features,
                self.axes,
                init="torch",
                dtype=self.dtype,
                param_dtype=self.param_dtype,
                name="linear",
            )(x)
        c, din = self.num_categories, x.shape[-1]
        if self.category_init == "randn":
            w_init, b_init = nn.initializers.normal(1.0), nn.initializers.normal(1.0)
        else:  # xavier-uniform per category (fan_in = in, fan_out = out), zero bias: Evo-1's fix
            w_init = nn.initializers.variance_scaling(
                1.0, "fan_avg", "uniform", in_axis=-2, out_axis=-1, batch_axis=(0,)
            )
            b_init = nn.initializers.zeros_init()
        w = self.param(
            "weight",
            nn.with_logical_partitioning(w_init, ("category",) + tuple(self.axes)),
            (c, din, self.features),
            self.param_dtype,
        )
        b = self.param(
            "bias",
            nn.with_logical_partitioning(b_init, ("category", self.axes[1])),
            (c, self.features),
            self.param_dtype,
        )
        w_sel = jnp.take(jnp.asarray(w, self.dtype), category_id, axis=0)  # (B, in, out)
        b_sel = jnp.take(jnp.asarray(b, self.dtype), category_id, axis=0)  # (B, out)
        b_sel = b_sel.reshape(b_sel.shape[:1] + (1,) * (x.ndim - 2) + b_sel.shape[1:])
        return jnp.einsum("b...i,bio->b...o", x.astype(self.dtype), w_sel) + b_sel


class CategoryMLP(nn.Module):
    """fc1, ReLU, fc2 with category-specific linears."""

    hidden: int
    features: int
    num_categories: int
    axes_in: str
    axes_hidden: str
    axes_out: str
    category_init: CategoryInit = "xavier"
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, category_id: jax.Array) -> jax.Array:
        kw = dict(
            num_categories=self.num_categories,
            category_init=self.category_init,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
        )
        x = jax.nn.relu(
            CategoryLinear(self.hidden, axes=(self.axes_in, self.axes_hidden), name="fc1", **kw)(
                x, category_id
            )
        )
        return CategoryLinear(
            self.features, axes=(self.axes_hidden, self.axes_out), name="fc2", **kw
        )(x, category_id)


class ActionEncoder(nn.Module):
    """x (B, H, D) -> (B, H, E): W1, ReLU, + position table, W2, ReLU, W3."""

    config: ActionExpertConfig

    @nn.compact
    def __call__(self, x: jax.Array, category_id: jax.Array) -> jax.Array:
        cfg = self.config
        kw = dict(
            num_categories=cfg.num_categories,
            category_init=cfg.category_init,
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
        )
        e = cfg.embed_dim
        pe = SinusoidTable(cfg.horizon, e, name="pos_encoding")()
        h = jax.nn.relu(
            CategoryLinear(e, axes=("action", "embed"), name="W1", **kw)(x, category_id)
        )
        h = h + pe[None].astype(h.dtype)
        h = jax.nn.relu(
            CategoryLinear(e, axes=("embed", "embed_out"), name="W2", **kw)(h, category_id)
        )
        return CategoryLinear(e, axes=("embed", "embed_out"), name="W3", **kw)(h, category_id)


class CrossAttentionBlock(nn.Module):
    """Pre-LN cross-attention block; `kv` precomputes this block's keys/values from the context."""

    config: ActionExpertConfig

    def setup(self):
        cfg = self.config
        kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, init="torch")
        hd = (cfg.num_heads, cfg.head_dim)
        self.q = Dense(hd, ("embed", "heads", "head_dim"), **kw)
        self.k = Dense(hd, ("embed", "heads", "head_dim"), **kw)
        self.v = Dense(hd, ("embed", "heads", "head_dim"), **kw)
        self.out_proj = Dense(cfg.embed_dim, ("heads", "head_dim", "embed"), in_dims=2, **kw)
        # fp32 out, as autocast
        ln = dict(epsilon=cfg.norm_eps, dtype=jnp.float32, param_dtype=cfg.param_dtype)
        self.norm1, self.norm2 = LayerNorm(**ln), LayerNorm(**ln)
        self.ff_0 = Dense(cfg.ff_dim, ("embed", "mlp"), **kw)
        self.ff_2 = Dense(cfg.embed_dim, ("mlp", "embed"), **kw)
        self.attn_dropout = nn.Dropout(cfg.dropout)

    def kv(self, context: jax.Array) -> tuple[jax.Array, jax.Array]:
        """context (B, S, E) -> k, v (B, S, heads, head_dim)."""
        return self.k(context), self.v(context)

    def __call__(
        self,
        a: jax.Array,
        k: jax.Array,
        v: jax.Array,
        mask: jax.Array | None,
        lengths: jax.Array | None,
        time_emb: jax.Array,
        deterministic: bool,
    ) -> jax.Array:
        cfg = self.config
        q = self.q(self.norm1(a))
        scale = cfg.head_dim**-0.5
        key_mask = None if mask is None else mask[:, None, None, :]  # (B, 1, 1, S)
        if deterministic or cfg.dropout == 0.0:
            y = attention(
                q,
                k,
                v,
                scale=scale,
                mask=key_mask,
                implementation=cfg.attention_impl,
                pad_to=cfg.kv_pad_to,
                key_lengths=lengths,
            )
        else:
            if lengths is not None:
                key_mask = (jnp.arange(k.shape[1]) < lengths[:, None])[:, None, None, :]
            logits = jnp.einsum("bqnh,bknh->bnqk", q, k).astype(jnp.float32) * scale
            if key_mask is not None:
                logits = jnp.where(key_mask, logits, jnp.finfo(jnp.float32).min)
            probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
            probs = self.attn_dropout(probs, deterministic=False)
            y = jnp.einsum("bnqk,bknh->bqnh", probs, v)
        x = a + self.out_proj(y)
        h = self.norm2(x) + time_emb[:, None, :].astype(jnp.float32)
        return x + self.ff_2(gelu_exact(self.ff_0(h)))


def _check(name: str, arr: jax.Array, shape: tuple) -> None:
    if tuple(arr.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(arr.shape)}")


class ActionExpert(nn.Module):
    """Flow-matching velocity network; see the module docstring. Methods:

    __call__(context (B,S,E), state (B,state_dim), noisy_actions (B,H,D), t (B,)) -> velocity
    (B, H·D)
    encode_context(context, state) -> ContextKV;  velocity(kv, noisy_actions, t) -> (B, H·D)
    `t` may be replaced by `time_index` (B,) int (the sampler's exact reference indices).
    """

    config: ActionExpertConfig

    def setup(self):
        cfg = self.config
        cfg.validate()
        kw = dict(
            num_categories=cfg.num_categories,
            category_init=cfg.category_init,
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
        )
        self.time_pos_enc = SinusoidTable(cfg.num_time_positions, cfg.embed_dim)
        self.state_encoder = CategoryMLP(
            cfg.state_hidden_dim,
            cfg.embed_dim,
            axes_in="state",
            axes_hidden="hidden",
            axes_out="embed",
            **kw,
        )
        self.action_encoder = ActionEncoder(cfg)
        block = CrossAttentionBlock
        if cfg.remat != "none":
            policy = {
                "full": jax.checkpoint_policies.nothing_saveable,
                "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
            }[cfg.remat]
            block = nn.remat(CrossAttentionBlock, policy=policy, static_argnums=(7,))
        self.transformer_blocks = [block(cfg) for _ in range(cfg.num_layers)]
        # fp32 out, as autocast
        ln = dict(epsilon=cfg.norm_eps, dtype=jnp.float32, param_dtype=cfg.param_dtype)
        self.norm_out = LayerNorm(**ln)
        self.seq_pool_proj = Dense(
            cfg.embed_dim,
            ("action_seq", "embed"),
            init="torch",
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
        )
        self.mlp_head = CategoryMLP(
            cfg.hidden_dim,
            cfg.action_dim,
            axes_in="embed",
            axes_hidden="hidden",
            axes_out="action_out",
            **kw,
        )

    # ---- input handling -------------------------------------------------------------------------
    def _category(self, category_id: jax.Array | int | None, b: int) -> jax.Array:
        if category_id is None:
            return jnp.zeros((b,), jnp.int32)
        cid = jnp.asarray(category_id)
        if not jnp.issubdtype(cid.dtype, jnp.integer):
            raise ValueError(
                f"category_id: expected integer ids of shape () or ({b},), got dtype {cid.dtype}"
            )
        if cid.ndim == 0:
            return jnp.broadcast_to(cid.astype(jnp.int32), (b,))
        _check("category_id", cid, (b,))
        return cid.astype(jnp.int32)

    def _time_emb(self, t, time_index, b: int) -> jax.Array:
        cfg = self.config
        if (t is None) == (time_index is None):
            raise ValueError("pass exactly one of t (B,) float in [0, 1] and time_index (B,) int")
        if t is not None:
            t = jnp.asarray(t)
            if not jnp.issubdtype(t.dtype, jnp.floating):
                raise ValueError(f"t: expected floats of shape () or ({b},), got dtype {t.dtype}")
            if t.ndim != 0:
                _check("t", t, (b,))
            idx = time_to_index(t, cfg.num_time_positions)
        else:
            idx = jnp.asarray(time_index)
            if not jnp.issubdtype(idx.dtype, jnp.integer):
                raise ValueError(
                    f"time_index: expected integers of shape () or ({b},), got dtype {idx.dtype}"
                )
            if idx.ndim != 0:
                _check("time_index", idx, (b,))
            idx = jnp.clip(idx, 0, cfg.num_time_positions - 1)
        idx = jnp.broadcast_to(idx, (b,))
        return jnp.take(self.time_pos_enc(), idx, axis=0)  # (B, E) fp32

    # ---- public methods -------------------------------------------------------------------------
    def encode_context(
        self,
        context: jax.Array,
        state: jax.Array,
        category_id=None,
        context_mask: jax.Array | None = None,
    ) -> ContextKV:
        """context (B, S, E), state (B, state_dim), context_mask (B, S) bool
        (used iff config.use_context_mask)
        -> ContextKV over the S+1 tokens [context; state token]."""
        cfg = self.config
        if context.ndim != 3 or context.shape[-1] != cfg.embed_dim:
            raise ValueError(
                f"context: expected shape (B, S, {cfg.embed_dim}), got {context.shape}"
            )
        b, s, _ = context.shape
        _check("state", state, (b, cfg.state_dim))
        cid = self._category(category_id, b)
        state_tok = self.state_encoder(state, cid)[:, None, :]
        ctx = jnp.concatenate([context.astype(cfg.dtype), state_tok.astype(cfg.dtype)], axis=1)
        mask = None
        if cfg.use_context_mask:
            if context_mask is None:
                mask = jnp.ones((b, s + 1), bool)
            else:
                _check("context_mask", context_mask, (b, s))
                mask = jnp.concatenate([context_mask.astype(bool), jnp.ones((b, 1), bool)], axis=1)
        lengths = None
        extra = pad_length(s + 1, cfg.kv_pad_to)
        if extra:  # padded keys are never attended: masked, or beyond `lengths`
            ctx = pad_axis(ctx, 1, extra)
            if mask is None:
                lengths = jnp.full((b,), s + 1, jnp.int32)
            else:
                mask = pad_axis(mask, 1, extra)
        keys, values = zip(*(blk.kv(ctx) for blk in self.transformer_blocks))
        return ContextKV(tuple(keys), tuple(values), mask, lengths)

    def velocity(
        self,
        kv: ContextKV,
        noisy_actions: jax.Array,
        t: jax.Array | None = None,
        *,
        time_index: jax.Array | None = None,
        category_id=None,
        deterministic: bool = True,
    ) -> jax.Array:
        """kv from `encode_context`, noisy_actions (B, H, D),
        t (B,) -> velocity (B, H·D) in config.dtype."""
        cfg = self.config
        if len(kv.keys) != cfg.num_layers or len(kv.values) != cfg.num_layers:
            raise ValueError(
                f"kv: expected {cfg.num_layers} blocks of keys/values, got {len(kv.keys)}"
            )
        b = kv.keys[0].shape[0]
        _check("noisy_actions", noisy_actions, (b, cfg.horizon, cfg.per_action_dim))
        cid = self._category(category_id, b)
        time_emb = self._time_emb(t, time_index, b)
        a = self.action_encoder(noisy_actions, cid)
        # the dropout path pads nothing
        pad = cfg.kv_pad_to if deterministic or cfg.dropout == 0.0 else 0
        # action tokens attend only to the context: padded rows never reach the real ones
        a = pad_axis(a, 1, pad_length(cfg.horizon, pad))
        for blk, k, v in zip(self.transformer_blocks, kv.keys, kv.values):
            a = blk(a, k, v, kv.mask, kv.lengths, time_emb, deterministic)
        a = self.norm_out(a[:, : cfg.horizon])
        pooled = self.seq_pool_proj(a.reshape(b, cfg.horizon * cfg.embed_dim))
        return self.mlp_head(pooled, cid)

    def __call__(
        self,
        context: jax.Array,
        state: jax.Array,
        noisy_actions: jax.Array,
        t: jax.Array | None = None,
        *,
        time_index: jax.Array | None = None,
        category_id=None,
        context_mask: jax.Array | None = None,
        deterministic: bool = True,
    ) -> jax.Array:
        """context (B, S, E), state (B, state_dim), noisy_actions (B, H, D),
        t (B,) -> velocity (B, H·D)."""
        kv = self.encode_context(context, state, category_id, context_mask)
        return self.velocity(
            kv,
            noisy_actions,
            t,
            time_index=time_index,
            category_id=category_id,
            deterministic=deterministic,
        )
