"""Loader throughput: samples/s for 3-view 448x448 samples decoded from mp4 (LeRobot v3.0), N
workers.

    python benchmarks/data_loader.py [--workers 0 1 2] [--threads 1] [--batches 12] [--gop 2]
    python benchmarks/data_loader.py --decode-only [--procs 1 4 8 16]   # PyAV + numpy only
    python benchmarks/data_loader.py --training-config sim_scratch --dataset DIR/dataset.yaml \
        [--warmup 40] [--batches 30]                                  # train.py's own loader

Writes (once, cached under --data) a v3.0 dataset of --episodes episodes x --frames frames with
three 448x448 cameras (textured moving content, libx264 yuv420p, keyframe every --gop frames;
LeRobot's default is g=2), then times the full pipeline (parquet windows, seek + decode of 3 frames,
stacking, batching; no tokenization) for each worker count, after one warm-up batch.

As several processes (multi-host; `--distributed`, benchmarks/process_group.py): every process runs
the same command and reads its own shard of the dataset (as train.py's loader does: shard = process
index of the process count); process 0 builds the dataset first (a process that does not see it at
--data afterwards, on another host without a shared file system, builds its own copy: the content is
seeded); process 0 prints every process's samples/s and their sum and appends every process's rows
to `--out`. JAX runs on the CPU there: the group only exchanges the results. `--decode-only` times
one host's decoder and refuses a group.

`--training-config NAME --dataset YAML` times the loader train.py builds (`make_training_loader`:
configs/NAME.py's data section and batch size, tokenized batches) on an existing dataset, e.g. one
written by `python -m evojax.envs.generate`, after `--warmup` batches (which fill the frame cache of
`data.cache_frames`): the samples/s the training loop's thread can take at most.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import process_group
from isolated import append_jsonl

from evojax import distributed
from evojax.data.video import FrameDecoder, encode_video

CAMS = ("observation.images.front", "observation.images.wrist", "observation.images.side")


def make_frames(n: int, size: int, seed: int) -> np.ndarray:
    """Textured, moving uint8 frames (n, size, size, 3): gradients plus fixed noise, shifted each
    frame."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size].astype(np.float32)
    noise = rng.normal(0, 12, (size, size, 3)).astype(np.float32)
    out = np.empty((n, size, size, 3), np.uint8)
    for t in range(n):
        base = np.stack(
            [
                128 + 100 * np.sin((xx + 3 * t) / 37.0),
                128 + 100 * np.cos((yy - 2 * t) / 23.0),
                128 + 80 * np.sin((xx + yy + 5 * t) / 51.0),
            ],
            -1,
        )
        out[t] = np.clip(base + np.roll(noise, t, axis=1), 0, 255).astype(np.uint8)
    return out


def ensure_dataset(root: Path, episodes: int, frames: int, size: int, gop: int) -> Path:
    from evojax.data.write_lerobot import write_lerobot_v30

    tag = root / f"v30_e{episodes}_f{frames}_s{size}_g{gop}"
    if (tag / "meta" / "info.json").exists():
        return tag
    eps = []
    for e in range(episodes):
        eps.append(
            {
                "task": f"benchmark task {e % 3}",
                "observation.state": np.random.default_rng(e)
                .normal(size=(frames, 8))
                .astype(np.float32),
                "action": np.random.default_rng(100 + e)
                .normal(size=(frames, 7))
                .astype(np.float32),
                **{c: make_frames(frames, size, 10 * e + k) for k, c in enumerate(CAMS)},
            }
        )
    t = time.perf_counter()
    write_lerobot_v30(tag, eps, fps=10, episodes_per_file=2, gop=gop, crf=23)
    print(f"wrote {tag} in {time.perf_counter() - t:.1f}s")
    return tag


def _decode_worker(job):
    files, fps, frames, n, seed = job
    dec, rng = FrameDecoder(), np.random.default_rng(seed)
    t = time.perf_counter()
    for _ in range(n):
        k = int(rng.integers(0, frames))
        views = [dec.decode(f, k / fps) for f in files]  # 3 views at one timestamp
        np.stack(views)
    return time.perf_counter() - t


def decode_only(args) -> None:
    """Seek + decode + stack of 3-view samples in P processes (the loader's per-sample cost)."""
    import multiprocessing as mp

    root = Path(args.data) / f"decode_f{args.frames}_s{args.size}_g{args.gop}"
    files = [root / f"cam{k}.mp4" for k in range(3)]
    if not all(f.exists() for f in files):
        for k, f in enumerate(files):
            encode_video(f, make_frames(args.frames, args.size, k), 10, gop=args.gop, crf=23)
    per = 40
    ctx = mp.get_context("spawn")
    print(
        f"cpus: {os.cpu_count()}; {args.frames}-frame 3-camera {args.size}^2 mp4s, gop {args.gop}"
    )
    for p in args.procs:
        with ctx.Pool(p) as pool:
            pool.map(_decode_worker, [(files, 10, args.frames, 2, s) for s in range(p)])  # warm-up
            t = time.perf_counter()
            pool.map(_decode_worker, [(files, 10, args.frames, per, 100 + s) for s in range(p)])
            dt = time.perf_counter() - t
        print(f"processes={p}: {p * per / dt:7.1f} samples/s (3 views decoded per sample)")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="/tmp/evojax_bench_data")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--size", type=int, default=448)
    p.add_argument("--gop", type=int, default=2)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--batches", type=int, default=12)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--decode-only",
        action="store_true",
        help="PyAV + numpy only: seek/decode of 3-view samples",
    )
    p.add_argument("--procs", type=int, nargs="+", default=[1, 2])
    p.add_argument("--training-config", default=None, help="a configs/ name: time its loader")
    p.add_argument("--dataset", default=None, help="the dataset YAML of --training-config")
    p.add_argument("--warmup", type=int, default=40, help="batches before timing")
    p.add_argument("--out", default=None, help="append JSON lines here (one per worker count)")
    process_group.add_distributed_arg(p)
    args = p.parse_args(argv)
    if args.training_config:
        process_group.refuse_group(args, "--training-config", "it times one host's loader")
        return time_training_loader(args)
    if args.decode_only:
        process_group.refuse_group(args, "--decode-only", "it times this host's video decoder")
        return decode_only(args)
    grouped = process_group.forms_group(args)
    if grouped:
        os.environ["JAX_PLATFORMS"] = "cpu"  # no device is used: the group exchanges results only
        process_group.join(args)
    _time_loader(args, grouped)


