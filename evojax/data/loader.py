"""A grain pipeline over `SampleSource`: per-epoch seeded shuffle, per-host shards, workers,
prefetch, checkpointable iterator state, numpy batches ready for
`jax.make_array_from_process_local_data`.

Order: epoch e uses permutation P_e = PCG64([seed, e]).permutation(num_samples) (identity without
shuffle); host h of n takes P_e[h], P_e[h + n], ... (N // n each, so hosts stay in step and their
shards are disjoint); then map(sample) -> drop None (skipped bad samples) -> batch -> tokenize, with
`num_workers` processes (each takes every num_workers-th element, `prefetch` batches ahead) and
`num_threads` reading threads per process; without workers, batches are built `prefetch` ahead on
one background thread, so the training loop's thread only takes them.

Batch (B = per-host batch_size): images uint8 (B, V, S, S, 3), image_mask bool (B, V), state float32
(B, 24), state_mask bool (B, 24), actions float32 (B, H, 24), action_mask bool (B, H, 24),
embodiment_id int32 (B,), index int32 (B,) (global sample indices), and either input_ids int32
(B, L) + attention_mask bool (B, L) (with a `prompt_builder`, tokenized in the workers) or prompt
str (B,) (tokenize later with `tokenize_batch`). The iterator's `get_state()` is a JSON-serializable
dict; `set_state` resumes exactly (same seed, shards, batch size and worker count).
"""

from __future__ import annotations

import functools
import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import grain
import jax
import numpy as np

from evojax.data.dataset_config import load_config
from evojax.data.normalize import load_norm_stats, save_norm_stats
from evojax.data.prompt import PromptBuilder
from evojax.data.samples import SampleSource
from evojax.data.stats import compute_norm_stats

log = logging.getLogger(__name__)


READ_AHEAD_PER_THREAD = 2  # samples read ahead per reading thread


class EpochShardIndices(grain.MapDataset):
    """Sample indices for host `shard_index` of `shard_count`,
    epoch after epoch (len: all epochs)."""

    def __init__(
        self,
        num_samples: int,
        *,
        seed: int = 0,
        shuffle: bool = True,
        shard_index: int = 0,
        shard_count: int = 1,
        num_epochs: int | None = None,
    ):
        super().__init__()
        if not 0 <= shard_index < shard_count:
            raise ValueError(f"shard_index {shard_index} not in [0, shard_count={shard_count})")
        if num_samples < shard_count:
            raise ValueError(f"{num_samples} samples cannot fill {shard_count} shards")
        self.num_samples, self.seed, self.shuffle = int(num_samples), int(seed), bool(shuffle)
        self.shard_index, self.shard_count, self.num_epochs = (
            int(shard_index),
            int(shard_count),
            num_epochs,
        )
        self.per_epoch = self.num_samples // self.shard_count

    def __len__(self) -> int:
        return sys.maxsize if self.num_epochs is None else self.per_epoch * int(self.num_epochs)

    @functools.lru_cache(maxsize=2)  # noqa: B019
    def permutation(self, epoch: int) -> np.ndarray:
        if not self.shuffle:
            return np.arange(self.num_samples)
        return np.random.Generator(np.random.PCG64([self.seed, epoch])).permutation(
            self.num_samples
        )

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        epoch, j = divmod(int(index), self.per_epoch)
        return int(self.permutation(epoch)[self.shard_index + j * self.shard_count])

    def __str__(self) -> str:
        return (
            f"EpochShardIndices(n={self.num_samples}, shard={self.shard_index}/{self.shard_count})"
        )


def collate(samples: Sequence[dict]) -> dict[str, np.ndarray]:
    """Stack per-sample dicts into a batch; prompts become a str array (B,)."""
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        out[k] = np.asarray(vals, dtype=str) if k == "prompt" else np.stack(vals)
    return out


def tokenize_batch(batch: dict, prompt_builder) -> dict:
    """Replace batch["prompt"] by input_ids (B, L) int32 and attention_mask (B, L) bool
    (PromptBuilder)."""
    batch = dict(batch)
    prompts = [str(p) for p in batch.pop("prompt")]
    batch.update(prompt_builder.encode(prompts, batch["image_mask"]))
    return batch


class _Sample(grain.transforms.Map):
    def __init__(self, source: SampleSource):
        self.source = source

    def map(self, index):
        return self.source[index]


