"""The evojax checkpoint directory and `EvoDepthConfig` <-> JSON.

Layout of DIR:
  params/                  orbax (StandardCheckpointer) tree {'params': ..., 'buffers': ...}
  model_config.json        {"format": "evojax.EvoDepthConfig", "version": 1, "config": {...}} (dtypes by name)
  norm_stats.json          optional: {arm: {"observation.state": {"min", "max"}, "action": {"min", "max"}}}
  tokenizer.json           {"tokenizer": <local dir or hub name>, "prompt_length": L} (a reference only; nothing
                           is fetched; L = the padded prompt length the weights were trained with, absent
                           = the reference's 1024)
  conversion.json          optional: source formats, torch dtypes and key order, report (for exact export)
  torch_aside.safetensors  optional: source tensors evojax does not use (DA3 head/cam, original pos_embed ...)
  source_config.<fmt>.json optional: each source's config.json, byte for byte (<fmt> = its naming)
  deepspeed_meta.pt        optional: the DeepSpeed file's top-level entries other than 'module'

`load_checkpoint(DIR) -> (cfg, variables, norm_stats)` is the `init_from` entry point.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import typing
from collections.abc import Mapping
from typing import Any

import numpy as np

CONFIG_FORMAT = "evojax.EvoDepthConfig"
CONFIG_VERSION = 1


# ------------------------------------------------------------------------------------ config JSON


def _dtype_name(x) -> str:
    import jax.numpy as jnp

    return jnp.dtype(x).name


def config_to_dict(cfg) -> dict:
    """Nested dataclass -> JSON-able dict; dtype fields as names ('float32', 'bfloat16')."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = config_to_dict(v)
        elif f.name.endswith("dtype"):
            out[f.name] = _dtype_name(v)
        else:
            out[f.name] = v
    return out


def config_from_dict(d: Mapping[str, Any], cls=None, where: str = "model_config.json"):
    """Inverse of `config_to_dict`; unknown keys raise (naming the key), absent keys take defaults."""
    import jax.numpy as jnp

    from evojax.models.evo_depth import EvoDepthConfig

    cls = cls or EvoDepthConfig
    hints = typing.get_type_hints(cls)
    if hasattr(cls, "field_classes"):  # fields whose class the dict decides (the action head's)
        hints.update(cls.field_classes(d))
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown {cls.__name__} keys {unknown}")
    kw = {}
    for k, v in d.items():
        t = hints.get(k)
        if isinstance(t, type) and dataclasses.is_dataclass(t):
            if not isinstance(v, Mapping):
                raise ValueError(f"{where}: key {k!r} must be an object, got {type(v).__name__}")
            kw[k] = config_from_dict(v, t, f"{where}:{k}")
        elif k.endswith("dtype"):
            try:
                kw[k] = jnp.dtype(v).type
            except TypeError as e:
                raise ValueError(f"{where}: key {k!r} is not a dtype name: {v!r}") from e
        else:
            kw[k] = tuple(v) if isinstance(v, list) else v
    return cls(**kw)


def save_config(path: str, cfg) -> None:
    with open(path, "w") as f:
        json.dump(
            {"format": CONFIG_FORMAT, "version": CONFIG_VERSION, "config": config_to_dict(cfg)},
            f,
            indent=1,
        )


def _read_json(path: str):
    from evojax.convert.formats import reading

    with reading(path), open(path) as f:
        return json.load(f)


def load_config(path: str):
    d = _read_json(path)
    if not isinstance(d, dict) or d.get("format") != CONFIG_FORMAT or "config" not in d:
        raise ValueError(
            f"{path}: not an evojax model config (expected key 'format' = {CONFIG_FORMAT!r} and 'config')"
        )
    if d.get("version") != CONFIG_VERSION:
        raise ValueError(
            f"{path}: config version {d.get('version')} unsupported (this evojax reads {CONFIG_VERSION})"
        )
    return config_from_dict(d["config"], where=path)


# ------------------------------------------------------------------------------------ norm stats


