"""The `model` section of a training config (ml_collections) -> `EvoDepthConfig`."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import ml_collections

from evojax.models.evo_depth import EvoDepthConfig
from evojax.models.layers import ATTENTION_CHOICES, resolve_attention_pair

PRESETS = ("full", "small", "tiny")
ATTENTION = (*ATTENTION_CHOICES, "")  # model.attention_impl: '' = 'xla'
COMPUTE_DTYPES = ("float32", "bfloat16", "float16")  # model.dtype, param_dtype; frozen_dtype


def model_section(preset: str = "full") -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.preset = preset  # 'full' (the paper's model), 'small' (from-scratch sim runs), 'tiny' (tests)
    c.use_depth = True  # False: Evo-1 (no IDEM / SEM)
    c.dtype = "bfloat16"  # compute dtype
    c.param_dtype = "float32"  # master params
    c.scan_layers = False  # nn.scan over InternViT / Qwen2 layers
    c.remat = (
        "none"  # 'none' | 'full' | 'dots', or per tower: 'vision=full+idem=full' (others none)
    )
    c.mask_mode = "flash"  # LLM masked-query semantics: 'flash' (reference) | 'eager'
    c.film_mode = "reference"  # 'reference' (h·γ+β) | 'one_plus' (h·(1+γ)+β, zero-init)
    c.use_context_mask = False  # key-padding mask in the action head's cross-attention
    c.dropout = 0.2  # attention dropout of the action head
    c.drop_path_rate = 0.1  # InternViT stochastic depth (training only)
    c.horizon = 50
    c.per_action_dim = 24
    c.state_dim = 24
    c.num_categories = 1
    c.num_inference_steps = 50
    c.sampler_unroll = 1  # Euler loop unroll (50 = fully: no per-step loop sync on GPUs)
    c.t_dtype = "float32"  # 'bfloat16' rounds t as the reference's DeepSpeed run
    c.attention_impl = (
        "auto"  # 'auto' (cuDNN's fused kernels on GPUs for bf16/fp16, the expert on XLA's;
    )
    # XLA's elsewhere) | 'cudnn' | 'xla' | '' (= 'xla')
    c.image_size = 0  # > 0: InternViT and IDEM input size (a multiple of 28); 0 = the preset's
    c.vit_pixels_bf16 = True  # InternViT pixels rounded to bf16 whatever the dtype (reference)
    return c


REMAT_POLICIES = ("none", "full", "dots")
TOWERS = ("vision", "idem", "lm", "expert")


def remat_policies(spec: str) -> dict[str, str]:
    """model.remat -> {tower: policy}: one policy for every tower ('full'), or 'tower=policy' pairs joined by
    '+' (e.g. 'vision=full+idem=full': recompute only the two image towers; unnamed towers 'none')."""
    if spec in REMAT_POLICIES:
        return dict.fromkeys(TOWERS, spec)
    out = dict.fromkeys(TOWERS, "none")
    for item in spec.split("+"):
        tower, sep, policy = item.partition("=")
        if not sep or tower not in TOWERS or policy not in REMAT_POLICIES:
            raise ValueError(
                f"model.remat: expected one of {REMAT_POLICIES} or 'tower=policy' pairs joined by '+' "
                f"(towers {TOWERS}), got {spec!r}"
            )
        out[tower] = policy
    return out


def build_model_config(c: ml_collections.ConfigDict, backend: str | None = None) -> EvoDepthConfig:
    """`backend` (default: JAX's) decides what model.attention_impl 'auto' means."""
    if c.preset not in PRESETS:
        raise ValueError(f"model.preset must be one of {PRESETS}, got {c.preset!r}")
    if c.attention_impl not in ATTENTION:
        raise ValueError(
            f"model.attention_impl must be one of {ATTENTION}, got {c.attention_impl!r}"
        )
    dt, pdt = jnp.dtype(c.dtype), jnp.dtype(c.param_dtype)
    base = getattr(EvoDepthConfig, c.preset)(dtype=dt, param_dtype=pdt)
    if c.attention_impl == "auto":
        impl, expert_impl = resolve_attention_pair("auto", dt, backend)
    else:  # an explicit choice is taken as given (a GPU config may be built and initialised on a host)
        impl = expert_impl = c.attention_impl or None
    bb = base.backbone
    size = int(c.get("image_size", 0) or 0)
    if size and size % 28:
        raise ValueError(
            f"model.image_size must be a multiple of 28 (patch 14, pixel shuffle 2), got {size}"
        )
    remat = remat_policies(c.remat)
    vision = dataclasses.replace(
        bb.vision,
        scan_layers=c.scan_layers,
        remat=remat["vision"],
        drop_path_rate=c.drop_path_rate,
        image_size=size or bb.vision.image_size,
    )
    idem = dataclasses.replace(
        base.idem, remat=remat["idem"], image_size=size or base.idem.image_size
    )
    lm = dataclasses.replace(
        bb.lm, scan_layers=c.scan_layers, remat=remat["lm"], mask_mode=c.mask_mode
    )
    expert = dataclasses.replace(
        base.expert,
        dropout=c.dropout,
        horizon=c.horizon,
        per_action_dim=c.per_action_dim,
        state_dim=c.state_dim,
        num_categories=c.num_categories,
        use_context_mask=c.use_context_mask,
        remat=remat["expert"],
    )
    cfg = dataclasses.replace(
        base,
        backbone=dataclasses.replace(bb, vision=vision, lm=lm),
        idem=idem,
        sem=dataclasses.replace(base.sem, film_mode=c.film_mode),
        expert=expert,
        use_depth=c.use_depth,
        num_inference_steps=c.num_inference_steps,
        sampler_unroll=int(c.get("sampler_unroll", 1)),
        t_dtype=jnp.dtype(c.t_dtype),
        vit_pixels_bf16=bool(c.get("vit_pixels_bf16", True)),
    )
    return cfg.with_attention(impl, expert_impl)
