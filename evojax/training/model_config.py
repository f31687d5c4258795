"""The `model` section of a training config (ml_collections) -> `EvoDepthConfig`.

The section's keys are the model settings (`evojax.models.settings`): the fields of `ModelRecipe`
below, which choose how the model is built, and the fields of the model's config dataclasses marked
with `setting(...)` (e.g. `ActionExpertConfig.horizon`, `LMConfig.mask_mode`), which are then set on
the built config by name. A new setting is one marked field in one dataclass; `model_section`,
`build_model_config` and the checks of `evojax.training.config_check` take it from there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import ml_collections

from evojax.models.action_head import (
    DEFAULT_ACTION_HEAD,
    action_head_config_class,
    action_head_names,
)
from evojax.models.evo_depth import EvoDepthConfig
from evojax.models.layers import ATTENTION_CHOICES, resolve_attention_pair
from evojax.models.settings import Setting, apply_settings, declared_settings, one_of, setting
from evojax.models.stack import REMAT_POLICIES, TOWERS, remat_policies

__all__ = [
    "ATTENTION",
    "COMPUTE_DTYPES",
    "PRESETS",
    "REMAT_POLICIES",
    "TOWERS",
    "ModelRecipe",
    "build_model_config",
    "model_section",
    "model_settings",
    "remat_policies",
    "section_values",
]

PRESETS = ("full", "small", "tiny")
ATTENTION = (*ATTENTION_CHOICES, "")  # model.attention_impl: '' = 'xla'
COMPUTE_DTYPES = ("float32", "bfloat16", "float16")  # model.dtype, param_dtype; frozen_dtype


@dataclasses.dataclass(frozen=True)
class ModelRecipe:
    """The settings that choose how the model is built, before its fields' own settings apply."""

    preset: str = setting(
        "full",
        "'full' (the paper's model), 'small' (from-scratch sim runs), 'tiny' (tests)",
        expected=one_of(PRESETS),
    )
    dtype: str = setting(
        "bfloat16", "compute dtype of every tower", expected=one_of(COMPUTE_DTYPES)
    )
    param_dtype: str = setting(
        "float32", "dtype of the master params", expected=one_of(COMPUTE_DTYPES)
    )
    attention_impl: str = setting(
        "auto",
        "'auto' (cuDNN's fused kernels on GPUs for bf16/fp16, the action head on XLA's; XLA's "
        "elsewhere) | 'cudnn' | 'xla' | '' (= 'xla')",
        expected=one_of(ATTENTION),
    )
    action_head: str = setting(
        DEFAULT_ACTION_HEAD,
        "the action head, a name of evojax.models.action_head.ACTION_HEADS",
        expected=one_of(action_head_names),
    )


def model_settings() -> dict[str, Setting]:
    """Every key of the `model` section -> its setting: the recipe's, then those of the default
    model's config tree and of every registered action head's config."""
    heads = [action_head_config_class(name) for name in action_head_names()]
    return declared_settings([ModelRecipe, EvoDepthConfig, *heads])


def model_section(preset: str = "full") -> ml_collections.ConfigDict:
    """The `model` section with every setting at its default, and `preset`."""
    c = ml_collections.ConfigDict({k: s.section_default for k, s in model_settings().items()})
    c.preset = preset
    return c


def section_values(c: Mapping[str, Any]) -> dict[str, Any]:
    """The `model` section's value of every setting (absent keys: the default). ValueError naming
    each unknown key and each value its setting does not accept."""
    settings = model_settings()
    unknown = sorted(set(c.keys()) - set(settings))
    if unknown:
        raise ValueError(
            "; ".join(f"config.model.{k}: unknown key" for k in unknown)
            + f" (config.model has: {', '.join(sorted(settings))})"
        )
    values = {k: c.get(k, s.section_default) for k, s in settings.items()}
    bad = [
        f"config.model.{k} must be {s.expected.phrase()}, got {values[k]!r}"
        for k, s in settings.items()
        if not s.expected.ok(values[k])
    ]
    if bad:
        raise ValueError("; ".join(bad))
    return values


def build_model_config(c: Mapping[str, Any], backend: str | None = None) -> EvoDepthConfig:
    """The `model` section `c` -> `EvoDepthConfig`: the preset at the section's dtypes, with its
    action head, then every marked field set from the section, then the attention implementation.
    `backend` (default: JAX's) decides what model.attention_impl 'auto' means."""
    values = section_values(c)
    recipe = ModelRecipe(**{f.name: values[f.name] for f in dataclasses.fields(ModelRecipe)})
    dt, pdt = jnp.dtype(recipe.dtype), jnp.dtype(recipe.param_dtype)
    base = getattr(EvoDepthConfig, recipe.preset)(dtype=dt, param_dtype=pdt)
    cfg = apply_settings(base.with_action_head(recipe.action_head), values)
    if recipe.attention_impl == "auto":
        impl, expert_impl = resolve_attention_pair("auto", dt, backend)
    else:  # an explicit choice is taken as given (a GPU config may be built and set up on a host)
        impl = expert_impl = recipe.attention_impl or None
    return cfg.with_attention(impl, expert_impl)