def time_training_loader(args) -> None:
    """Batches/s of train.py's loader for configs/<--training-config>.py on --dataset."""
    import importlib
    import sys

    from evojax.data.loader import make_training_loader
    from evojax.training.model_config import build_model_config

    if not args.dataset:
        raise SystemExit("--training-config needs --dataset (a dataset YAML)")
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    c = importlib.import_module(f"configs.{args.training_config}").get_config()
    c.data.config_path, c.workdir = args.dataset, ""
    loader = make_training_loader(c, build_model_config(c.model))
    try:
        for _ in range(args.warmup):
            next(loader)
        t = time.perf_counter()
        for _ in range(args.batches):
            next(loader)
        dt = time.perf_counter() - t
    finally:
        loader.close()
    row = dict(
        config=args.training_config,
        batch=c.batch_size,
        workers=c.data.num_workers,
        threads=c.data.num_threads,
        samples_per_s=args.batches * c.batch_size / dt,
        ms_per_batch=dt / args.batches * 1e3,
    )
    append_jsonl(args.out, row)
    print(
        f"{args.training_config}: {row['samples_per_s']:.0f} samples/s "
        f"({row['ms_per_batch']:.1f} ms per batch of {c.batch_size}, "
        f"{row['workers']} workers, {row['threads']} threads)"
    )


def _time_loader(args, grouped: bool) -> None:
    from evojax.data.dataset_config import parse_config
    from evojax.data.loader import Loader
    from evojax.data.samples import SampleSource
    from evojax.data.stats import compute_norm_stats

    index, count = 0, 1
    if grouped:  # process 0 writes the dataset, the others then find it or write their own
        import jax

        index, count = jax.process_index(), jax.process_count()
        if index == 0:
            ensure_dataset(Path(args.data), args.episodes, args.frames, args.size, args.gop)
        distributed.sync("benchmark_dataset_written")
    say = print if index == 0 else (lambda *_, **__: None)
    root = ensure_dataset(Path(args.data), args.episodes, args.frames, args.size, args.gop)
    cfg = parse_config(
        {
            "max_action_dim": 24,
            "max_state_dim": 24,
            "max_views": 3,
            "data_groups": {
                "bench": {
                    "d": {
                        "path": str(root),
                        "view_map": {f"image_{k + 1}": c for k, c in enumerate(CAMS)},
                    }
                }
            },
        }
    )
    src = SampleSource(
        cfg, compute_norm_stats(cfg, progress=False), horizon=50, image_size=args.size
    )
    t = time.perf_counter()
    for k in range(0, len(src), max(1, len(src) // 20)):
        src[k]
    per = (time.perf_counter() - t) / len(range(0, len(src), max(1, len(src) // 20)))
    say(
        f"{len(src)} samples; one sample in the main process: {1e3 * per:.1f} ms "
        f"(3 x {args.size}^2 frames, gop {args.gop}); cpus: {os.cpu_count()}"
        + (f"; {count} processes, one shard each" if grouped else "")
    )

    def run_case(n: int) -> dict:
        loader = Loader(
            src,
            args.batch,
            seed=0,
            num_workers=n,
            num_threads=args.threads,
            prefetch=2,
            shard_index=index,
            shard_count=count,
        )
        with iter(loader) as it:
            next(it)  # warm-up (starts workers)
            t = time.perf_counter()
            for _ in range(args.batches):
                b = next(it)
            dt = time.perf_counter() - t
        return dict(
            workers=n,
            threads=args.threads,
            batch=args.batch,
            samples_per_s=args.batches * args.batch / dt,
            ms_per_batch=dt / args.batches * 1e3,
            images_mib=b["images"].nbytes / 2**20,
            samples=len(src),
        )

    if grouped:
        process_group.run_in_group(args, args.workers, run_case, say_rows, per_process=True)
        return
    for n in args.workers:
        row = run_case(n)
        append_jsonl(args.out, row)
        print(_line(row))


def _line(r: dict) -> str:
    return (
        f"workers={r['workers']} threads={r['threads']}: {r['samples_per_s']:7.1f} samples/s "
        f"({r['ms_per_batch']:.0f} ms per batch of {r['batch']}, images {r['images_mib']:.0f} MiB)"
    )


def say_rows(rows: list[dict]) -> None:
    """Process 0's line per worker count, then every process's samples/s and their sum."""
    count = len(process_group.by_process(rows))
    for n in dict.fromkeys(r["workers"] for r in rows):
        mine = [r for r in rows if r["workers"] == n]
        print(_line(mine[0]).replace(": ", f" (process 0 of {count}): ", 1))
        rates = [r["samples_per_s"] for r in mine]
        each = ", ".join(f"{x:.1f}" for x in rates)
        print(f"  every process: {each}; sum {sum(rates):.1f} samples/s")


if __name__ == "__main__":
    main()