def validate_norm_stats(stats, where: str = "norm_stats.json") -> dict:
    """{arm: {"observation.state": {"min": [...], "max": [...]}, "action": {...}}}, min/max equal lengths."""
    if not isinstance(stats, Mapping) or not stats:
        raise ValueError(
            f"{where}: expected a non-empty object {{arm: {{...}}}}, got {type(stats).__name__}"
        )
    for arm, entry in stats.items():
        for key in ("observation.state", "action"):
            e = entry.get(key) if isinstance(entry, Mapping) else None
            if not isinstance(e, Mapping) or "min" not in e or "max" not in e:
                raise ValueError(f"{where}: {arm!r} lacks {key!r} with 'min' and 'max'")
            lo, hi = np.asarray(e["min"], np.float64), np.asarray(e["max"], np.float64)
            if lo.ndim != 1 or lo.shape != hi.shape:
                raise ValueError(
                    f"{where}: {arm!r}.{key}: min shape {lo.shape} vs max shape {hi.shape}; "
                    "expected equal 1-D lists"
                )
    return dict(stats)


# ------------------------------------------------------------------------------------ directory


@dataclasses.dataclass
class Extras:
    """What a converted checkpoint keeps for an exact export back to PyTorch."""

    aside: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    conversion: dict = dataclasses.field(default_factory=dict)
    source_configs: dict[str, bytes] = dataclasses.field(default_factory=dict)
    deepspeed_meta: dict | None = None
    tokenizer: str | None = None


def save_checkpoint(
    path: str,
    cfg,
    variables,
    *,
    norm_stats: Mapping | None = None,
    tokenizer: str | None = None,
    extras: Extras | None = None,
    overwrite: bool = False,
    prompt_length: int | None = None,
) -> str:
    """Writes DIR (see module doc). `variables` = {'params', 'buffers'} (boxed or not; numpy or jax);
    `prompt_length`: the prompt length (tokens) of training, which evaluation and serving must reuse (the
    action expert attends to every context token, padding included)."""
    import orbax.checkpoint as ocp
    from flax.core import meta

    path = os.path.abspath(path)
    if os.path.exists(path):
        if not overwrite:
            raise FileExistsError(f"{path} exists (pass overwrite=True / --overwrite)")
        shutil.rmtree(path)
    os.makedirs(path)
    tree = meta.unbox(variables)
    if not isinstance(tree, Mapping) or set(tree) - {"params", "buffers"} or "params" not in tree:
        raise ValueError(
            f"variables: expected collections {{'params', 'buffers'}}, got "
            f"{sorted(tree) if isinstance(tree, Mapping) else type(tree).__name__}"
        )
    import jax

    # orbax saves jax arrays with less host copying; with several JAX processes it accepts only global
    # jax arrays, and host (numpy) arrays are written as they are
    if jax.process_count() == 1:
        tree = jax.tree_util.tree_map(jax.device_put, tree)
    # the caller's host arrays, written by this process alone (of several JAX processes, process 0)
    ck = ocp.StandardCheckpointer(
        multiprocessing_options=ocp.options.MultiprocessingOptions(
            primary_host=jax.process_index(), active_processes={jax.process_index()}
        )
    )
    ck.save(os.path.join(path, "params"), tree)
    ck.wait_until_finished()
    save_config(os.path.join(path, "model_config.json"), cfg)
    if norm_stats is not None:
        with open(os.path.join(path, "norm_stats.json"), "w") as f:
            json.dump(validate_norm_stats(norm_stats), f, indent=1)
    extras = extras or Extras()
    tok = {"tokenizer": tokenizer or extras.tokenizer or "OpenGVLab/InternVL3-1B"}
    if prompt_length is not None:
        if not (isinstance(prompt_length, (int, np.integer)) and prompt_length > 0):
            raise ValueError(f"prompt_length: expected a positive int, got {prompt_length!r}")
        tok["prompt_length"] = int(prompt_length)
    with open(os.path.join(path, "tokenizer.json"), "w") as f:
        json.dump(tok, f)
    if extras.conversion:
        with open(os.path.join(path, "conversion.json"), "w") as f:
            json.dump(extras.conversion, f, indent=1)
    if extras.aside:
        from safetensors.numpy import save_file

        save_file(
            {k: np.ascontiguousarray(v) for k, v in extras.aside.items()},
            os.path.join(path, "torch_aside.safetensors"),
        )
    for naming, raw in extras.source_configs.items():
        with open(os.path.join(path, f"source_config.{naming}.json"), "wb") as f:
            f.write(raw)
    if extras.deepspeed_meta is not None:
        from evojax.convert.formats import _torch

        _torch().save(extras.deepspeed_meta, os.path.join(path, "deepspeed_meta.pt"))
    return path


