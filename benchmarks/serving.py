"""Serving benchmark: request latency through the reference (JSON) and msgpack protocols.

Starts both servers in-process (loopback) on one compiled Policy and measures, as medians of
--iters:
  device      Policy.infer alone (prompt encode + normalization + jitted sampler), batch 1
  json_encode client side of a reference request: 3 x 448² images .tolist() + json.dumps (as its
              clients)
  json_decode server side: json.loads + np.array + cv2 resize/swap (the reference's
              preparation)
  reference   full round trip (encode, send, decode, infer, reply), without and with
              permessage-deflate (deflate is what the reference's clients negotiate by default)
  msgpack     full round trip with 3 uint8 views (448²), batch 1 and --batch; server timing split
Weights are random (`--checkpoint` uses a real evojax checkpoint instead).

  python benchmarks/serving.py --preset tiny --iters 5               # CPU
  python benchmarks/serving.py --preset full --dtype bfloat16        # GPU

One process: a policy server is one process on one host's devices (a fleet runs one per host, each
measured alone), so a launch that forms a process group (benchmarks/process_group.py) is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import process_group


def _median(fn, iters, warmup=1):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def build_policy(args):
    import jax.numpy as jnp

    from evojax.serving.policy import Policy, ServingOptions
    from evojax.testing.random_weights import (
        example_norm_stats,
        serving_tiny_config,
        write_random_checkpoint,
    )

    opts = ServingOptions(seq_len=args.seq_len, batch_sizes=tuple(sorted({1, args.batch})))
    if args.checkpoint:
        return Policy.from_checkpoint(args.checkpoint, opts), args.checkpoint
    if args.preset == "tiny":
        cfg = serving_tiny_config()
    else:
        from evojax.models.evo_depth import EvoDepthConfig

        dt = jnp.dtype(args.dtype)
        cfg = EvoDepthConfig.full(dtype=dt, param_dtype=dt)
    path = write_random_checkpoint(
        os.path.join(tempfile.mkdtemp(), "ckpt"), cfg, norm_stats=example_norm_stats()
    )
    return Policy.from_checkpoint(path, opts), path


def main():
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=["tiny", "full"], default="tiny")
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--seq-len", type=int, default=None, help="default 1024 (full) / 64 (tiny)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--json", default=None, help="also write the results here")
    process_group.add_distributed_arg(p)
    args = p.parse_args()
    process_group.refuse_group(args, "serving.py", "a policy server is one process on one host")
    args.seq_len = args.seq_len or (1024 if args.preset == "full" or args.checkpoint else 64)

    import jax

    from evojax.serving import protocols as P
    from evojax.serving.client import PolicyClient, ReferenceClient
    from evojax.serving.server import PolicyServer

    t0 = time.perf_counter()
    policy, _ = build_policy(args)
    load_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 256, (448, 448, 3), dtype=np.uint8) for _ in range(3)]
    state = rng.uniform(-1, 1, 8).tolist()
    ref_req = {
        "image": [v.tolist() for v in views],
        "state": state,
        "prompt": "push the puck to the goal",
        "image_mask": [1, 0, 0],
        "action_mask": [1] * 4 + [0] * (policy.action_dim - 4),
    }
    import jax.numpy as jnp

    args.dtype = jnp.dtype(policy.cfg.expert.dtype).name
    res = {
        "preset": args.checkpoint or args.preset,
        "dtype": args.dtype,
        "device": jax.devices()[0].device_kind,
        "backend": jax.default_backend(),
        "H": policy.horizon,
        "D": policy.action_dim,
        "seq_len": args.seq_len,
        "load_and_compile_s": load_s,
        "compile_s": policy.compile_s,
    }

    obs = P.reference_observation(ref_req, policy)
    res["device_ms"] = _median(lambda: policy.infer([obs]), args.iters)
    res[f"device_b{args.batch}_ms"] = _median(lambda: policy.infer([obs] * args.batch), args.iters)
    res["json_encode_ms"] = _median(
        lambda: json.dumps({**ref_req, "image": [v.tolist() for v in views]}), args.iters
    )
    text = json.dumps(ref_req)
    res["json_request_mb"] = len(text) / 1e6
    res["json_decode_ms"] = _median(
        lambda: P.reference_observation(P.decode_reference(text), policy), args.iters
    )

    ref = PolicyServer(
        policy, "reference", "127.0.0.1", 0, compression="deflate"
    ).start()  # both columns
    mp = PolicyServer(policy.with_options(swap_rb=False), "msgpack", "127.0.0.1", 0).start()
    try:
        for comp in (None, "deflate"):
            with ReferenceClient(ref.url, compression=comp) as c:

                def call():
                    body = json.dumps({**ref_req, "image": [v.tolist() for v in views]})
                    reply = np.asarray(json.loads(c.send_raw(body)))
                    assert reply.shape == (policy.horizon, policy.action_dim)

                res[f"reference_{comp or 'plain'}_ms"] = _median(call, args.iters)
        mobs = {
            "images": np.stack(views),
            "prompt": "push the puck to the goal",
            "state": np.asarray(state),
            "image_mask": np.array([1, 0, 0], bool),
        }
        with PolicyClient(mp.url) as c:
            res["msgpack_ms"] = _median(lambda: c.infer(mobs), args.iters)
            res["msgpack_server_timing_ms"] = {
                k: round(v, 3) for k, v in c.last_timing.items() if isinstance(v, (int, float))
            }
            res[f"msgpack_b{args.batch}_ms"] = _median(
                lambda: c.infer([mobs] * args.batch), args.iters
            )
    finally:
        ref.stop()
        mp.stop()
    for k, v in res.items():
        print(f"{k:28s} {v:.2f}" if isinstance(v, float) else f"{k:28s} {v}")
    cols = [
        "device_ms",
        "json_encode_ms",
        "json_decode_ms",
        "reference_plain_ms",
        "reference_deflate_ms",
        "msgpack_ms",
        f"msgpack_b{args.batch}_ms",
    ]
    print("| device | preset | " + " | ".join(cols) + " |")
    print("|---|---|" + "---|" * len(cols))
    print(
        f"| {res['device']} | {res['preset']} {args.dtype} | "
        + " | ".join(f"{res[c]:.1f}" for c in cols)
        + " |"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
