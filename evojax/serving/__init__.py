"""Policy serving: `python -m evojax.serving CHECKPOINT_DIR` (see docs/serving.md).

Names resolve on first use, so `evojax.serving.policy` imports without websockets."""

import importlib

_EXPORTS = {
    "InProcessReference": "client",
    "PolicyClient": "client",
    "ReferenceClient": "client",
    "ServerError": "client",
    "Observation": "policy",
    "Policy": "policy",
    "RequestError": "policy",
    "ServingOptions": "policy",
    "PolicyServer": "server",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'evojax.serving' has no attribute {name!r}")
    return getattr(importlib.import_module(f"evojax.serving.{_EXPORTS[name]}"), name)