class LoaderIterator:
    """Iterator of numpy batches with get_state()/set_state() (JSON-serializable dicts)."""

    def __init__(self, it):
        self._it = it

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        return next(self._it)

    def get_state(self) -> dict[str, Any]:
        return self._it.get_state()

    def set_state(self, state: dict[str, Any]) -> None:
        self._it.set_state(state)

    def close(self) -> None:
        close = getattr(self._it, "close", None)
        if close is not None:
            close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Loader:
    """Batches of `source` for one host.
    `iter(loader)` -> LoaderIterator (fresh, from the start)."""

    def __init__(
        self,
        source: SampleSource,
        batch_size: int,
        *,
        seed: int = 0,
        shuffle: bool = True,
        num_epochs: int | None = None,
        shard_index: int = 0,
        shard_count: int = 1,
        num_workers: int = 0,
        num_threads: int = 1,
        prefetch: int = 4,
        prompt_builder=None,
        batch_transform: Callable[[dict], dict] | None = None,
    ):
        if batch_size <= 0:
            raise ValueError(f"batch_size: expected a positive int, got {batch_size}")
        self.source, self.batch_size = source, int(batch_size)
        self.indices = EpochShardIndices(
            len(source),
            seed=seed,
            shuffle=shuffle,
            shard_index=shard_index,
            shard_count=shard_count,
            num_epochs=num_epochs,
        )
        ds = self.indices.map(_Sample(source))
        # Samples are read `num_threads` at a time into a buffer of READ_AHEAD_PER_THREAD samples
        # per thread. grain scans its whole read buffer on every sample taken, so a buffer of
        # several batches costs more on the consuming thread than the reads themselves.
        read_buffer = max(1, num_threads) * READ_AHEAD_PER_THREAD
        ds = ds.to_iter_dataset(
            grain.ReadOptions(num_threads=max(1, num_threads), prefetch_buffer_size=read_buffer)
        )
        ds = ds.batch(self.batch_size, drop_remainder=True, batch_fn=collate)
        if prompt_builder is not None:
            ds = ds.map(functools.partial(tokenize_batch, prompt_builder=prompt_builder))
        if batch_transform is not None:
            ds = ds.map(batch_transform)
        if num_workers == 0 and prefetch > 0:
            # batches (collate, tokenize) built on a background thread, `prefetch` of them ahead,
            # so the training loop's thread only takes them
            ds = grain.experimental.ThreadPrefetchIterDataset(ds, prefetch_buffer_size=prefetch)
        if num_workers > 0:
            ds = ds.mp_prefetch(
                grain.MultiprocessingOptions(
                    num_workers=num_workers, per_worker_buffer_size=max(1, prefetch)
                )
            )
        self.dataset = ds

    @property
    def bad_episodes(self) -> list[tuple[str, int, str]]:
        """(dataset path, episode index, error) of episodes skipped at indexing
        (skip_bad_episodes)."""
        return self.source.bad_episodes

    def __iter__(self) -> LoaderIterator:
        return LoaderIterator(iter(self.dataset))


def host_shard() -> tuple[int, int]:
    """(jax.process_index(), jax.process_count()) for the Loader's shard_index/shard_count."""
    return jax.process_index(), jax.process_count()


class TrainingLoader:
    """The trainer's data source: an endless iterator of model-ready batches with
    get_state/set_state.

    `batch(i)` = the i-th batch of the single-process order (for shape/cost probing; with workers
    the iterated order interleaves workers). `norm_stats` and `bad_episodes` are exposed for
    checkpoints/logs; `holdout` is the SampleSource of the held-out episodes (None without any) and
    `holdout_batch(ks)` the model-ready batch of its windows ks.
    """

    def __init__(
        self,
        loader: Loader,
        norm_stats: dict,
        prompt_builder,
        holdout: SampleSource | None = None,
    ):
        self.loader, self.norm_stats, self.prompt_builder = loader, norm_stats, prompt_builder
        self.holdout = holdout
        self._it: LoaderIterator | None = None

    @property
    def iterator(self) -> LoaderIterator:
        if self._it is None:
            self._it = iter(self.loader)
        return self._it

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        return next(self.iterator)

    def get_state(self) -> dict:
        return self.iterator.get_state()

    def set_state(self, state: dict) -> None:
        self.iterator.set_state(state)

    def batch(self, i: int) -> dict:
        b, idx, src = self.loader.batch_size, self.loader.indices, self.loader.source
        samples, j = [], i * b
        while len(samples) < b:
            s = src[idx[j]]
            j += 1
            if s is not None:
                samples.append(s)
        return tokenize_batch(collate(samples), self.prompt_builder)

    def holdout_batch(self, ks: Sequence[int]) -> tuple[dict, np.ndarray]:
        """(batch, ok (len(ks),) bool): windows ks of the held-out source, batched and tokenized as
        training batches are. A window whose frames fail to read (skip_bad_episodes) repeats
        another row and has ok False."""
        samples = [self.holdout[int(k)] for k in ks]
        ok = np.asarray([s is not None for s in samples], bool)
        if not ok.any():
            raise ValueError(f"no held-out window of {list(ks)} could be read")
        fill = samples[int(np.argmax(ok))]
        batch = collate([s if s is not None else fill for s in samples])
        return tokenize_batch(batch, self.prompt_builder), ok

    @property
    def bad_episodes(self):
        return self.loader.bad_episodes

    def close(self) -> None:
        if self._it is not None:
            self._it.close()


