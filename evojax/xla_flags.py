"""XLA flags that must be set before jax is imported (this module does not import jax)."""

from __future__ import annotations

import os
from importlib import metadata


def use_cpu_mjx_flags() -> None:
    """MJX on CPU needs `--xla_cpu_use_fusion_emitters=false` (80-1000x slower otherwise) with
    jaxlib 0.10; jaxlib 0.11 (the GPU image) rejects the flag as unknown,
    so it is added only for 0.10."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return
    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return
    if version.startswith("0.10."):
        os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=false").strip()