def _to_numpy(tree):
    if isinstance(tree, Mapping):
        return {k: _to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)


REFERENCE_PROMPT_LENGTH = 1024


def prompt_length(path: str) -> int:
    """The prompt length DIR's weights were trained with: tokenizer.json's `prompt_length`, else the
    training config train.py stored beside it (training.json, data.seq_len), else the reference's 1024."""
    path = os.path.abspath(path)
    n, where = REFERENCE_PROMPT_LENGTH, None
    tp, trp = os.path.join(path, "tokenizer.json"), os.path.join(path, "training.json")
    if os.path.exists(tp):
        with open(tp) as f:
            if "prompt_length" in (tok := json.load(f)):
                n, where = tok["prompt_length"], tp
    if where is None and os.path.exists(trp):
        with open(trp) as f:
            seq = json.load(f).get("config", {}).get("data", {}).get("seq_len")
        if seq is not None:
            n, where = seq, trp
    if not (isinstance(n, int) and not isinstance(n, bool) and n > 0):
        raise ValueError(f"{where}: the prompt length must be a positive int, got {n!r}")
    return n


def load_checkpoint(path: str, *, abstract: Any | None = None):
    """-> (EvoDepthConfig, variables {'params', 'buffers'}, norm_stats dict or None).

    Without `abstract`: numpy arrays, checked against the config's shapes (every mismatch named).
    With `abstract` (a tree of jax.ShapeDtypeStruct, e.g. with shardings): restored into that layout
    by orbax (which checks the shapes).
    """
    import orbax.checkpoint as ocp

    from evojax.convert import formats

    path = os.path.abspath(path)
    for req in ("model_config.json", "params"):
        if not os.path.exists(os.path.join(path, req)):
            raise FileNotFoundError(f"{path}: not an evojax checkpoint (missing {req})")
    cfg = load_config(os.path.join(path, "model_config.json"))
    if abstract is not None:
        variables = ocp.StandardCheckpointer().restore(os.path.join(path, "params"), abstract)
        return cfg, variables, _load_stats(path)
    variables = ocp.StandardCheckpointer().restore(os.path.join(path, "params"))
    variables = _to_numpy(variables)
    want = formats.evojax_shapes(cfg)
    got = {k: v.shape for k, v in formats.flatten(variables, cfg).items()}
    problems = [f"missing {k} {want[k][0]}" for k in want if k not in got]
    problems += [f"unexpected {k} {got[k]}" for k in got if k not in want]
    problems += [
        f"shape {k}: checkpoint {got[k]} vs config {want[k][0]}"
        for k in want
        if k in got and tuple(got[k]) != tuple(want[k][0])
    ]
    if problems:
        raise ValueError(
            f"{path}: params do not match model_config.json:\n  " + "\n  ".join(problems)
        )
    return cfg, variables, _load_stats(path)


def _load_stats(path: str):
    sp = os.path.join(path, "norm_stats.json")
    if not os.path.exists(sp):
        return None
    return validate_norm_stats(_read_json(sp), sp)


def load_extras(path: str, trust_pickle: bool = False) -> Extras:
    """The round-trip extras of a checkpoint directory (empty where absent).

    `deepspeed_meta.pt` is read with `torch.load(weights_only=True)`; only the caller's `trust_pickle`
    (the command line's --trust-pickle) allows full unpickling, never anything in the directory."""
    ex = Extras()
    p = lambda n: os.path.join(path, n)
    if os.path.exists(p("conversion.json")):
        ex.conversion = _read_json(p("conversion.json"))
    if os.path.exists(p("torch_aside.safetensors")):
        from safetensors.numpy import load_file

        from evojax.convert.formats import reading

        with reading(p("torch_aside.safetensors")):
            ex.aside = load_file(p("torch_aside.safetensors"))
    for fn in sorted(os.listdir(path)):
        if fn.startswith("source_config.") and fn.endswith(".json"):
            with open(p(fn), "rb") as f:
                ex.source_configs[fn[len("source_config.") : -len(".json")]] = f.read()
    if os.path.exists(p("deepspeed_meta.pt")):
        from evojax.convert.formats import _torch

        torch = _torch()
        try:
            ex.deepspeed_meta = torch.load(p("deepspeed_meta.pt"), weights_only=not trust_pickle)
        except Exception as e:
            raise ValueError(
                f"{p('deepspeed_meta.pt')}: torch.load(weights_only={not trust_pickle}) "
                f"failed ({type(e).__name__}: {str(e)[:300]}); it holds objects other than "
                "tensors and plain containers: if you trust this checkpoint, pass "
                "--trust-pickle"
            ) from e
    if os.path.exists(p("tokenizer.json")):
        ex.tokenizer = _read_json(p("tokenizer.json")).get("tokenizer")
    return ex


