"""Flax linen modules of the Evo-Depth policy.

Importing the package imports the action-head modules, whose `register_action_head` fills
`evojax.models.action_head.ACTION_HEADS` (one line per head)."""

from evojax.models import action_expert  # noqa: F401 (registers the 'action_expert' head)
