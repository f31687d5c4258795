"""Command-line conventions shared by every entry point (eval.py, the benchmark clients, demo
generation, the trainer's `eval_tasks`)."""

from __future__ import annotations

from collections.abc import Iterable


def name_list(values: str | Iterable[str] | None) -> list[str]:
    """Names given space-separated, comma-separated or both -> the list, in order.

    `--tasks a b`, `--tasks a,b` and `--tasks "a, b"` all give ['a', 'b']; None gives []."""
    if values is None:
        return []
    if isinstance(values, str):
        values = [values]
    return [n for v in values for n in v.replace(",", " ").split()]
