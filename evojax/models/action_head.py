"""The action-head interface: what the policy, the flow-matching loss and the sampler need of a
head.

A head is a flax Module built from its config (`config.build()`), with parameters under the policy's
`action_head` and its constants in the 'buffers' collection. With B the batch, S the context length,
E = config.embed_dim, H = config.horizon and D = config.per_action_dim:

  encode_context(context (B, S, E), state (B, state_dim), category_id, context_mask (B, S) | None)
      -> cache: whatever does not depend on the noisy actions or t (computed once per chunk);
  velocity(cache, noisy_actions (B, H, D), t (B,) | None, *, time_index (B,) int | None,
           category_id, deterministic) -> velocity (B, H·D);
  __call__(context, state, noisy_actions, t, *, time_index, category_id, context_mask,
           deterministic) = velocity(encode_context(...), ...) (what `init` and the training loss
           run).

The heads are `ACTION_HEADS` (name -> its config class), chosen by `config.model.action_head`
(`EvoDepthConfig.action_head`); the default, 'action_expert', is `ActionExpert` (`action_expert.py`,
the Evo-1 cross-attention flow-matching head). A head registers itself when its module is imported:
`@register_action_head(name)` on its config class; `evojax/models/__init__.py` imports every head
module, so importing any of `evojax.models` fills the registry. Another head is a new file with a
config dataclass (the fields of `ActionHeadConfig`, with `head_setting` defaults for those the
training config sets, plus `build()`) decorated so, and its module, and one import line in
`evojax/models/__init__.py`. A head other than the preset's own is built as
`Config(embed_dim=E, dtype=..., param_dtype=...)` (its other sizes are its defaults) and then takes
the `config.model` settings its fields declare (`evojax.models.settings`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import jax

from evojax.models.settings import BOOL, POSITIVE_INT, setting

# name -> the head's config class, filled by `register_action_head` as the head modules are imported
ACTION_HEADS: dict[str, type] = {}
DEFAULT_ACTION_HEAD = "action_expert"


def register_action_head(name: str) -> Callable[[type], type]:
    """Class decorator: registers a head's config class as `name` (ValueError when another class
    holds the name already); returns the class unchanged."""

    def register(cls: type) -> type:
        held = ACTION_HEADS.get(name)
        if held is not None and held is not cls:
            raise ValueError(
                f"action head {name!r} is registered twice "
                f"({held.__qualname__}, {cls.__qualname__})"
            )
        ACTION_HEADS[name] = cls
        return cls

    return register


def action_head_names() -> tuple[str, ...]:
    return tuple(ACTION_HEADS)


def action_head_config_class(name: str) -> type:
    """The config class of the head registered as `name` (ValueError naming the choices)."""
    if name not in ACTION_HEADS:
        raise ValueError(f"action head {name!r} is not one of {action_head_names()}")
    return ACTION_HEADS[name]


_HEAD_SETTINGS = {
    "horizon": ("H: actions per chunk", POSITIVE_INT),
    "per_action_dim": ("D: padded action width", POSITIVE_INT),
    "state_dim": ("padded proprioceptive state width", POSITIVE_INT),
    "use_context_mask": ("key-padding mask of the context in the head's attention", BOOL),
}


def head_setting(name: str, default: Any) -> Any:
    """The field `name` (one of the interface's settings: horizon, per_action_dim, state_dim,
    use_context_mask) of a head's config, set from config.model.<name> as for every head."""
    doc, expected = _HEAD_SETTINGS[name]
    return setting(default, doc, expected=expected)


class ActionHeadConfig(Protocol):
    embed_dim: int  # E: width of the context tokens the head reads
    horizon: int  # H: actions per chunk
    per_action_dim: int  # D: padded action width
    state_dim: int
    num_time_positions: int  # the sampler's time indices run over [0, num_time_positions)
    use_context_mask: bool  # whether the head takes the context's key-padding mask
    dtype: Any  # compute dtype; the context reaches the head in it
    param_dtype: Any
    # a head's config is constructible from embed_dim, dtype and param_dtype alone (the rest: its
    # defaults), which is how a head other than the preset's own is built

    def build(self) -> ActionHead:
        """The head's flax Module for this config."""


class ActionHead(Protocol):
    config: ActionHeadConfig

    def apply(self, variables, *args, method=None, **kwargs) -> Any:
        """flax's `Module.apply`."""

    def encode_context(
        self,
        context: jax.Array,
        state: jax.Array,
        category_id=None,
        context_mask: jax.Array | None = None,
    ) -> Any:
        """-> the head's per-chunk cache (see the module docstring)."""

    def velocity(
        self,
        cache: Any,
        noisy_actions: jax.Array,
        t: jax.Array | None = None,
        *,
        time_index: jax.Array | None = None,
        category_id=None,
        deterministic: bool = True,
    ) -> jax.Array:
        """-> velocity (B, H·D)."""
