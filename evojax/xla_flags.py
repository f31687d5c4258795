"""XLA flags that must be set before jax is imported (this module does not import jax)."""

from __future__ import annotations

import os
from importlib import metadata


def flag_name(flag: str) -> str:
    """'--xla_foo=1' -> '--xla_foo'."""
    return flag.split("=", 1)[0]


def without_flags(flags: str, names) -> str:
    """The XLA_FLAGS string `flags` less every flag named in `names` (names as `flag_name`)."""
    names = set(names)
    return " ".join(f for f in flags.split() if flag_name(f) not in names)


def add_xla_flags(*flags: str) -> None:
    """Appends each flag to $XLA_FLAGS unless a flag of that name is set already (a value given
    in the environment wins)."""
    current = os.environ.get("XLA_FLAGS", "")
    have = {flag_name(f) for f in current.split()}
    new = [f for f in flags if flag_name(f) not in have]
    os.environ["XLA_FLAGS"] = " ".join([current, *new]).strip()


def use_cpu_mjx_flags() -> None:
    """MJX on CPU needs `--xla_cpu_use_fusion_emitters=false` (80-1000x slower otherwise) with
    jaxlib 0.10; jaxlib 0.11 (the GPU image) rejects the flag as unknown,
    so it is added only for 0.10."""
    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return
    if version.startswith("0.10."):
        add_xla_flags("--xla_cpu_use_fusion_emitters=false")
