"""CLI: PyTorch checkpoints <-> evojax checkpoint directories.

  python -m evojax.convert SRC [SRC ...] DST [--format F ...] [--config model_config.json]
                           [--allow-missing PATTERN ...] [--dtype bfloat16] [--drop-unused]
                           [--trust-pickle] [--allow-non-finite]
  python -m evojax.convert --to reference|lerobot|internvl|internvl_hf|da3
                           [--container pt|safetensors] EVOJAX_DIR DST [--dtype D] [--trust-pickle]
                           [--allow-non-finite]

Import: SRC = an InternVL3-1B dir (either naming), a DA3-BASE dir, an Evo-Depth / Evo-1 DeepSpeed
step dir (mp_rank_00_model_states.pt + config.json + norm_stats.json), a lerobot Evo-1 dir, or a
weights file; several SRCs are merged (e.g. stage-1 init: InternVL3-1B + DA3-BASE with
`--allow-missing 'sem/*' --allow-missing 'action_head/*'`). Export (`--to`): back to PyTorch names.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from evojax.checkpoint import load_config
from evojax.convert import pytorch as C
from evojax.convert.formats import NAMINGS


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m evojax.convert",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("paths", nargs="+", metavar="PATH", help="SRC [SRC ...] DST")
    p.add_argument(
        "--format",
        action="append",
        choices=NAMINGS,
        default=None,
        help="source naming (once, or once per SRC); detected from the keys by default",
    )
    p.add_argument(
        "--config",
        help="evojax model_config.json giving the model sizes (default: the full Evo-Depth)",
    )
    p.add_argument(
        "--allow-missing",
        action="append",
        default=[],
        metavar="PATTERN",
        help="fnmatch pattern over evojax paths (e.g. 'sem/*') or torch names: initialise fresh",
    )
    p.add_argument(
        "--dtype", default=None, help="cast every tensor (e.g. float32, bfloat16); default: keep"
    )
    p.add_argument(
        "--drop-unused",
        action="store_true",
        help="do not keep the unused source tensors (DA3 head/cam, dropped LM layers) for export",
    )
    p.add_argument(
        "--trust-pickle",
        action="store_true",
        help="torch.load(weights_only=False) for .pt files (import: the source; export: "
        "deepspeed_meta.pt); runs code stored in them: only for files you trust",
    )
    p.add_argument(
        "--allow-non-finite",
        action="store_true",
        help="convert tensors holding NaN or inf (by default each is an error, naming it)",
    )
    p.add_argument(
        "--tokenizer", help="tokenizer reference stored with the checkpoint (dir or hub name)"
    )
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--seed", type=int, default=0, help="rng seed of --allow-missing initialisation")
    p.add_argument(
        "--to", choices=NAMINGS, help="export an evojax checkpoint DIR to this PyTorch layout"
    )
    p.add_argument(
        "--container",
        choices=("pt", "safetensors"),
        help="export container (reference: pt default)",
    )
    p.add_argument(
        "--step", type=int, default=None, help="export: the DeepSpeed 'step' / 'global_steps'"
    )
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if len(args.paths) < 2:
        print("error: need SRC and DST", file=sys.stderr)
        return 2
    *srcs, dst = args.paths
    t0 = time.time()
    try:
        if args.to:
            if len(srcs) != 1:
                raise ValueError("--to exports one evojax checkpoint DIR")
            out = C.export(
                srcs[0],
                dst,
                naming=args.to,
                container=args.container,
                dtype=args.dtype,
                overwrite=args.overwrite,
                step=args.step,
                trust_pickle=args.trust_pickle,
                allow_non_finite=args.allow_non_finite,
            )
        else:
            base = load_config(args.config) if args.config else None
            out = C.convert(
                srcs,
                dst,
                formats=args.format,
                base_cfg=base,
                allow_missing=args.allow_missing,
                dtype=args.dtype,
                keep_unused=not args.drop_unused,
                trust_pickle=args.trust_pickle,
                tokenizer=args.tokenizer,
                overwrite=args.overwrite,
                seed=args.seed,
                allow_non_finite=args.allow_non_finite,
            )
    except (ValueError, FileNotFoundError, FileExistsError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    out = dict(out)
    if "kept_aside" in out:
        out["kept_aside"] = f"{len(out['kept_aside'])} tensors"
    if "ignored" in out:
        out["ignored"] = {
            k: (v if len(v) <= 8 else v[:8] + [f"... {len(v) - 8} more"])
            for k, v in out["ignored"].items()
        }
    out["seconds"] = round(time.time() - t0, 2)
    print(json.dumps(out, indent=1))
    for w in out.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
