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


EXECUTE_STEPS_HELP = "actions executed per sampled chunk before the policy is queried again"
RETIRED_EXECUTE_STEPS_FLAGS = ("--actions-per-chunk", "--horizon")  # earlier names of the flag


class _Retired:
    """argparse action of a retired flag: an error naming the flag that replaced it."""

    def __init__(self, replacement: str):
        self.replacement = replacement

    def __call__(self, option_strings, dest, **kw):
        import argparse

        replacement = self.replacement

        class Refuse(argparse.Action):
            def __call__(self, parser, namespace, values, option_string=None):
                parser.error(f"{option_string} was renamed: use {replacement}")

        return Refuse(option_strings, dest, **kw)


def add_execute_steps_arg(parser, default: int | None, help: str = EXECUTE_STEPS_HELP) -> None:
    """`--execute-steps N` (dest execute_steps), the one name of "actions executed per chunk" in
    every CLI; the retired names are refused with a message naming it."""
    import argparse

    parser.add_argument("--execute-steps", type=int, default=default, help=help)
    for old in RETIRED_EXECUTE_STEPS_FLAGS:
        parser.add_argument(
            old,
            action=_Retired("--execute-steps"),
            dest=f"_retired_{old[2:]}",
            help=argparse.SUPPRESS,
        )
