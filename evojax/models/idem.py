"""IDEM: the Depth-Anything-3 (DA3-BASE) DinoV2 ViT-B/14 backbone with alternating local/global
attention.

images (B, V, H, W, 3) normalized NHWC, H = W = `image_size` -> features (B, V, g², 2·dim),
g = H/14: per view, [output of the last *local* block ‖ final-norm(output of the last block)], token
0 dropped, in the original view order. Full size: (B, 3, 504, 504, 3) -> (B, 3, 1296, 1536).

Block i (DA3 rules, with `alt_start` a):
  * local attention (inside one view) unless a != -1 and i >= a and i is odd, then global (all views
    of a sample at once);
  * per-head LayerNorm on q, k from `qknorm_start`; 2D RoPE from `rope_start`, positions
    local (y+1, x+1) / global (1, 1) for patches, (0, 0) for token 0;
  * before block a-1 (V >= 3): the reference view (`ref_view_strategy`) moves to position 0, the
    others keep their order; before block a: token 0 := camera_token[0] (reference) / [1] (others).
Each sample picks its own reference view (gather with per-sample permutations). The residual
stream and everything outside the matmuls / attention stays fp32, as under torch autocast(bf16).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from evojax.models.intern_vit import image_size_setting
from evojax.models.layers import (
    Dense,
    LayerNorm,
    attention,
    gelu_exact,
    pad_axis,
    pad_length,
    pad_multiple,
)
from evojax.models.stack import RematPolicy, remat_setting

RefViewStrategy = Literal["saddle_balanced", "first"]
REF_SELECTION_MIN_VIEWS = 3  # DA3's THRESH_FOR_REF_SELECTION

_REMAT_POLICIES = {
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


@dataclasses.dataclass(frozen=True)
class IDEMConfig:
    """DA3 DinoV2 backbone hyper-parameters.
    `alt_start`/`qknorm_start`/`rope_start` = -1 disables."""

    patch_size: int = 14
    dim: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_dim: int = 3072
    alt_start: int = 4
    qknorm_start: int = 4
    rope_start: int = 4
    rope_base: float = 100.0
    image_size: int = image_size_setting(504)
    pos_grid: int = (
        37  # grid of the checkpoint's pos_embed (518 px pretraining); stored interpolated
    )
    ln_eps: float = 1e-6
    final_norm_eps: float = 1e-5
    qk_norm_eps: float = 1e-5
    ref_view_strategy: RefViewStrategy = "saddle_balanced"
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    remat: RematPolicy = remat_setting("idem")
    attention_impl: str | None = None
    seq_pad_to: int | None = (
        None  # per-view token multiple in the local blocks; None = what attention_impl needs
    )

    def __post_init__(self):
        if self.dim % self.num_heads:
            raise ValueError(f"dim {self.dim} is not divisible by num_heads {self.num_heads}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}"
            )
        if self.rope_start != -1 and self.head_dim % 4:
            raise ValueError(f"2D RoPE needs head_dim % 4 == 0, got head_dim {self.head_dim}")
        for name in ("alt_start", "qknorm_start", "rope_start"):
            if getattr(self, name) < -1:
                raise ValueError(f"{name} must be -1 (off) or >= 0, got {getattr(self, name)}")
        if self.ref_view_strategy not in ("saddle_balanced", "first"):
            raise ValueError(
                "ref_view_strategy must be 'saddle_balanced' or 'first', got "
                f"{self.ref_view_strategy!r}"
            )
        if self.remat not in ("none", "full", "dots"):
            raise ValueError(f"remat must be 'none', 'full' or 'dots', got {self.remat!r}")

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_tokens(self) -> int:
        """Tokens per view: token 0 + grid² patches."""
        return 1 + self.grid**2

    @property
    def pad_to(self) -> int:
        """Multiple each view's tokens are padded to once,
        before the blocks (cuDNN: 8); 0 = none."""
        return pad_multiple(self.attention_impl) if self.seq_pad_to is None else self.seq_pad_to

    def is_global(self, i: int) -> bool:
        return self.alt_start != -1 and i >= self.alt_start and i % 2 == 1

    def has_qk_norm(self, i: int) -> bool:
        return self.qknorm_start != -1 and i >= self.qknorm_start

    def has_rope(self, i: int) -> bool:
        return self.rope_start != -1 and self.rope_base > 0 and i >= self.rope_start

    @classmethod
    def full(cls, **kw) -> IDEMConfig:
        """DA3-BASE at 504 px."""
        return cls(**kw)

    @classmethod
    def tiny(cls, **kw) -> IDEMConfig:
        base = dict(
            dim=64,
            depth=6,
            num_heads=4,
            mlp_dim=256,
            alt_start=2,
            qknorm_start=2,
            rope_start=2,
            image_size=56,
            pos_grid=5,
        )
        return cls(**{**base, **kw})


# --------------------------------------------------------------------------------------------- RoPE
def rope_positions(grid: int, kind: Literal["local", "global"]) -> np.ndarray:
    """(1 + grid², 2) int (y, x): token 0 at (0, 0); patches (y+1, x+1) row-major, or all (1, 1)."""
    if kind == "local":
        yy, xx = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
        patches = np.stack([yy.ravel(), xx.ravel()], axis=-1) + 1
    elif kind == "global":
        patches = np.ones((grid * grid, 2), np.int64)
    else:
        raise ValueError(f"kind must be 'local' or 'global', got {kind!r}")
    return np.concatenate([np.zeros((1, 2), np.int64), patches], axis=0)


def rope_2d_tables(
    positions: np.ndarray, head_dim: int, base: float
) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin (T, head_dim) fp32 for `positions` (T, 2) (y, x).

    Dims [0, hd/2) rotate by y, [hd/2, hd) by x; inside each half, inv_freq_j = base^(-2j/(hd/2))
    duplicated (rotate-half pairs (j, j + hd/4)). Angles in fp32 as DA3 computes them.
    """
    half = head_dim // 2
    exps = np.arange(0, half, 2, dtype=np.float32) / np.float32(half)
    inv_freq = (np.float32(1.0) / np.power(np.float32(base), exps)).astype(np.float32)
    ang = positions.astype(np.float32)[:, :, None] * inv_freq  # (T, 2, hd/4)
    ang = np.concatenate([ang, ang], axis=-1).reshape(positions.shape[0], head_dim)
    return np.cos(ang).astype(np.float32), np.sin(ang).astype(np.float32)


