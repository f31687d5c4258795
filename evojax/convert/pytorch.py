"""PyTorch checkpoints <-> evojax checkpoint directories (`evojax.checkpoint.Checkpoint`).

`convert(SOURCES, DST)` reads reference / lerobot / InternVL / DA3 weights (`formats`: one rule
table per layout, built from the per-module `rules`) and writes an evojax checkpoint with the extras
an exact export needs; `export(SRC, DST, naming=...)` writes one back in a PyTorch layout.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

from evojax import params
from evojax.checkpoint import Checkpoint
from evojax.convert import formats as F
from evojax.convert import reference_config as RC
from evojax.data.normalize import validate_norm_stats
from evojax.models.evo_depth import EvoDepthConfig

# -------------------------------------------------------------------------------- PyTorch -> evojax

_TOKENIZER_FILES = ("tokenizer_config.json", "tokenizer.json", "vocab.json")


def convert(
    sources,
    dst: str,
    *,
    formats=None,
    base_cfg=None,
    allow_missing=(),
    dtype=None,
    keep_unused: bool = True,
    trust_pickle: bool = False,
    tokenizer: str | None = None,
    overwrite: bool = False,
    seed: int = 0,
    allow_non_finite: bool = False,
) -> dict:
    """PyTorch checkpoint(s) -> evojax checkpoint DIR `dst`; returns the conversion report.

    sources: paths (dirs or weight files); formats: one naming (or None: detect) per source.
    The model config: from a reference / lerobot source's config.json on top of `base_cfg` (default
    `EvoDepthConfig.full()`, which fixes the VLM/DA3 sizes), else `base_cfg` itself. Tensors with
    NaN or inf values fail the conversion unless `allow_non_finite`; dtype outliers are listed in
    report['warnings'].
    """

    if isinstance(sources, str):
        sources = [sources]
    formats = list(formats) if formats else [None] * len(sources)
    if len(formats) == 1 and len(sources) > 1:
        formats = formats * len(sources)
    if len(formats) != len(sources):
        raise ValueError(f"{len(formats)} formats for {len(sources)} sources")
    base = base_cfg or EvoDepthConfig.full()
    cfg, norm_stats, source_configs, ds_meta, tok = base, None, {}, None, tokenizer
    opened = []
    for path, fmt in zip(sources, formats):
        det = F.detect(path, fmt)
        src = F.open_source(det.weights, det.container, trust_pickle)
        conf = os.path.join(det.directory, "config.json")
        if os.path.isdir(path) and os.path.exists(conf):
            with open(conf, "rb") as f:
                source_configs[det.naming] = f.read()
        if det.naming in ("reference", "lerobot") and det.naming in source_configs:
            ref = json.loads(source_configs[det.naming])
            cfg = (RC.from_reference if det.naming == "reference" else RC.from_lerobot)(
                ref, base, conf
            )
            if det.naming == "reference" and tok is None and ref.get("vlm_name"):
                tok = ref["vlm_name"]
        ns = os.path.join(det.directory, "norm_stats.json")
        if os.path.isdir(path) and os.path.exists(ns):
            with open(ns) as f:
                norm_stats = validate_norm_stats(json.load(f), ns)
        if (
            det.naming.startswith("internvl")
            and tok is None
            and os.path.isdir(path)
            and any(os.path.exists(os.path.join(path, n)) for n in _TOKENIZER_FILES)
        ):
            tok = os.path.abspath(path)
        if isinstance(src, F.DeepSpeedSource) and src.top is not None:
            ds_meta = src.top
        opened.append((det, src))
    maps = []
    for det, src in opened:
        vision_keys = any(k.startswith("model.vision_tower.") for k in src.keys())  # noqa: SIM118
        hf_prefix = "model." if vision_keys else ""
        maps.append((F.name_map(det.naming, cfg, hf_prefix=hf_prefix), src, hf_prefix))
    res = F.from_torch(
        [(nm, s) for nm, s, _ in maps],
        cfg,
        allow_missing=allow_missing,
        dtype=dtype,
        keep_unused=keep_unused,
        seed=seed,
        allow_non_finite=allow_non_finite,
    )
    if dtype is not None:
        import jax.numpy as jnp

        cfg = _with_param_dtype(cfg, jnp.dtype(dtype).type)
    aside_naming = {}
    for (det, src), (_nm, _, _) in zip(opened, maps):
        for k in src.keys():  # noqa: SIM118
            if k in res.aside:
                aside_naming[k] = det.naming
    conversion = {
        "sources": [
            {
                "path": os.path.abspath(d.weights),
                "format": d.naming,
                "container": d.container,
                "hf_prefix": hp,
            }
            for (d, _), (_, _, hp) in zip(opened, maps)
        ],
        "torch_dtypes": res.torch_dtypes,
        "key_order": res.key_order,
        "aside_naming": aside_naming,
        "trust_pickle": bool(trust_pickle),
        "dtype": None if dtype is None else str(dtype),
        "report": res.report,
    }
    del opened, maps, src  # drop the sources (and their memory maps) before writing
    Checkpoint(
        cfg,
        res.variables,
        norm_stats=norm_stats,
        tokenizer=tok,
        conversion=conversion,
        aside=res.aside,
        source_configs=source_configs,
        deepspeed_meta=ds_meta,
    ).save(dst, overwrite=overwrite)
    return res.report


def _with_param_dtype(cfg, dt):
    """Sets every sub-config's `param_dtype` to `dt`."""

    def rep(c):
        kw = {}
        for f in dataclasses.fields(c):
            v = getattr(c, f.name)
            if dataclasses.is_dataclass(v):
                kw[f.name] = rep(v)
            elif f.name == "param_dtype":
                kw[f.name] = dt
        return dataclasses.replace(c, **kw)

    return rep(cfg)


