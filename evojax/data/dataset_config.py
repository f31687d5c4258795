"""The reference's dataset YAML, accepted as is.

    max_action_dim: 24
    max_state_dim: 24
    max_views: 3
    normalization_type: bounds          # optional: bounds (default) | normal | bounds_q99
    data_groups:
      <embodiment>:
        <dataset name>:
          path: /path/to/lerobot/dataset
          view_map: {image_1: observation.images.front, image_2: observation.images.wrist}
          suite_config: {state_key: observation.state, action_key: action}   # optional

embodiment_id = index of the embodiment in the sorted group names. A missing view_map means
image_k -> observation.images.image_k for k = 1..3. Every camera a view_map names must be a video or
image feature of its dataset; without a view_map the default cameras the dataset has are used, and
at least one must exist (`check_cameras`, at load: else training would see only black views). The
reference instead skips absent cameras silently; `allow_missing_cameras` (SampleSource,
compute_norm_stats, training config data.allow_missing_cameras) does so too, with a warning.
Other per-dataset keys of the reference (process_suite, decoder_cache_size, ...) are accepted and
ignored, except use_delta_action: true, which is not implemented and raises.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

log = logging.getLogger(__name__)
NORMALIZATION_TYPES = ("bounds", "normal", "bounds_q99")
DEFAULT_VIEW_MAP = {f"image_{k}": f"observation.images.image_{k}" for k in (1, 2, 3)}


class ConfigError(ValueError):
    """A bad dataset config; the message names the YAML key."""


@dataclass(frozen=True)
class DatasetSpec:
    """One LeRobot dataset of an embodiment; `views` are camera feature keys in view order."""

    embodiment: str
    name: str
    path: Path
    views: tuple[str, ...]
    state_key: str = "observation.state"
    action_key: str = "action"
    default_views: bool = False  # no view_map in the YAML: `views` are DEFAULT_VIEW_MAP's cameras


@dataclass(frozen=True)
class DataConfig:
    max_action_dim: int
    max_state_dim: int
    max_views: int
    normalization_type: str
    datasets: tuple[DatasetSpec, ...]
    embodiments: tuple[str, ...]  # sorted; embodiment_id = position
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    def embodiment_id(self, embodiment: str) -> int:
        return self.embodiments.index(embodiment)


def _pos_int(d: dict, key: str, where: str) -> int:
    v = d.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
        raise ConfigError(f"{where}{key}: expected a positive int, got {v!r}")
    return v


def parse_config(raw: dict[str, Any], base_dir: str | Path | None = None) -> DataConfig:
    """A parsed YAML dict -> DataConfig. Relative dataset paths resolve against `base_dir`."""
    if not isinstance(raw, dict):
        raise ConfigError(f"config: expected a mapping, got {type(raw).__name__}")
    max_a, max_s, max_v = (
        _pos_int(raw, k, "") for k in ("max_action_dim", "max_state_dim", "max_views")
    )
    norm = raw.get("normalization_type", "bounds")
    if norm not in NORMALIZATION_TYPES:
        raise ConfigError(
            f"normalization_type: expected one of {NORMALIZATION_TYPES}, got {norm!r}"
        )
    groups = raw.get("data_groups")
    if not isinstance(groups, dict) or not groups:
        raise ConfigError(
            "data_groups: expected a non-empty mapping embodiment -> {dataset: {path, view_map}}"
        )
    specs = []
    for emb, dsets in groups.items():
        if not isinstance(dsets, dict) or not dsets:
            raise ConfigError(f"data_groups.{emb}: expected a non-empty mapping of datasets")
        for name, d in dsets.items():
            where = f"data_groups.{emb}.{name}."
            if not isinstance(d, dict) or not d.get("path"):
                raise ConfigError(f"{where}path: missing")
            if d.get("use_delta_action", False):
                raise ConfigError(f"{where}use_delta_action: true is not implemented")
            default_views = not d.get("view_map")
            view_map = DEFAULT_VIEW_MAP if default_views else d["view_map"]
            if not isinstance(view_map, dict) or not all(
                isinstance(v, str) for v in view_map.values()
            ):
                raise ConfigError(
                    f"{where}view_map: expected a mapping image_k -> camera feature key"
                )
            if len(view_map) > max_v:
                raise ConfigError(f"{where}view_map: {len(view_map)} views > max_views {max_v}")
            suite = d.get("suite_config") or {}
            path = Path(str(d["path"])).expanduser()
            if not path.is_absolute() and base_dir is not None:
                path = Path(base_dir) / path
            specs.append(
                DatasetSpec(
                    str(emb),
                    str(name),
                    path,
                    tuple(view_map.values()),
                    str(suite.get("state_key", "observation.state")),
                    str(suite.get("action_key", "action")),
                    default_views,
                )
            )
    return DataConfig(
        max_a, max_s, max_v, norm, tuple(specs), tuple(sorted(str(g) for g in groups)), raw
    )


def check_cameras(spec: DatasetSpec, cameras: list[str], allow_missing: bool = False) -> None:
    """Raises ConfigError when the view_map of `spec` names a camera not among `cameras` (the
    dataset's video and image feature keys), or, without a view_map, when none of the default
    cameras exists. `allow_missing`: logs a warning instead (absent cameras are skipped)."""
    if allow_missing:
        missing = [k for k in spec.views if k not in cameras]
        if missing and not (spec.default_views and set(spec.views) & set(cameras)):
            log.warning(
                "dataset %s (%s.%s): cameras %s absent (it has %s): their views are skipped",
                spec.path,
                spec.embodiment,
                spec.name,
                missing,
                sorted(cameras),
            )
        return
    where = f"data_groups.{spec.embodiment}.{spec.name}.view_map"
    has = f"dataset {spec.path} has cameras {sorted(cameras)}"
    if spec.default_views:
        if not set(spec.views) & set(cameras):
            raise ConfigError(
                f"{where}: missing, and none of the default cameras "
                f"{list(spec.views)} exists ({has}); name them in a view_map"
            )
        return
    missing = [k for k in spec.views if k not in cameras]
    if missing:
        raise ConfigError(
            f"{where}: {'camera' if len(missing) == 1 else 'cameras'} "
            f"{', '.join(map(repr, missing))} not in the dataset ({has})"
        )


def load_config(path: str | Path) -> DataConfig:
    """Read and parse the dataset YAML at `path`
    (relative dataset paths: relative to the YAML's folder)."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: invalid YAML ({err})") from None
    return parse_config(raw, path.parent)
