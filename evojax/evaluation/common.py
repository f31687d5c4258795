"""Shared pieces of the evaluation clients: policy connection, videos, progress, result tables."""

from __future__ import annotations

import json
import os
from collections.abc import Callable

import numpy as np

from evojax.serving.policy import Policy, ServingOptions, add_pad_state_arg

RequestPolicy = Callable[[dict], np.ndarray]  # reference request dict -> (H, D) actions


def connect_policy(
    server: str | None = None, checkpoint: str | None = None, **options
) -> RequestPolicy:
    """A reference-protocol policy: websocket client of `server`,
    or `checkpoint` served in-process."""
    if (server is None) == (checkpoint is None):
        raise ValueError("give exactly one of server (ws://...) or checkpoint (in-process)")
    if server is not None:
        # lazy: websockets (absent on the GPU image); demo generation imports this module too
        from evojax.serving.client import ReferenceClient

        return ReferenceClient(server)
    from evojax.serving.client import InProcessReference  # lazy: websockets, as above

    return InProcessReference(
        Policy.from_checkpoint(checkpoint, ServingOptions.from_env(**options))
    )


def client_parser(doc: str | None):
    """argparse parser with the flags every benchmark client shares: --server | --checkpoint (one
    required), --video-dir, --out (results JSON), --no-progress, --no-pad-state-before-norm;
    clients add their own and parse with parse_client_args."""
    import argparse

    p = argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--server", help="ws://host:port of a reference-protocol server")
    g.add_argument("--checkpoint", help="evojax checkpoint served in-process")
    p.add_argument("--video-dir", default=None)
    p.add_argument("--out", default=None, help="write results JSON here")
    p.add_argument("--no-progress", action="store_true")
    add_pad_state_arg(p)  # the in-process server's (--checkpoint); a --server has its own
    return p


def parse_client_args(p, argv=None):
    """`p.parse_args(argv)` for a client_parser, refusing --no-pad-state-before-norm with --server
    (the running server's setting decides there)."""
    a = p.parse_args(argv)
    if a.server and not a.pad_state_before_norm:
        p.error(
            "--no-pad-state-before-norm applies to the in-process server (--checkpoint); the "
            "server at --server has its own setting (python -m evojax.serving CKPT "
            "--no-pad-state-before-norm)"
        )
    return a


def client_policy(a) -> RequestPolicy:
    """connect_policy for parse_client_args's result: the --server, or the --checkpoint served in
    this process with its --no-pad-state-before-norm."""
    if a.server:
        return connect_policy(a.server)
    return connect_policy(checkpoint=a.checkpoint, pad_state_before_norm=a.pad_state_before_norm)


def progress(iterable, desc: str, enabled: bool = True, **kw):
    if not enabled:
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:
        return iterable
    return tqdm(iterable, desc=desc, **kw)


def save_video(frames, path: str, fps: int = 30) -> str | None:
    """RGB uint8 frames -> mp4 (cv2); None when there are no frames."""
    if not frames:
        return None
    import cv2

    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        vw.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
    vw.release()
    return path


def write_json(path: str | None, obj) -> None:
    if path:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        with open(path, "w") as f:
            json.dump(obj, f, indent=1)
