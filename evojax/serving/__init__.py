"""Policy serving: `python -m evojax.serving CHECKPOINT_DIR` (see docs/serving.md)."""

from evojax.serving.client import InProcessReference, PolicyClient, ReferenceClient, ServerError
from evojax.serving.policy import Observation, Policy, RequestError, ServingOptions
from evojax.serving.server import PolicyServer

__all__ = ["InProcessReference", "Observation", "Policy", "PolicyClient", "PolicyServer", "ReferenceClient",
           "RequestError", "ServerError", "ServingOptions"]
