"""Per-embodiment norm stats from parquet columns only (video is never decoded).

    python -m evojax.data.stats CONFIG.yaml [--out norm_stats.json]

For each embodiment of the config, the state and action columns of all its datasets' episodes are
pooled: element-wise min/max (as the reference: min/max over its datasets), mean/std (population),
q01/q99 (exact, linear interpolation) and count, written as norm_stats.json (the reference's
min/max, plus the extras).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from evojax.data.dataset_config import DataConfig, check_cameras, load_config
from evojax.data.lerobot import DataError, LeRobotDataset
from evojax.data.normalize import ACTION, STATE, save_norm_stats


def summarize(x: np.ndarray) -> dict[str, np.ndarray]:
    """(N, D) -> {min, max, mean, std, q01, q99: (D,) float64, count: (1,)}."""
    x = np.asarray(x, np.float64)
    return {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "q01": np.quantile(x, 0.01, axis=0),
        "q99": np.quantile(x, 0.99, axis=0),
        "count": np.asarray([x.shape[0]]),
    }


def compute_norm_stats(
    cfg: DataConfig, progress: bool = True, allow_missing_cameras: bool = False
) -> dict:
    """{embodiment: {"observation.state": stats, "action": stats}} from the config's datasets (their
    view_maps are checked first: `check_cameras`)."""
    opened = [(spec, LeRobotDataset(spec.path)) for spec in cfg.datasets]
    for spec, ds in opened:  # a view_map camera its dataset lacks fails before the long pass
        ds.require_features(spec.state_key, spec.action_key)
        check_cameras(spec, ds.video_keys + ds.image_keys, allow_missing_cameras)
    total = sum(len(ds.episodes) for _, ds in opened)
    pooled: dict[str, dict[str, list]] = {e: {STATE: [], ACTION: []} for e in cfg.embodiments}
    dims: dict[tuple[str, str], tuple[int, str]] = {}
    with tqdm(total=total, desc="norm stats (parquet)", unit="ep", disable=not progress) as bar:
        for spec, ds in opened:
            for ep in ds.episodes:
                cols = ds.read_episode_columns(ep, [spec.state_key, spec.action_key])
                for feat, key, limit in (
                    (STATE, spec.state_key, cfg.max_state_dim),
                    (ACTION, spec.action_key, cfg.max_action_dim),
                ):
                    x = cols[key].reshape(ep.length, -1)
                    if x.shape[1] > limit:
                        raise DataError(
                            ep.data_file, ep.index, key, f"{x.shape[1]} dims > maximum {limit}"
                        )
                    if not np.all(np.isfinite(x)):
                        raise DataError(ep.data_file, ep.index, key, "non-finite values")
                    ds.check_recorded_bounds(ep, key, x)
                    d0 = dims.setdefault((spec.embodiment, feat), (x.shape[1], spec.name))
                    if d0[0] != x.shape[1]:
                        raise DataError(
                            ep.data_file,
                            ep.index,
                            key,
                            f"{x.shape[1]} dims, but dataset {d0[1]} "
                            f"of embodiment {spec.embodiment} has {d0[0]}",
                        )
                    pooled[spec.embodiment][feat].append(x)
                bar.update(1)
    out = {}
    for emb, feats in pooled.items():
        if not feats[STATE]:
            raise ValueError(f"embodiment {emb}: no episodes")
        out[emb] = {feat: summarize(np.concatenate(xs)) for feat, xs in feats.items()}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m evojax.data.stats", description=__doc__.splitlines()[0]
    )
    p.add_argument("config", help="the reference dataset YAML")
    p.add_argument(
        "--out", default=None, help="output path (default: norm_stats.json beside the config)"
    )
    p.add_argument(
        "--allow-missing-cameras",
        action="store_true",
        help="skip view_map cameras a dataset lacks (with a warning) instead of failing",
    )
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    stats = compute_norm_stats(cfg, allow_missing_cameras=args.allow_missing_cameras)
    out = Path(args.out) if args.out else Path(args.config).parent / "norm_stats.json"
    save_norm_stats(out, stats)
    counts = ", ".join(f"{e}: {int(s[STATE]['count'][0])} frames" for e, s in stats.items())
    print(f"wrote {out} ({counts})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