def make_training_loader(config, model_cfg) -> TrainingLoader:
    """Build the LeRobot loader from the training config (configs/common.py) and the model config.

    Reads config.data.{config_path, num_views, seq_len, num_workers} and optionally
    config.data.{norm_stats_path, num_threads, prefetch, skip_bad_episodes, image_size, shuffle,
    cache_frames, allow_missing_cameras, strict_prompts, holdout_episodes};
    config.batch_size is global (split over jax processes), config.seed seeds the shuffle. Without
    norm_stats_path the stats are computed from parquet and written to <workdir>/norm_stats.json
    (over every episode, held-out ones included). With holdout_episodes = N the last N episodes of
    each dataset are left out of the training samples and form `TrainingLoader.holdout`.
    """
    d = config.data
    get = lambda k, default: d.get(k, default) if hasattr(d, "get") else getattr(d, k, default)
    cfg = load_config(d.config_path)
    if cfg.max_views != d.num_views:
        raise ValueError(
            f"data.num_views {d.num_views} != the dataset config's max_views {cfg.max_views}"
        )
    allow_missing = bool(get("allow_missing_cameras", False))
    stats_path = get("norm_stats_path", "")
    if stats_path:
        stats = load_norm_stats(stats_path)
    else:
        stats = compute_norm_stats(
            cfg, progress=jax.process_index() == 0, allow_missing_cameras=allow_missing
        )
        workdir = getattr(config, "workdir", "") or ""
        if workdir and jax.process_index() == 0:
            save_norm_stats(os.path.join(workdir, "norm_stats.json"), stats)
    vis = model_cfg.backbone.vision
    holdout_episodes = int(get("holdout_episodes", 0))
    source_args = dict(
        horizon=model_cfg.expert.horizon,
        image_size=get("image_size", vis.image_size),
        skip_bad_episodes=bool(get("skip_bad_episodes", False)),
        cache_frames=bool(get("cache_frames", False)),
        allow_missing_cameras=allow_missing,
        strict_prompts=bool(get("strict_prompts", False)),
        holdout_episodes=holdout_episodes,
    )
    source = SampleSource(cfg, stats, split="train", **source_args)
    holdout = SampleSource(cfg, stats, split="holdout", **source_args) if holdout_episodes else None
    if source.bad_episodes:
        log.warning(
            "skip_bad_episodes: left out %d bad episodes: %s",
            len(source.bad_episodes),
            "; ".join(err for _, _, err in source.bad_episodes[:5]),
        )
    log.info("lerobot data: %d samples from %d episodes", len(source), len(source.episodes))
    if holdout is not None:
        log.info("held out: %d samples from %d episodes", len(holdout), len(holdout.episodes))
    shard_index, shard_count = host_shard()
    if config.batch_size % shard_count:
        raise ValueError(
            f"batch_size {config.batch_size} is not divisible by {shard_count} processes"
        )
    builder = PromptBuilder.for_model(model_cfg, d.seq_len, num_views=cfg.max_views)
    loader = Loader(
        source,
        config.batch_size // shard_count,
        seed=config.seed,
        shuffle=bool(get("shuffle", True)),
        shard_index=shard_index,
        shard_count=shard_count,
        num_workers=int(get("num_workers", 0)),
        num_threads=int(get("num_threads", 1)),
        prefetch=int(get("prefetch", 4)),
        prompt_builder=builder,
    )
    return TrainingLoader(loader, stats, builder, holdout)
