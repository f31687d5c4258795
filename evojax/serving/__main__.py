"""python -m evojax.serving CHECKPOINT_DIR [--port 9000] [--protocol reference|msgpack] [...]

Loads an evojax checkpoint, compiles the sampler for every --batch-sizes bucket (warm-up on a dummy
request) and serves. Reference quirks are on by default (see docs/serving.md); switch them with
--no-pad-state-before-norm, --no-swap-rb, --return-normalized (or
EVO_DEPTH_RETURN_NORMALIZED_ACTIONS=1). Listens on 127.0.0.1 unless --host says otherwise
(--host 0.0.0.0: every interface); set a shared token (EVOJAX_SERVER_TOKEN, or --token) before
exposing it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os

from evojax.policy_bundle import add_policy_args, tokenizer_from_reference
from evojax.serving import protocols as P
from evojax.serving import server as S
from evojax.serving.policy import Policy, ServingOptions, add_pad_state_arg
from evojax.serving.server import PolicyServer


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m evojax.serving",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("checkpoint", help="evojax checkpoint directory (the evojax.checkpoint layout)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to bind (default 127.0.0.1: this machine only; 0.0.0.0: every interface)",
    )
    p.add_argument("--port", type=int, default=int(os.environ.get("EVO_DEPTH_SERVER_PORT", "9000")))
    p.add_argument("--protocol", choices=["reference", "msgpack"], default="reference")
    p.add_argument(
        "--batch-sizes", default="1", help="compiled batch buckets, e.g. 1,2,4,8 (default 1)"
    )
    p.add_argument("--batch-wait-ms", type=float, default=2.0, help="how long to gather a batch")
    p.add_argument(
        "--image-size", type=int, default=448, help="host resize target (cv2 INTER_LINEAR)"
    )
    add_policy_args(p)
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the first seedless request (k-th: seed+k)"
    )
    p.add_argument("--fixed-seed", action="store_true", help="every seedless request uses --seed")
    add_pad_state_arg(p)
    rb = p.add_mutually_exclusive_group()
    rb.add_argument(
        "--swap-rb",
        dest="swap_rb",
        action="store_true",
        default=None,
        help="treat images as BGR and swap to RGB (default for --protocol reference)",
    )
    rb.add_argument(
        "--no-swap-rb",
        dest="swap_rb",
        action="store_false",
        help="images are RGB already (default for --protocol msgpack)",
    )
    p.add_argument(
        "--return-normalized",
        action="store_true",
        help="reply normalized actions (as EVO_DEPTH_RETURN_NORMALIZED_ACTIONS=1)",
    )
    p.add_argument(
        "--token",
        default=os.environ.get(P.TOKEN_ENV) or None,
        help=f"shared token every websocket handshake must carry (default ${P.TOKEN_ENV}; "
        "prefer the variable: a command line is visible to other users)",
    )
    p.add_argument(
        "--max-message-mb",
        type=float,
        default=None,
        help="largest accepted message in MB (default: reference "
        f"{S.DEFAULT_MAX_MESSAGE_MB['reference']}, "
        f"msgpack {S.DEFAULT_MAX_MESSAGE_MB['msgpack']}; the reference server's limit: 100)",
    )
    p.add_argument(
        "--max-observations",
        type=int,
        default=P.MAX_OBSERVATIONS,
        help="most observations in one msgpack request",
    )
    p.add_argument(
        "--max-request-mb",
        type=float,
        default=P.MAX_REQUEST_MB,
        help="most MB one request may decode to, its views resized to --image-size (default "
        f"{P.MAX_REQUEST_MB}: 32 observations of three 448² views are 57.8 MB; 0: no bound)",
    )
    p.add_argument(
        "--min-image-size",
        type=int,
        default=P.MIN_IMAGE_SIZE,
        help="smallest image side accepted, in pixels (each image is resized up to --image-size)",
    )
    p.add_argument(
        "--max-queue",
        type=int,
        default=S.DEFAULT_MAX_QUEUE,
        help="most observations queued or running across clients; beyond it requests get a "
        "'busy' error reply (0: no bound)",
    )
    p.add_argument(
        "--max-connections",
        type=int,
        default=S.DEFAULT_MAX_CONNECTIONS,
        help="most open websocket connections; beyond it a new one is closed with code 1013 "
        "(/healthz is answered regardless; 0: no bound)",
    )
    p.add_argument(
        "--idle-timeout-s",
        type=float,
        default=S.DEFAULT_IDLE_TIMEOUT_S,
        help="close a connection that sends nothing for this many seconds (0: never)",
    )
    p.add_argument(
        "--ping-interval",
        type=float,
        default=20.0,
        help="seconds between keep-alive pings (0: none)",
    )
    p.add_argument(
        "--ping-timeout",
        type=float,
        default=60.0,
        help="a peer that does not answer a ping within this many seconds is dropped (0: never)",
    )
    p.add_argument(
        "--compression",
        choices=["none", "deflate"],
        default="none",
        help="offer permessage-deflate (default none: inflating runs on the event loop and "
        "stalls the server for large messages; clients that offer it connect either way)",
    )
    p.add_argument(
        "--decode-workers",
        type=int,
        default=2,
        help="decoder processes (0: threads of the server process)",
    )
    p.add_argument(
        "--strict-prompts",
        action="store_true",
        help="reject empty instructions (default: serve them as the reference does)",
    )
    p.add_argument(
        "--tokenizer", default=None, help="local InternVL3-1B checkout (default: built offline)"
    )
    p.add_argument("--log-level", default="INFO")
    return p


def options_from_args(args):
    swap = args.swap_rb if args.swap_rb is not None else args.protocol == "reference"
    kw = dict(
        image_size=args.image_size,
        seq_len=args.seq_len,
        pad_state_before_norm=args.pad_state_before_norm,
        swap_rb=swap,
        batch_sizes=tuple(int(x) for x in args.batch_sizes.split(",") if x.strip()),
        seed=args.seed,
        fixed_seed=args.fixed_seed,
        embodiment=args.embodiment,
        attention=args.attention,
        strict_prompts=args.strict_prompts,
    )
    if args.return_normalized:
        kw["denormalize"] = False
    return ServingOptions.from_env(**kw)


def server_kwargs(args) -> dict:
    """The PolicyServer keywords of the exposure and limit flags."""
    mb = args.max_message_mb
    return dict(
        token=args.token,
        max_message=None if mb is None else int(mb * S.MB),
        max_observations=args.max_observations,
        max_request_mb=args.max_request_mb,
        min_image_size=args.min_image_size,
        max_queue=args.max_queue,
        max_connections=args.max_connections,
        idle_timeout_s=args.idle_timeout_s or None,
        decode_workers=args.decode_workers,
        ping_interval=args.ping_interval or None,
        ping_timeout=args.ping_timeout or None,
        compression=None if args.compression == "none" else args.compression,
    )


def main(argv=None):
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    log = logging.getLogger("evojax.serving")
    opts = options_from_args(args)
    tok = tokenizer_from_reference(args.tokenizer) if args.tokenizer else None
    log.info("loading %s", args.checkpoint)
    policy = Policy.from_checkpoint(args.checkpoint, opts, tokenizer=tok)
    log.info(
        "compiled buckets %s in %.1f s; H=%d D=%d embodiment=%s quirks: "
        "pad_state_before_norm=%s swap_rb=%s denormalize=%s",
        policy.batch_sizes,
        policy.compile_s,
        policy.horizon,
        policy.action_dim,
        policy.embodiment,
        opts.pad_state_before_norm,
        opts.swap_rb,
        opts.denormalize,
    )
    server = PolicyServer(
        policy,
        args.protocol,
        args.host,
        args.port,
        batch_wait_ms=args.batch_wait_ms,
        **server_kwargs(args),
    )
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(server.serve_forever())


if __name__ == "__main__":
    main()