# ------------------------------------------------------------------------------------ PyTorch -> evojax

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
    `EvoDepthConfig.full()`, which fixes the VLM/DA3 sizes), else `base_cfg` itself. Tensors with NaN
    or inf values fail the conversion unless `allow_non_finite`; dtype outliers are listed in
    report['warnings'].
    """
    from evojax.convert import formats as F
    from evojax.convert import reference_config as RC
    from evojax.models.evo_depth import EvoDepthConfig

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
        hf_prefix = "model." if any(k.startswith("model.vision_tower.") for k in src.keys()) else ""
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
    for (det, src), (nm, _, _) in zip(opened, maps):
        for k in src.keys():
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
    extras = Extras(
        aside=res.aside,
        conversion=conversion,
        source_configs=source_configs,
        deepspeed_meta=ds_meta,
        tokenizer=tok,
    )
    save_checkpoint(
        dst,
        cfg,
        res.variables,
        norm_stats=norm_stats,
        tokenizer=tok,
        extras=extras,
        overwrite=overwrite,
    )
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


# ------------------------------------------------------------------------------------ evojax -> PyTorch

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

    reference: container 'pt' (default) writes mp_rank_00_model_states.pt (DeepSpeed layout: 'module' plus
    the other top-level keys, reused from the source when it was a DeepSpeed file), checkpoint.json;
    'safetensors' writes model.safetensors. Both add config.json and norm_stats.json. Other namings
    write model.safetensors (+ config.json where one is known). Returns {'files': [...], 'warnings': [...]}.
    `trust_pickle`: read `deepspeed_meta.pt` with full unpickling (only for checkpoints you trust).
    Parameters with NaN or inf values raise ConversionError unless `allow_non_finite`.
    """
    from evojax.convert import formats as F
    from evojax.convert import reference_config as RC

    if naming not in F.NAMINGS:
        raise ValueError(f"unknown target format {naming!r}; expected one of {F.NAMINGS}")
    container = container or ("pt" if naming == "reference" else "safetensors")
    if container not in ("pt", "safetensors"):
        raise ValueError(f"container must be 'pt' or 'safetensors', got {container!r}")
    if container == "pt" and naming != "reference":
        raise ValueError(
            f"the .pt (DeepSpeed) container holds the reference layout only, not {naming!r}"
        )
    cfg, variables, norm_stats = load_checkpoint(src)
    ex = load_extras(src, trust_pickle=trust_pickle)
    conv = ex.conversion
    src_fmts = [s["format"] for s in conv.get("sources", [])]
    if hf_prefix is None:
        hf_prefix = next(
            (s["hf_prefix"] for s in conv.get("sources", []) if s["format"] == naming), "model."
        )
    tensors, warnings = F.to_torch(
        variables,
        cfg,
        naming,
        aside=ex.aside,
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
        raw = ex.source_configs.get(naming)
        stored = json.loads(raw) if raw else None
        if stored is not None and frm(stored, cfg) == cfg:
            config_bytes = raw
        else:
            config_bytes = json.dumps(to(cfg, stored), indent=2).encode()
    elif naming in ex.source_configs:
        config_bytes = ex.source_configs[naming]
    if config_bytes is not None:
        with open(os.path.join(dst, "config.json"), "wb") as f:
            f.write(config_bytes)
        files.append("config.json")
    if norm_stats is not None and naming == "reference":
        with open(os.path.join(dst, "norm_stats.json"), "w") as f:
            json.dump(norm_stats, f, indent=2)
        files.append("norm_stats.json")
    if container == "safetensors":
        from safetensors.numpy import save_file

        save_file(tensors, os.path.join(dst, "model.safetensors"), metadata={"format": "pt"})
        files.append("model.safetensors")
    else:
        torch = F._torch()
        module = {k: F.numpy_to_torch(v) for k, v in tensors.items()}
        if ex.deepspeed_meta is not None and naming in src_fmts:
            top = {"module": module, **ex.deepspeed_meta}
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