def apply_rope_2d(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x (B, T, N, hd); cos/sin (T, hd). Rotate-half inside each of the two halves."""
    a, b, c, d = jnp.split(x, 4, axis=-1)
    rot = jnp.concatenate([-b, a, -d, c], axis=-1)
    return x * cos[:, None, :] + rot * sin[:, None, :]


# -------------------------------------------------------------------------------- reference view
def saddle_balanced_scores(tokens: jax.Array) -> jax.Array:
    """DA3 `saddle_balanced` balance score (B, V) from token 0 of each view (B, V, D); argmin wins.

    Per view: mean cosine similarity to the other views, L2 norm, unbiased variance of the unit
    feature; each min-max normalized over views (eps 1e-8); score = Σ |m − 0.5|. fp32.
    """
    if tokens.ndim != 3 or tokens.shape[1] < 2:
        raise ValueError(f"tokens: expected (B, V>=2, D), got {tokens.shape}")
    t = tokens.astype(jnp.float32)
    v = t.shape[1]
    norm = jnp.sqrt(jnp.sum(t * t, axis=-1))
    f = t / norm[..., None]
    sim = jnp.einsum("bvd,bwd->bvw", f, f, precision=jax.lax.Precision.HIGHEST)
    sim_score = jnp.sum(sim - jnp.eye(v, dtype=sim.dtype), axis=-1) / (v - 1)
    var = jnp.var(f, axis=-1, ddof=1)

    def minmax(m):
        lo, hi = jnp.min(m, axis=1, keepdims=True), jnp.max(m, axis=1, keepdims=True)
        return (m - lo) / (hi - lo + 1e-8)

    return sum(jnp.abs(minmax(m) - 0.5) for m in (sim_score, norm, var))


def reference_permutation(ref: jax.Array, num_views: int) -> jax.Array:
    """(B,) reference indices -> (B, V) gather indices: [ref, the others in order]."""
    pos = jnp.arange(num_views)[None, :]
    r = ref[:, None]
    perm = jnp.where((pos > 0) & (pos <= r), pos - 1, pos)
    return jnp.where(pos == 0, r, perm).astype(jnp.int32)


def _gather_views(x: jax.Array, idx: jax.Array) -> jax.Array:
    """x (B, V, ...), idx (B, V) -> x[b, idx[b, v]]."""
    return jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)


# --------------------------------------------------------------------------------------- modules
class IDEMAttention(nn.Module):
    """q, k, v (+ per-head LayerNorm, 2D RoPE) -> SDPA
    (scale hd^-½) -> proj. x (N, T, D) -> (N, T, D);
    only the first `num_valid` tokens are attended (None: all)."""

    cfg: IDEMConfig
    qk_norm: bool
    rope: bool
    num_valid: int | None = None

    @nn.compact
    def __call__(
        self, x: jax.Array, cos: jax.Array | None = None, sin: jax.Array | None = None
    ) -> jax.Array:
        cfg = self.cfg
        hd = cfg.head_dim
        kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        q, k, v = (
            Dense((cfg.num_heads, hd), ("embed", "heads", "head_dim"), name=n, **kw)(x)
            for n in "qkv"
        )
        if self.qk_norm:  # autocast runs layer_norm (and hence RoPE) in fp32
            q = LayerNorm(
                cfg.qk_norm_eps, dtype=jnp.float32, param_dtype=cfg.param_dtype, name="q_norm"
            )(q)
            k = LayerNorm(
                cfg.qk_norm_eps, dtype=jnp.float32, param_dtype=cfg.param_dtype, name="k_norm"
            )(k)
        if self.rope:
            if cos is None or sin is None:
                raise ValueError("cos/sin: RoPE tables (T, head_dim) are required for a RoPE block")
            q = apply_rope_2d(q.astype(jnp.float32), cos, sin)
            k = apply_rope_2d(k.astype(jnp.float32), cos, sin)
        q, k, v = (a.astype(cfg.dtype) for a in (q, k, v))
        y = attention(
            q, k, v, scale=hd**-0.5, implementation=cfg.attention_impl, key_lengths=self.num_valid
        )
        return Dense(cfg.dim, ("heads", "head_dim", "embed"), in_dims=2, name="proj", **kw)(y)


class IDEMMlp(nn.Module):
    cfg: IDEMConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.cfg.dtype, param_dtype=self.cfg.param_dtype)
        x = gelu_exact(Dense(self.cfg.mlp_dim, ("embed", "mlp"), name="fc1", **kw)(x))
        return Dense(self.cfg.dim, ("mlp", "embed"), name="fc2", **kw)(x)


class IDEMBlock(nn.Module):
    """x += ls1·attn(norm1 x); x += ls2·mlp(norm2 x). x (N, T, D) fp32 -> (N, T, D) fp32."""

    cfg: IDEMConfig
    qk_norm: bool
    rope: bool
    num_valid: int | None = None  # tokens beyond are padding: never attended

    @nn.compact
    def __call__(
        self, x: jax.Array, cos: jax.Array | None = None, sin: jax.Array | None = None
    ) -> jax.Array:
        cfg = self.cfg
        norm = lambda name: LayerNorm(
            cfg.ln_eps, dtype=cfg.dtype, param_dtype=cfg.param_dtype, name=name
        )
        scale = lambda name: jnp.asarray(
            self.param(
                name,
                nn.with_logical_partitioning(nn.initializers.ones_init(), ("norm",)),
                (cfg.dim,),
                cfg.param_dtype,
            ),
            jnp.float32,
        )
        y = IDEMAttention(cfg, self.qk_norm, self.rope, self.num_valid, name="attn")(
            norm("norm1")(x), cos, sin
        )
        x = x + y.astype(jnp.float32) * scale("ls1")
        y = IDEMMlp(cfg, name="mlp")(norm("norm2")(x))
        return x + y.astype(jnp.float32) * scale("ls2")


class IDEM(nn.Module):
    """DA3 DinoV2 backbone: images (B, V, H, W, 3) normalized -> (B, V, grid², 2·dim) fp32."""

    cfg: IDEMConfig

    def _param(self, name, init, shape, axes):
        return jnp.asarray(
            self.param(name, nn.with_logical_partitioning(init, axes), shape, self.cfg.param_dtype),
            jnp.float32,
        )

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        cfg = self.cfg
        s, p, g, d = cfg.image_size, cfg.patch_size, cfg.grid, cfg.dim
        if images.ndim != 5 or images.shape[2:] != (s, s, 3):
            raise ValueError(f"images: expected (B, V, {s}, {s}, 3) NHWC, got {images.shape}")
        b, v = images.shape[:2]
        t = cfg.num_tokens

        patches = (
            images.reshape(b * v, g, p, g, p, 3)
            .transpose(0, 1, 3, 2, 4, 5)
            .reshape(b * v, g * g, p, p, 3)
        )
        x = Dense(
            d,
            ("patch", "patch", "channels", "embed"),
            in_dims=3,
            name="patch_embed",
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
        )(patches).astype(jnp.float32)
        cls = self._param(
            "cls_token", nn.initializers.normal(1e-6), (1, 1, d), (None, None, "embed")
        )
        pos = self._param(
            "pos_embed", nn.initializers.normal(0.02), (1, t, d), (None, "tokens", "embed")
        )
        x = jnp.concatenate([jnp.broadcast_to(cls, (b * v, 1, d)), x], axis=1) + pos
        x = x.reshape(b, v, t, d)
        # Each view's tokens are padded once (cuDNN's multiple), not in every local block's
        # attention; the global blocks attend over the views' real tokens only
        # (sliced out, padded back after).
        extra = pad_length(t, cfg.pad_to)
        x = pad_axis(x, 2, extra)
        tp = t + extra
        cam = None
        if cfg.alt_start != -1:
            cam = self._param(
                "camera_token", nn.initializers.normal(1.0), (1, 2, d), (None, None, "embed")
            )

        tables = {}
        if cfg.rope_start != -1:
            for kind in ("local", "global"):
                c, sn = rope_2d_tables(rope_positions(g, kind), cfg.head_dim, cfg.rope_base)
                if kind == "global":
                    c, sn = np.tile(c, (v, 1)), np.tile(sn, (v, 1))
                else:  # padded tokens rotate by nothing
                    c, sn = (
                        np.pad(c, ((0, extra), (0, 0)), constant_values=1.0),
                        np.pad(sn, ((0, extra), (0, 0))),
                    )
                tables[kind] = (jnp.asarray(c), jnp.asarray(sn))

        block_cls = IDEMBlock
        if cfg.remat != "none":
            block_cls = nn.remat(IDEMBlock, policy=_REMAT_POLICIES[cfg.remat])

        local_x, restore = x, None
        for i in range(cfg.depth):
            if (
                cfg.alt_start != -1
                and i == cfg.alt_start - 1
                and v >= REF_SELECTION_MIN_VIEWS
                and cfg.ref_view_strategy == "saddle_balanced"
            ):  # 'first' is the identity order
                ref = jnp.argmin(saddle_balanced_scores(x[:, :, 0]), axis=1)
                perm = reference_permutation(ref, v)
                x, local_x = _gather_views(x, perm), _gather_views(local_x, perm)
                restore = jnp.argsort(perm, axis=1)
            if cfg.alt_start != -1 and i == cfg.alt_start:
                tok0 = jnp.concatenate(
                    [cam[:, :1], jnp.broadcast_to(cam[:, 1:2], (1, v - 1, d))], axis=1
                )
                x = x.at[:, :, 0].set(jnp.broadcast_to(tok0, (b, v, d)))
                local_x = x  # DA3 overwrites in place; local_x aliases x here
            glob = cfg.is_global(i)
            rope = cfg.has_rope(i)
            cos, sin = tables["global" if glob else "local"] if rope else (None, None)
            blk = block_cls(
                cfg, cfg.has_qk_norm(i), rope, None if glob or not extra else t, name=f"blocks_{i}"
            )
            if glob:
                x = pad_axis(
                    blk(x[:, :, :t].reshape(b, v * t, d), cos, sin).reshape(b, v, t, d), 2, extra
                )
            else:
                x = blk(x.reshape(b * v, tp, d), cos, sin).reshape(b, v, tp, d)
                local_x = x

        y = LayerNorm(
            cfg.final_norm_eps, dtype=jnp.float32, param_dtype=cfg.param_dtype, name="norm"
        )(x)
        out = jnp.concatenate([local_x, y], axis=-1)[:, :, 1:t]
        if restore is not None:
            out = _gather_views(out, restore)
        return out
