"""Model settings: the fields of the model's config dataclasses that a training config sets by name.

A config dataclass marks such a field with `setting(default, doc, ...)` in place of its plain
default. The training config's `model` section (`evojax.training.model_config`) is derived from
the marked fields of the `EvoDepthConfig` tree, and `apply_settings` writes the section's values
back into them, so a new setting is one marked field. `config.model.KEY` (KEY = the field's name)
sets every marked field of that name in the tree: `scan_layers` sets both towers', `remat` the
four towers' (each through its `convert`, which turns the per-tower spec into that tower's policy).

A setting's parts: `doc` (what it means), `expected` (a `Check`: which section values are valid),
`section` (the section's default where it is not the field's default, e.g. a dtype's name),
`convert` (section value -> the field's value; default: as given) and `keep` (a section value that
leaves the preset's value, e.g. image_size 0).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

SETTING = "evojax.setting"  # the dataclass field metadata key
_UNSET = object()


@dataclasses.dataclass(frozen=True)
class Check:
    """Which section values are valid: `ok(value)`; `expected` completes "expected ..." in error
    messages (a callable where the choices are known only when checking: a registry's names)."""

    ok: Callable[[Any], bool]
    expected: str | Callable[[], str]

    def phrase(self) -> str:
        return self.expected if isinstance(self.expected, str) else self.expected()


def is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def one_of(choices: Iterable | Callable[[], Iterable]) -> Check:
    """Values in `choices` (a callable: read at every check)."""
    get = choices if callable(choices) else (lambda c=tuple(choices): c)
    return Check(lambda v: v in tuple(get()), lambda: f"one of {tuple(get())}")


POSITIVE_INT = Check(lambda v: is_int(v) and v >= 1, "a positive int")
PROBABILITY = Check(lambda v: is_real(v) and 0.0 <= v < 1.0, "a probability in [0, 1)")
POSITIVE_REAL = Check(lambda v: is_real(v) and v > 0, "a positive number")
BOOL = Check(lambda v: isinstance(v, bool), "True or False")
NUMBER = Check(is_real, "a finite number")
STRING = Check(lambda v: isinstance(v, str), "a string")


def _check_for(value: Any) -> Check:
    if isinstance(value, bool):
        return BOOL
    if is_int(value):
        return Check(is_int, "an int")
    if isinstance(value, float):
        return NUMBER
    if isinstance(value, str):
        return STRING
    raise TypeError(f"a setting of {type(value).__name__} needs an explicit `expected` check")


@dataclasses.dataclass(frozen=True)
class Setting:
    doc: str
    expected: Check
    section_default: Any
    convert: Callable[[Any], Any] | None = None
    keep: Any = _UNSET

    def field_value(self, value: Any, current: Any) -> Any:
        """The field's value for the section's `value` (`current`: the preset's)."""
        if self.keep is not _UNSET and value == self.keep:
            return current
        return self.convert(value) if self.convert else value


def setting(
    default: Any,
    doc: str,
    *,
    expected: Check | None = None,
    section: Any = _UNSET,
    convert: Callable[[Any], Any] | None = None,
    keep: Any = _UNSET,
) -> Any:
    """A dataclass field with `default` that the training config sets as `config.model.<name>`."""
    section_default = default if section is _UNSET else section
    meta = Setting(doc, expected or _check_for(section_default), section_default, convert, keep)
    return dataclasses.field(default=default, metadata={SETTING: meta})


def _walk(cls: type, out: dict[str, tuple[Setting, str]], where: str) -> None:
    for f in dataclasses.fields(cls):
        s = f.metadata.get(SETTING)
        path = f"{where}.{f.name}"
        if s is not None:
            if f.name in out:
                first, first_path = out[f.name]
                if (first.section_default, first.expected.phrase()) != (
                    s.section_default,
                    s.expected.phrase(),
                ):
                    raise TypeError(
                        f"setting {f.name!r}: {path} and {first_path} disagree on its default or "
                        "valid values; a key shared by several fields must be declared alike"
                    )
            else:
                out[f.name] = (s, path)
        elif dataclasses.is_dataclass(f.default):
            _walk(type(f.default), out, path)


def declared_settings(classes: Iterable[type]) -> dict[str, Setting]:
    """Every setting the dataclasses `classes` declare, in their fields or in the dataclasses their
    fields default to (recursively), by key; one key declared by several fields must agree."""
    out: dict[str, tuple[Setting, str]] = {}
    for cls in classes:
        _walk(cls, out, cls.__name__)
    return {k: s for k, (s, _) in out.items()}


def apply_settings(cfg: Any, values: Mapping[str, Any]) -> Any:
    """`cfg` (a config dataclass tree) with each marked field set from `values[its name]`; fields
    whose key `values` lacks keep theirs."""
    changes = {}
    for f in dataclasses.fields(cfg):
        current = getattr(cfg, f.name)
        s = f.metadata.get(SETTING)
        if s is not None:
            if f.name in values:
                changes[f.name] = s.field_value(values[f.name], current)
        elif dataclasses.is_dataclass(current) and not isinstance(current, type):
            changes[f.name] = apply_settings(current, values)
    return dataclasses.replace(cfg, **changes)