# -------------------------------------------------------------------------------- evojax -> PyTorch

_DS_CLIENT_DEFAULTS = dict(
    optimizer=None,
    frozen_param_shapes=None,
    shared_params={},
    frozen_param_fragments=None,
    lr_scheduler=None,
    data_sampler=None,
    random_ltd=None,
    skipped_steps=0,
    global_steps=0,
    global_samples=0,
    dp_world_size=1,
    mp_world_size=1,
    ds_config={},
    ds_version="0.0.0",
)


def export(
    src: str,
    dst: str,
    *,
    naming: str = "reference",
    container: str | None = None,
    dtype=None,
    hf_prefix: str | None = None,
    overwrite: bool = False,
    step: int | None = None,
    trust_pickle: bool = False,
    allow_non_finite: bool = False,
) -> dict:
    """evojax checkpoint DIR `src` -> PyTorch directory `dst` in `naming`'s layout.

    reference: container 'pt' (default) writes mp_rank_00_model_states.pt
    (DeepSpeed layout: 'module' plus the other top-level keys, reused from the source when it was a
    DeepSpeed file), checkpoint.json; 'safetensors' writes model.safetensors. Both add config.json
    and norm_stats.json. Other namings write model.safetensors (+ config.json where one is known).
    Returns {'files': [...], 'warnings': [...]}. `trust_pickle`: read `deepspeed_meta.pt` with full
    unpickling (only for checkpoints you trust). Parameters with NaN or inf values raise
    ConversionError unless `allow_non_finite`.
    """
    if naming not in F.NAMINGS:
        raise ValueError(f"unknown target format {naming!r}; expected one of {F.NAMINGS}")
    container = container or ("pt" if naming == "reference" else "safetensors")
    if container not in ("pt", "safetensors"):
        raise ValueError(f"container must be 'pt' or 'safetensors', got {container!r}")
    if container == "pt" and naming != "reference":
        raise ValueError(
            f"the .pt (DeepSpeed) container holds the reference layout only, not {naming!r}"
        )
    ck = Checkpoint.load(src, extras=True, trust_pickle=trust_pickle)
    cfg, conv = ck.config, ck.conversion
    src_fmts = [s["format"] for s in conv.get("sources", [])]
    if hf_prefix is None:
        hf_prefix = next(
            (s["hf_prefix"] for s in conv.get("sources", []) if s["format"] == naming), "model."
        )
    tensors, warnings = F.to_torch(
        ck.variables,
        cfg,
        naming,
        aside=ck.aside,
        aside_naming=conv.get("aside_naming"),
        torch_dtypes=None if dtype else conv.get("torch_dtypes"),
        key_order=conv.get("key_order", {}).get(naming),
        dtype=dtype,
        hf_prefix=hf_prefix,
        allow_non_finite=allow_non_finite,
    )
    if os.path.exists(dst) and os.listdir(dst):
        if not overwrite:
            raise FileExistsError(
                f"{dst} exists and is not empty (pass overwrite=True / --overwrite)"
            )
        shutil.rmtree(dst)
    os.makedirs(dst, exist_ok=True)
    files = []
    config_bytes = None
    if naming in ("reference", "lerobot"):
        to, frm = (
            (RC.to_reference, RC.from_reference)
            if naming == "reference"
            else (RC.to_lerobot, RC.from_lerobot)
        )
        raw = ck.source_configs.get(naming)
        stored = json.loads(raw) if raw else None
        if stored is not None and frm(stored, cfg) == cfg:
            config_bytes = raw
        else:
            config_bytes = json.dumps(to(cfg, stored), indent=2).encode()
    elif naming in ck.source_configs:
        config_bytes = ck.source_configs[naming]
    if config_bytes is not None:
        with open(os.path.join(dst, "config.json"), "wb") as f:
            f.write(config_bytes)
        files.append("config.json")
    if ck.norm_stats is not None and naming == "reference":
        with open(os.path.join(dst, "norm_stats.json"), "w") as f:
            json.dump(ck.norm_stats, f, indent=2)
        files.append("norm_stats.json")
    if container == "safetensors":
        from safetensors.numpy import save_file

        save_file(tensors, os.path.join(dst, "model.safetensors"), metadata={"format": "pt"})
        files.append("model.safetensors")
    else:
        torch = params.import_torch()
        module = {k: params.numpy_to_torch(v) for k, v in tensors.items()}
        if ck.deepspeed_meta is not None and naming in src_fmts:
            top = {"module": module, **ck.deepspeed_meta}
        else:
            from collections import OrderedDict

            buffers = [k for k in module if k.endswith(".pe")]
            top = {
                "module": module,
                "buffer_names": buffers,
                "param_shapes": [
                    OrderedDict((k, v.shape) for k, v in module.items() if k not in buffers)
                ],
                **_DS_CLIENT_DEFAULTS,
                "sparse_tensor_module_names": set(),
                "step": step or 0,
                "best_loss": None,
                "config": json.loads(config_bytes),
            }
            top["global_steps"] = step or 0
        torch.save(top, os.path.join(dst, "mp_rank_00_model_states.pt"))
        with open(os.path.join(dst, "checkpoint.json"), "w") as f:
            json.dump(
                {"type": "ds_model", "version": 0.0, "checkpoints": "mp_rank_00_model_states.pt"}, f
            )
        files += ["mp_rank_00_model_states.pt", "checkpoint.json"]
    return {"files": files, "tensors": len(tensors), "warnings": warnings}
