"""Full-size conversion benchmark: random-weight checkpoints with the real names and shapes.

Names and shapes come from the real classes (InternVL built on the meta device; transformers'
InternVL3-1B-hf config, depth_anything_3's DinoV2 ViT-B/14 + DualDPT + camera encoder/decoder, the
reference port of the SEM and action head), not from evojax's table; the total is checked against
the spec (913,551,799).

Scenarios (each step in its own process, so its wall time and peak RSS are its own):
  evo_depth: an Evo-Depth DeepSpeed step dir (bf16 module) -> evojax dir -> .pt again
             (bit-exact check)
  stage1:    InternVL3-1B-hf + DA3-BASE safetensors (bf16) -> evojax stage-1 init (fresh SEM + head)

  python benchmarks/convert_full.py --work /tmp/convert_bench [--scenarios evo_depth stage1]

One process: a conversion reads and writes whole checkpoints on one host (multi-host runs then
restore the converted dir on every host), so a launch that forms a process group
(benchmarks/process_group.py) is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import process_group

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SPEC_TOTAL = 913_551_799


def _meta_models():
    import warnings

    import torch
    from transformers import InternVLConfig, InternVLForConditionalGeneration

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from depth_anything_3.model.cam_dec import CameraDec
        from depth_anything_3.model.cam_enc import CameraEnc
        from depth_anything_3.model.dinov2 import vision_transformer as da3_vit
        from depth_anything_3.model.dualdpt import DualDPT
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from torch_reference.evo_head import EvoHead

    hf_cfg = InternVLConfig(
        vision_config=dict(
            hidden_size=1024,
            intermediate_size=4096,
            num_hidden_layers=24,
            num_attention_heads=16,
            image_size=[448, 448],
            patch_size=[14, 14],
            attention_bias=True,
            layer_norm_eps=1e-6,
            use_mean_pooling=True,
            hidden_act="gelu",
        ),
        text_config=dict(
            model_type="qwen2",
            hidden_size=896,
            intermediate_size=4864,
            num_hidden_layers=24,
            num_attention_heads=14,
            num_key_value_heads=2,
            vocab_size=151674,
            rms_norm_eps=1e-6,
            tie_word_embeddings=False,
        ),
        image_token_id=151667,
        downsample_ratio=0.5,
        projector_hidden_act="gelu",
    )
    with torch.device("meta"):
        vlm = InternVLForConditionalGeneration(hf_cfg)
    with (
        torch.no_grad()
    ):  # DA3 and the head are small enough to build for real (DA3 needs .item() at init)
        backbone = da3_vit.DinoVisionTransformer(
            img_size=518,
            patch_size=14,
            embed_dim=768,
            depth=12,
            num_heads=12,
            mlp_ratio=4,
            alt_start=4,
            qknorm_start=4,
            rope_start=4,
        )
        others = {
            "head": DualDPT(dim_in=1536, features=128, out_channels=[96, 192, 384, 768]),
            "cam_enc": CameraEnc(dim_out=768, trunk_depth=4, num_heads=12),
            "cam_dec": CameraDec(dim_in=1536),
        }
        head = EvoHead(
            dim_in=1536,
            embed_dim=896,
            num_heads=8,
            num_layers=8,
            hidden_dim=1024,
            state_hidden_dim=1024,
            horizon=50,
            per_action_dim=24,
            state_dim=24,
        )
    return vlm, backbone, others, head


def _rand_like(meta_sd, seed=0):
    import torch

    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, v in meta_sd.items():
        out[k] = (torch.randn(v.shape, generator=g, dtype=torch.float32) * 0.02).to(torch.bfloat16)
    return out


def make_sources(work: str, scenarios) -> dict:
    import torch
    from safetensors.torch import save_file

    sys.path.insert(0, os.path.join(ROOT, "tests"))
    import convert_fixtures as cf

    from evojax.convert.formats import REF_DA3

    vlm, backbone, others, head = _meta_models()
    t0 = time.time()
    info = {}
    hf = {k: v for k, v in vlm.state_dict().items()}
    if "evo_depth" in scenarios:
        names = {}
        for k, v in cf.to_original_naming(
            dict((k, torch.empty(v.shape, device="meta")) for k, v in hf.items())
        ).items():
            if "lm_head" in k or any(
                f".layers.{i}." in k and "language_model" in k for i in range(14, 24)
            ):
                continue
            names["embedder.model." + k] = v
        for k, v in backbone.state_dict().items():
            names[REF_DA3 + "backbone.pretrained." + k] = v
        for n, m in others.items():
            for k, v in m.state_dict().items():
                names[f"{REF_DA3}{n}.{k}"] = v
        for k, v in head.state_dict().items():
            names[("embedder." + k) if k.startswith("dpt_linear_film") else k] = v
        total = sum(v.numel() for k, v in names.items() if not k.endswith(".pe"))
        info["evo_depth_params"] = total
        assert total == SPEC_TOTAL, f"{total} params, spec says {SPEC_TOTAL}"
        module = _rand_like(names)
        d = os.path.join(work, "evo_depth", "step_final")
        cfg = cf.EvoDepthConfig.full()
        cf.write_deepspeed(
            d,
            cfg,
            module,
            config={
                "use_da3": True,
                "horizon": 50,
                "per_action_dim": 24,
                "action_dim": 1200,
                "state_dim": 24,
                "num_layers": 8,
                "dropout": 0.2,
                "lr": 1e-5,
            },
        )
        del module
        info["evo_depth_src_bytes"] = os.path.getsize(os.path.join(d, "mp_rank_00_model_states.pt"))
    if "stage1" in scenarios:
        d = os.path.join(work, "InternVL3-1B-hf")
        os.makedirs(d, exist_ok=True)
        save_file(_rand_like(hf, 1), os.path.join(d, "model.safetensors"))
        d = os.path.join(work, "DA3-BASE")
        os.makedirs(d, exist_ok=True)
        da3 = {"model.backbone.pretrained." + k: v for k, v in backbone.state_dict().items()}
        for n, m in others.items():
            da3.update({f"model.{n}.{k}": v for k, v in m.state_dict().items()})
        save_file(_rand_like(da3, 2), os.path.join(d, "model.safetensors"))
    info["make_sources_s"] = round(time.time() - t0, 1)
    return info


def _run(cmd) -> dict:
    """Runs `cmd` in a child; -> wall seconds and the child's peak RSS (GiB, VmHWM: its own address
    space, not the ru_maxrss that Linux carries over from the forking parent)."""
    t0 = time.time()
    wrapped = [
        sys.executable,
        "-c",
        (
            "import runpy, sys; sys.argv = sys.argv[1:]; "
            "code = 0\ntry:\n"
            "    runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)\n"
            "except SystemExit as e:\n    code = e.code or 0\n"
            "hwm = [l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0]\n"
            "print('PEAK_RSS_KB', hwm, file=sys.stderr); sys.exit(code)"
        ),
    ]
    p = subprocess.run(
        wrapped + cmd,
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    wall = time.time() - t0
    rss = [int(ln.split()[1]) for ln in p.stderr.splitlines() if ln.startswith("PEAK_RSS_KB")]
    if p.returncode:
        raise RuntimeError(f"{cmd} failed:\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}")
    return {"wall_s": round(wall, 1), "peak_rss_gib": round(rss[0] / 2**20, 2) if rss else None}


def _compare_pt(a_path, b_path) -> dict:
    import torch

    a = torch.load(a_path, mmap=True, weights_only=True)
    b = torch.load(b_path, mmap=True, weights_only=True)
    ma, mb = a.pop("module"), b.pop("module")
    same = list(ma) == list(mb) and all(
        ma[k].dtype == mb[k].dtype
        and ma[k].shape == mb[k].shape
        and torch.equal(ma[k].view(torch.int16), mb[k].view(torch.int16))
        for k in ma
    )
    return {"module_bit_exact": bool(same), "other_keys_equal": a == b, "tensors": len(ma)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", default="/tmp/evojax_convert_bench")
    ap.add_argument(
        "--scenarios", nargs="+", default=["evo_depth", "stage1"], choices=["evo_depth", "stage1"]
    )
    ap.add_argument("--reuse", action="store_true", help="reuse the sources already in --work")
    process_group.add_distributed_arg(ap)
    args = ap.parse_args()
    process_group.refuse_group(args, "convert_full.py", "a conversion is one process on one host")
    os.makedirs(args.work, exist_ok=True)
    if args.reuse:
        res = {"sources": "reused"}
    else:  # in a child, so that this process stays small
        code = (
            f"import sys; sys.path.insert(0, {HERE!r}); import convert_full, json; "
            f"print(json.dumps(convert_full.make_sources({args.work!r}, {args.scenarios!r})))"
        )
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
        if p.returncode:
            raise RuntimeError(p.stderr[-4000:])
        res = {"sources": json.loads(p.stdout.strip().splitlines()[-1])}
    conv = ["evojax.convert"]
    if "evo_depth" in args.scenarios:
        src = os.path.join(args.work, "evo_depth", "step_final")
        dst = os.path.join(args.work, "evojax_evo_depth")
        back = os.path.join(args.work, "evo_depth_back")
        res["evo_depth_import"] = _run(conv + [src, dst, "--overwrite"])
        res["evo_depth_export_pt"] = _run(conv + ["--to", "reference", dst, back, "--overwrite"])
        res["evo_depth_round_trip"] = _compare_pt(
            os.path.join(src, "mp_rank_00_model_states.pt"),
            os.path.join(back, "mp_rank_00_model_states.pt"),
        )
    if "stage1" in args.scenarios:
        dst = os.path.join(args.work, "evojax_stage1")
        res["stage1_import"] = _run(
            conv
            + [
                os.path.join(args.work, "InternVL3-1B-hf"),
                os.path.join(args.work, "DA3-BASE"),
                dst,
                "--overwrite",
                "--allow-missing",
                "sem/*",
                "--allow-missing",
                "action_head/*",
            ]
        )
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
