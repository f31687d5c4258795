"""The action-head interface: what the policy, the flow-matching loss and the sampler need of a head.

A head is a flax Module built from its config (`config.build()`), with parameters under the policy's
`action_head` and its constants in the 'buffers' collection. With B the batch, S the context length,
E = config.embed_dim, H = config.horizon and D = config.per_action_dim:

  encode_context(context (B, S, E), state (B, state_dim), category_id, context_mask (B, S) | None)
      -> cache: whatever does not depend on the noisy actions or t (computed once per chunk);
  velocity(cache, noisy_actions (B, H, D), t (B,) | None, *, time_index (B,) int | None,
           category_id, deterministic) -> velocity (B, H·D);
  __call__(context, state, noisy_actions, t, *, time_index, category_id, context_mask,
           deterministic) = velocity(encode_context(...), ...) (what `init` and the training loss run).

`ActionExpert` (`action_expert.py`, the Evo-1 cross-attention flow-matching head) is the one head.
Another head is a new file with a config dataclass (the fields of `ActionHeadConfig`, plus `build()`)
and its module, selected by setting `EvoDepthConfig.expert` to that config.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax


class ActionHeadConfig(Protocol):
    embed_dim: int  # E: width of the context tokens the head reads
    horizon: int  # H: actions per chunk
    per_action_dim: int  # D: padded action width
    state_dim: int
    num_time_positions: int  # the sampler's time indices run over [0, num_time_positions)
    use_context_mask: bool  # whether the head takes the context's key-padding mask
    dtype: Any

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
