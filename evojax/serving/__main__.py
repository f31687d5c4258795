"""python -m evojax.serving CHECKPOINT_DIR [--port 9000] [--protocol reference|msgpack] [...]

Loads an evojax checkpoint, compiles the sampler for every --batch-sizes bucket (warm-up on a dummy
request) and serves. Reference quirks are on by default (see docs/serving.md); switch them with
--no-pad-state-before-norm, --no-swap-rb, --return-normalized (or EVO_DEPTH_RETURN_NORMALIZED_ACTIONS=1).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os

from evojax.models.layers import ATTENTION_CHOICES


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m evojax.serving", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="evojax checkpoint directory (evojax.convert.checkpoint layout)")
    p.add_argument("--host", default="0.0.0.0")
    p.add_argument("--port", type=int, default=int(os.environ.get("EVO_DEPTH_SERVER_PORT", "9000")))
    p.add_argument("--protocol", choices=["reference", "msgpack"], default="reference")
    p.add_argument("--batch-sizes", default="1", help="compiled batch buckets, e.g. 1,2,4,8 (default 1)")
    p.add_argument("--batch-wait-ms", type=float, default=2.0, help="how long to gather a batch")
    p.add_argument("--image-size", type=int, default=448, help="host resize target (cv2 INTER_LINEAR)")
    p.add_argument("--seq-len", type=int, default=None,
                   help="prompt length in tokens (default: the checkpoint's training length, else 1024)")
    p.add_argument("--attention", choices=ATTENTION_CHOICES, default="auto",
                   help="auto: cuDNN's fused attention on GPUs for bf16/fp16 models (the action expert: XLA's), else XLA's")
    p.add_argument("--embodiment", default=None, help="norm_stats.json key (default: the only one)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first seedless request (k-th: seed+k)")
    p.add_argument("--fixed-seed", action="store_true", help="every seedless request uses --seed")
    p.add_argument("--no-pad-state-before-norm", dest="pad_state_before_norm", action="store_false",
                   help="normalize native state dims, then zero-pad (training convention) instead of the "
                        "reference's pad-then-normalize (pads become -1)")
    rb = p.add_mutually_exclusive_group()
    rb.add_argument("--swap-rb", dest="swap_rb", action="store_true", default=None,
                    help="treat images as BGR and swap to RGB (default for --protocol reference)")
    rb.add_argument("--no-swap-rb", dest="swap_rb", action="store_false",
                    help="images are RGB already (default for --protocol msgpack)")
    p.add_argument("--return-normalized", action="store_true",
                   help="reply normalized actions (as EVO_DEPTH_RETURN_NORMALIZED_ACTIONS=1)")
    p.add_argument("--tokenizer", default=None, help="local InternVL3-1B checkout (default: built offline)")
    p.add_argument("--log-level", default="INFO")
    return p


def options_from_args(args):
    from evojax.serving.policy import ServingOptions
    swap = args.swap_rb if args.swap_rb is not None else args.protocol == "reference"
    kw = dict(image_size=args.image_size, seq_len=args.seq_len, pad_state_before_norm=args.pad_state_before_norm,
              swap_rb=swap, batch_sizes=tuple(int(x) for x in args.batch_sizes.split(",") if x.strip()),
              seed=args.seed, fixed_seed=args.fixed_seed, embodiment=args.embodiment, attention=args.attention)
    if args.return_normalized:
        kw["denormalize"] = False
    return ServingOptions.from_env(**kw)


def main(argv=None):
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    log = logging.getLogger("evojax.serving")
    from evojax.serving.policy import Policy, _load_tokenizer
    from evojax.serving.server import PolicyServer
    opts = options_from_args(args)
    tok = _load_tokenizer(args.tokenizer) if args.tokenizer else None
    log.info("loading %s", args.checkpoint)
    policy = Policy.from_checkpoint(args.checkpoint, opts, tokenizer=tok)
    log.info("compiled buckets %s in %.1f s; H=%d D=%d embodiment=%s quirks: pad_state_before_norm=%s swap_rb=%s "
             "denormalize=%s", policy.batch_sizes, policy.compile_s, policy.horizon, policy.action_dim,
             policy.embodiment, opts.pad_state_before_norm, opts.swap_rb, opts.denormalize)
    server = PolicyServer(policy, args.protocol, args.host, args.port, batch_wait_ms=args.batch_wait_ms)
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
