"""Source formats ("namings") and the table driver: one rule table per format drives both
directions.

A format's table (`name_map`) is the per-module rules of `evojax.convert.rules` (one file per
evojax module: 'vlm', 'idem', 'sem', 'action_head') under that format's torch prefixes, plus the
source keys it deliberately does not use. Expected torch shapes are derived from the evojax shapes
by running each rule's `inv` on zero-stride placeholders, so the rules are the only place a layout
is written down.

Layouts ("namings"): 'internvl' (InternVL3 remote code), 'internvl_hf' (transformers-native), 'da3'
(DA3 hub `model.backbone.pretrained.*`), 'reference' (the Evo-Depth / Evo-1 DeepSpeed `module` dict,
also as safetensors), 'lerobot' (lerobot's Evo-1 `model.safetensors`).

Also here: tensor sources (safetensors, DeepSpeed `.pt`) and format detection; `from_torch` /
`to_torch` run the tables. The evojax side of every table is a flat param tree (`evojax.params`:
`flatten`, `nest`, `evojax_shapes`); torch tensors are read through `evojax.params.torch_to_numpy`.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import functools
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence

import jax
import ml_dtypes
import numpy as np
from flax import traverse_util
from flax.core import meta
from safetensors import safe_open

from evojax.convert.rules import UNITS, head_rules, idem_rules, sem_rules, vlm_rules
from evojax.convert.rules.base import PosEmbed, Rule, Transform
from evojax.models.evo_depth import EvoDepth
from evojax.params import (
    evojax_shapes,
    flatten,
    import_torch,
    nest,
    reading,
    torch_to_numpy,
    unrolled,
)

NAMINGS = ("internvl", "internvl_hf", "da3", "reference", "lerobot")

# ------------------------------------------------------------------------------------ formats

REF_DA3 = "embedder.dpt_embedder.model.model."
REF_DA3_BACKBONE = REF_DA3 + "backbone.pretrained."


@dataclasses.dataclass(frozen=True)
class NameMap:
    """A naming's rules plus the source keys it deliberately does not use
    (`ignored` fnmatch patterns)."""

    naming: str
    rules: tuple[Rule, ...]
    ignored: tuple[str, ...]
    modules: tuple[str, ...]  # evojax top-level modules this naming provides


def _lm_extra_layers(prefix: str, num_layers: int) -> str:
    return f"re:^{re.escape(prefix)}layers\\.(\\d+)\\.>={num_layers}"


def name_map(
    naming: str, cfg, *, hf_prefix: str = "model.", pos_transform: Transform | None = None
) -> NameMap:
    """The rule table of `naming` for an `EvoDepthConfig` (only the modules that naming holds)."""
    b, n = cfg.backbone, cfg.backbone.lm.num_layers
    if naming == "internvl":
        rules = vlm_rules(b, "original", "")
        ign = ("language_model.lm_head.*", _lm_extra_layers("language_model.model.", n))
        return NameMap(naming, tuple(rules), ign, ("vlm",))
    if naming == "internvl_hf":
        rules = vlm_rules(b, "hf", hf_prefix)
        ign = ("lm_head.*", "model.lm_head.*", _lm_extra_layers(hf_prefix + "language_model.", n))
        return NameMap(naming, tuple(rules), ign, ("vlm",))
    if naming == "da3":
        rules = idem_rules(cfg.idem, "model.backbone.pretrained.", pos_transform=pos_transform)
        return NameMap(
            naming, tuple(rules), ("model.head.*", "model.cam_enc.*", "model.cam_dec.*"), ("idem",)
        )
    if naming == "reference":
        rules = vlm_rules(b, "original", "embedder.model.")
        mods = ["vlm"]
        ign: tuple[str, ...] = ()
        if cfg.use_depth:
            rules += idem_rules(cfg.idem, REF_DA3_BACKBONE, pos_transform=pos_transform)
            rules += sem_rules("embedder.dpt_linear_film.")
            ign = tuple(f"{REF_DA3}{m}.*" for m in ("head", "cam_enc", "cam_dec"))
            mods += ["idem", "sem"]
        rules += head_rules(cfg.expert, "action_head.")
        return NameMap(naming, tuple(rules), ign, tuple(mods) + ("action_head",))
    if naming == "lerobot":
        if cfg.use_depth:
            raise ValueError(
                "lerobot's Evo-1 layout has no depth modules: use a config with use_depth=False"
            )
        rules = vlm_rules(b, "hf", "model.embedder.model.") + head_rules(
            cfg.expert, "model.action_head."
        )
        return NameMap(
            naming,
            tuple(rules),
            (_lm_extra_layers("model.embedder.model.language_model.", n),),
            ("vlm", "action_head"),
        )
    raise ValueError(f"unknown naming {naming!r}; expected one of {NAMINGS}")


def matches(key: str, patterns: Iterable[str]) -> bool:
    """fnmatch patterns, plus 're:<regex>>=N' meaning: regex group 1 (an int) is >= N."""
    for p in patterns:
        if p.startswith("re:"):
            rx, _, lo = p[3:].rpartition(">=")
            m = re.match(rx, key)
            if m and int(m.group(1)) >= int(lo):
                return True
        elif fnmatch.fnmatchcase(key, p):
            return True
    return False


# ----------------------------------------------------------------------------------- tensor sources


def is_floating(dtype) -> bool:
    """float16/32/64 and the ml_dtypes floats (bfloat16, float8_*),
    which numpy files under kind 'V'."""
    dt = np.dtype(dtype)
    return dt.kind == "f" or dt.name.startswith(("bfloat16", "float8"))


def non_finite(a: np.ndarray) -> str | None:
    """None if `a` is finite (or not floating), else e.g. '3 NaN, 1 inf of 40 values'."""
    if not is_floating(a.dtype) or bool(np.isfinite(a).all()):
        return None
    nan = int(np.isnan(a).sum())
    return f"{nan} NaN, {a.size - nan - int(np.isfinite(a).sum())} inf of {a.size} values"


class TensorSource:
    """Lazy {name: array} reader: `keys()`, `shape(k)`, `dtype(k)` without reading,
    `get(k)` reads one."""

    def __init__(self, path: str):
        self.path = path

    def keys(self) -> list[str]:
        raise NotImplementedError

    def shape(self, k: str) -> tuple[int, ...]:
        raise NotImplementedError

    def get(self, k: str) -> np.ndarray:
        raise NotImplementedError

    def __contains__(self, k):
        return k in self._keyset

    @property
    def _keyset(self):
        if not hasattr(self, "_ks"):
            self._ks = set(self.keys())
        return self._ks


class SafetensorsSource(TensorSource):
    """One `.safetensors` file or a sharded set (`*.safetensors.index.json`),
    read with `safe_open`."""

    def __init__(self, path: str):
        super().__init__(path)
        self._file: dict[str, str] = {}  # key -> its file (errors name it)
        if path.endswith(".index.json"):
            with reading(path), open(path) as f:
                wmap = json.load(f)["weight_map"]
            base = os.path.dirname(path)
            files = sorted(set(wmap.values()))
            for fn in files:  # names only: shards may be symlinks (the Hugging Face cache's)
                parts = str(fn).replace("\\", "/").split("/")
                if not isinstance(fn, str) or os.path.isabs(fn) or not parts[0] or ".." in parts:
                    raise ValueError(
                        f"{path}: weight_map names the shard {fn!r}, outside the checkpoint "
                        f"directory {base}: shard files must be named relative to it, without '..'"
                    )
            self._handles = {}
            for fn in files:
                with reading(os.path.join(base, fn)):
                    self._handles[fn] = safe_open(os.path.join(base, fn), "numpy")
            self._where = {k: self._handles[fn] for k, fn in wmap.items()}
            self._file = {k: os.path.join(base, fn) for k, fn in wmap.items()}
            self._order = list(wmap)
        else:
            with reading(path):
                h = safe_open(path, "numpy")
                self._handles = {path: h}
                self._order = list(h.keys())
                self.metadata = h.metadata() or {}
            self._where = {k: h for k in self._order}

    def keys(self):
        return list(self._order)

    def shape(self, k):
        with reading(self._file.get(k, self.path)):
            return tuple(self._where[k].get_slice(k).get_shape())

    def get(self, k):
        with reading(self._file.get(k, self.path)):
            return self._where[k].get_tensor(k)


class DeepSpeedSource(TensorSource):
    """`mp_rank_00_model_states.pt` (state dict under 'module'),
    loaded with `torch.load(mmap=True)`.

    `weights_only=True` by default (the DeepSpeed file's metadata are plain containers); pass
    `trust_pickle=True` for files that need arbitrary unpickling (only for files you trust).
    """

    def __init__(self, path: str, trust_pickle: bool = False):
        super().__init__(path)
        torch = import_torch()
        try:
            top = torch.load(path, map_location="cpu", mmap=True, weights_only=not trust_pickle)
        except Exception as e:
            raise ValueError(
                f"{path}: torch.load failed ({type(e).__name__}: {str(e)[:300]}); if the file is "
                "trusted, retry with --trust-pickle"
            ) from e
        if isinstance(top, dict) and "module" in top:
            self.module, self.top = top["module"], {k: v for k, v in top.items() if k != "module"}
        elif isinstance(top, dict) and all(hasattr(v, "shape") for v in top.values()):
            self.module, self.top = top, None
        else:
            raise ValueError(
                f"{path}: expected a DeepSpeed checkpoint dict with key 'module' or a flat state "
                f"dict, got {type(top).__name__} with keys "
                f"{list(top)[:10] if isinstance(top, dict) else ''}"
            )

    def keys(self):
        return list(self.module)

    def shape(self, k):
        return tuple(self.module[k].shape)

    def get(self, k):
        with reading(self.path):
            return torch_to_numpy(self.module[k])


# ------------------------------------------------------------------------------------ detection


@dataclasses.dataclass
class Detected:
    naming: str
    weights: str  # file holding the tensors
    directory: str  # directory with config.json / norm_stats.json / tokenizer files
    container: str  # 'safetensors' | 'deepspeed'


def _weights_file(path: str) -> tuple[str, str]:
    if os.path.isfile(path):
        return path, ("deepspeed" if path.endswith((".pt", ".bin", ".pth")) else "safetensors")
    if not os.path.isdir(path):
        raise FileNotFoundError(f"{path}: no such file or directory")
    for name, kind in (
        ("mp_rank_00_model_states.pt", "deepspeed"),
        ("model.safetensors", "safetensors"),
        ("model.safetensors.index.json", "safetensors"),
    ):
        if os.path.exists(os.path.join(path, name)):
            return os.path.join(path, name), kind
    raise FileNotFoundError(
        f"{path}: no mp_rank_00_model_states.pt, model.safetensors or "
        f"model.safetensors.index.json (found: {sorted(os.listdir(path))[:20]})"
    )


def open_source(weights: str, container: str, trust_pickle: bool = False) -> TensorSource:
    return (
        DeepSpeedSource(weights, trust_pickle)
        if container == "deepspeed"
        else SafetensorsSource(weights)
    )


def detect_naming(keys: Sequence[str], where: str = "source") -> tuple[str, str]:
    """-> (naming, hf_prefix) from the key names."""
    ks = set(keys)
    has = lambda p: any(k.startswith(p) for k in ks)
    if has("model.embedder.") and has("model.action_head."):
        return "lerobot", ""
    if has("embedder.model.") or has("action_head."):
        return "reference", ""
    if has("model.backbone.pretrained."):
        return "da3", ""
    if has("vision_model.") and has("language_model.model."):
        return "internvl", ""
    if has("model.vision_tower."):
        return "internvl_hf", "model."
    if has("vision_tower."):
        return "internvl_hf", ""
    raise ValueError(
        f"{where}: cannot tell the checkpoint format from its keys (first keys: {sorted(ks)[:6]}); "
        f"pass --format one of {NAMINGS}"
    )


def detect(path: str, naming: str | None = None) -> Detected:
    weights, container = _weights_file(path)
    directory = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
    if naming is None:
        if container == "deepspeed":
            naming = "reference"
        else:
            naming = detect_naming(SafetensorsSource(weights).keys(), weights)[0]
    if naming not in NAMINGS:
        raise ValueError(f"unknown format {naming!r}; expected one of {NAMINGS}")
    return Detected(naming, weights, directory, container)


# --------------------------------------------------------------------------------- the table driver


def _placeholder(shape, dtype=np.uint8):
    return np.broadcast_to(np.zeros((), dtype), tuple(shape))


def expected_torch_shapes(rule: Rule, jax_shapes: Mapping[str, tuple]) -> list[tuple[int, ...]]:
    outs = rule.t.inv([_placeholder(jax_shapes[p]) for p in rule.jax])
    return [tuple(o.shape) for o in outs]


class ConversionError(ValueError):
    """All missing / unexpected / mis-shaped tensors of a conversion, in one message."""


@dataclasses.dataclass
class ImportResult:
    variables: dict  # {'params', 'buffers'} in cfg's layout, (CPU) jax arrays
    aside: dict[str, np.ndarray]  # source tensors kept for export (unused modules, lossy originals)
    torch_dtypes: dict[str, str]  # torch key -> dtype name as read
    key_order: dict[str, list[str]]  # naming -> source key order
    report: dict


def _fmt_shape(s):
    return "(" + ", ".join(map(str, s)) + (",)" if len(s) == 1 else ")")


def _allowed(patterns: Sequence[str], *names: str) -> bool:
    cands = []
    for n in names:
        cands += [n, n.split("/", 1)[1] if n.startswith(("params/", "buffers/")) else n]
    return any(fnmatch.fnmatchcase(c, p) for p in patterns for c in cands)


def from_torch(
    sources: Sequence[tuple[NameMap, TensorSource]],
    cfg,
    *,
    allow_missing: Sequence[str] = (),
    dtype=None,
    keep_unused: bool = True,
    seed: int = 0,
    allow_non_finite: bool = False,
) -> ImportResult:
    """Reads every source through its name map into evojax variables
    (strict; one error lists all problems).

    Leaves that no source provides and that match an `allow_missing` pattern
    (fnmatch on the evojax path with or without 'params/', or the torch name) get a fresh init from
    `seed`. Tensors are read one at a time; arrays keep the source dtype unless `dtype` is given. A
    tensor with NaN or inf values is a problem unless `allow_non_finite`; floating tensors whose
    dtype differs from the rest of their source (a float16 tensor in a float32 file) are kept as
    read and listed in report['warnings'].
    """
    shapes = evojax_shapes(cfg)
    jshapes = {k: v[0] for k, v in shapes.items()}
    flat: dict[str, np.ndarray] = {}
    provided_by: dict[str, str] = {}
    aside: dict[str, np.ndarray] = {}
    torch_dtypes: dict[str, str] = {}
    key_order: dict[str, list[str]] = {}
    problems: list[str] = []
    ignored_report: dict[str, list[str]] = {}
    fresh: list[str] = []
    warnings: list[str] = []
    reported: set[str] = set()  # evojax leaves whose torch tensors already have a listed problem
    want = np.dtype(dtype) if dtype is not None else None

    for nm, src in sources:
        keys = src.keys()
        key_order[nm.naming] = list(keys)
        used: set[str] = set()
        where = src.path
        for rule in nm.rules:
            missing_jax = [p for p in rule.jax if p not in shapes]
            if missing_jax:
                raise ConversionError(
                    f"internal: name map {nm.naming} names evojax leaves {missing_jax} that "
                    f"the config does not have"
                )
            exp = expected_torch_shapes(rule, jshapes)
            absent = [k for k in rule.torch if k not in src]
            if absent:
                if all(_allowed(allow_missing, p) for p in rule.jax) or all(
                    _allowed(allow_missing, k) for k in absent
                ):
                    continue  # filled by a fresh init below
                for k, s in zip(rule.torch, exp):
                    if k in absent:
                        problems.append(
                            f"missing     {k}: expected {_fmt_shape(s)}  (-> {', '.join(rule.jax)})"
                        )
                reported.update(rule.jax)
                continue
            bad = False
            for k, s in zip(rule.torch, exp):
                got = src.shape(k)
                if tuple(got) != tuple(s):
                    problems.append(
                        f"shape       {k}: checkpoint {_fmt_shape(got)} vs expected {_fmt_shape(s)}"
                    )
                    bad = True
                used.add(k)
            if bad:
                reported.update(rule.jax)
                continue
            arrs = [src.get(k) for k in rule.torch]
            for k, a in zip(rule.torch, arrs):
                torch_dtypes[k] = a.dtype.name
            bad_values = (
                []
                if allow_non_finite
                else [(k, d) for k, a in zip(rule.torch, arrs) if (d := non_finite(a))]
            )
            if bad_values:
                problems += [
                    f"non-finite  {k}: {d} (--allow-non-finite to convert anyway)"
                    for k, d in bad_values
                ]
                reported.update(rule.jax)
                continue
            if rule.t.lossy and keep_unused:
                for k, a in zip(rule.torch, arrs):
                    aside[k] = np.array(a)
            outs = rule.t.fwd(arrs)
            for p, o in zip(rule.jax, outs):
                if p in provided_by:
                    problems.append(f"duplicate   {p}: provided by {provided_by[p]} and {where}")
                o = np.ascontiguousarray(o if want is None else o.astype(want))
                # a jax array owning its memory (not a view into an mmap'd source, which can then be
                # closed before saving; orbax also copies less from jax arrays than from numpy)
                flat[p], provided_by[p] = (
                    jax.device_put(o.copy() if o.base is not None else o),
                    where,
                )
            del arrs, outs
        rest = [k for k in keys if k not in used]
        ign = [k for k in rest if matches(k, nm.ignored)]
        for k in rest:
            if k in ign:
                if keep_unused:
                    aside[k] = np.array(src.get(k))
                    torch_dtypes[k] = aside[k].dtype.name
                    if not allow_non_finite and (d := non_finite(aside[k])):
                        problems.append(
                            f"non-finite  {k}: {d} (--allow-non-finite to convert anyway)"
                        )
            else:
                problems.append(
                    f"unexpected  {k}: checkpoint {_fmt_shape(src.shape(k))} (not used by the "
                    f"{nm.naming} name map)"
                )
        if ign:
            ignored_report[where] = ign
        warnings += _dtype_outliers(where, {k: torch_dtypes[k] for k in keys if k in torch_dtypes})

    not_provided = [p for p in shapes if p not in flat and p not in reported]
    absent: dict[str, list[str]] = {}
    for p in not_provided:
        if _allowed(allow_missing, p):
            fresh.append(p)
        else:
            absent.setdefault("/".join(p.split("/")[:2]), []).append(p)
    for mod, paths in absent.items():
        if len(paths) == sum(1 for q in shapes if q.startswith(mod + "/")) and len(paths) > 1:
            problems.append(
                f"missing     {mod}/* ({len(paths)} tensors; no source provides this module; "
                f"--allow-missing '{mod.split('/')[1]}/*' to initialise it fresh)"
            )
        else:
            problems += [
                f"missing     {p}: expected {_fmt_shape(shapes[p][0])} (no source provides it; "
                "--allow-missing PATTERN to initialise it fresh)"
                for p in paths
            ]
    if problems:
        srcs = ", ".join(f"{s.path} [{nm.naming}]" for nm, s in sources)
        raise ConversionError(
            f"{len(problems)} problem(s) converting {srcs}:\n  " + "\n  ".join(problems)
        )
    if fresh:
        flat.update(_fresh_init(cfg, fresh, seed, want))
    variables = nest(flat, cfg)
    report = {
        "sources": [{"path": s.path, "format": nm.naming} for nm, s in sources],
        "tensors_read": len(torch_dtypes),
        "fresh": fresh,
        "ignored": ignored_report,
        "kept_aside": sorted(aside),
        "warnings": warnings,
    }
    return ImportResult(variables, aside, torch_dtypes, key_order, report)


def _dtype_outliers(where: str, dtypes: Mapping[str, str]) -> list[str]:
    """A warning naming the floating tensors of one source whose dtype is not the source's usual
    one."""
    floats = {k: d for k, d in dtypes.items() if is_floating(_np_dtype(d))}
    if not floats:
        return []
    names = sorted(set(floats.values()))
    usual = max(names, key=lambda d: sum(1 for v in floats.values() if v == d))
    odd = [f"{k} ({d})" for k, d in floats.items() if d != usual]
    if not odd:
        return []
    shown = ", ".join(odd[:8]) + (f", ... {len(odd) - 8} more" if len(odd) > 8 else "")
    return [
        f"{where}: {len(odd)} floating tensor(s) are not {usual} like the other "
        f"{len(floats) - len(odd)}: {shown}; kept as read (--dtype casts every tensor)"
    ]


def _np_dtype(name: str) -> np.dtype:
    import ml_dtypes

    return np.dtype(getattr(ml_dtypes, name)) if hasattr(ml_dtypes, name) else np.dtype(name)


def _fresh_init(cfg, paths: Sequence[str], seed: int, dtype) -> dict[str, np.ndarray]:
    """Random init of `paths`: each top-level module holding them is initialised alone (jitted)."""
    out: dict[str, np.ndarray] = {}
    for mod in sorted({p.split("/")[1] for p in paths}):
        want = tuple(p for p in paths if p.split("/")[1] == mod)
        ucfg = unrolled(cfg)
        sub = UNITS[mod].config(ucfg) if mod in UNITS else None
        fn, args = _module_init(ucfg if sub is None else _Key(ucfg, sub), mod, want)
        res = fn(jax.random.key(seed), *args)
        out.update({p: np.asarray(v if dtype is None else v.astype(dtype)) for p, v in res.items()})
    return out


class _Key:
    """Cache key: a config compared only by one sub-config (the module being initialised)."""

    def __init__(self, cfg, sub):
        self.cfg, self.sub = cfg, sub

    def __hash__(self):
        return hash(self.sub)

    def __eq__(self, other):
        return isinstance(other, _Key) and self.sub == other.sub


@functools.lru_cache(maxsize=16)
def _module_init(key, mod: str, want: tuple[str, ...]):
    """(jitted init of one EvoDepth submodule returning the `want` leaves, its dummy inputs)."""
    ucfg = key.cfg if isinstance(key, _Key) else key

    if mod not in UNITS:
        raise ValueError(f"cannot initialise {mod!r}: expected one of {sorted(UNITS)}")
    fn, args = UNITS[mod].init(ucfg)
    model = EvoDepth(ucfg)

    def init(key, *a):
        flat = traverse_util.flatten_dict(meta.unbox(model.init(key, *a, method=fn)), sep="/")
        return {p: flat[p] for p in want}

    return jax.jit(init), args


# aside keys of one naming as seen by another (the DA3 hub tensors inside the reference module dict)
_ASIDE_PREFIXES = {
    ("da3", "reference"): ("model.", REF_DA3),
    ("reference", "da3"): (REF_DA3, "model."),
}


def to_torch(
    variables,
    cfg,
    naming: str,
    *,
    aside: Mapping[str, np.ndarray] | None = None,
    aside_naming: Mapping[str, str] | None = None,
    torch_dtypes: Mapping[str, str] | None = None,
    key_order: Sequence[str] | None = None,
    dtype=None,
    hf_prefix: str = "model.",
    allow_non_finite: bool = False,
) -> tuple[dict, list[str]]:
    """evojax variables -> ({torch key: numpy array}, warnings) in `naming`'s layout.

    Leaves with NaN or inf values raise ConversionError (naming each) unless `allow_non_finite`.

    dtype per tensor: `dtype` if given, else the dtype it was read with (`torch_dtypes`), else the
    array's. Kept-aside tensors matching the target's unused-module patterns are emitted too (with
    `aside_naming` telling each aside key's own naming, translated where the prefixes differ).
    """
    aside = dict(aside or {})
    aside_naming = dict(aside_naming or {})
    torch_dtypes = dict(torch_dtypes or {})
    # translate aside keys into the target naming
    translated: dict[str, np.ndarray] = {}
    for k, v in aside.items():
        own = aside_naming.get(k, naming)
        if own != naming and (own, naming) in _ASIDE_PREFIXES:
            a, b = _ASIDE_PREFIXES[(own, naming)]
            if k.startswith(a):
                nk = b + k[len(a) :]
                translated[nk] = v
                if k in torch_dtypes:
                    torch_dtypes.setdefault(nk, torch_dtypes[k])
                continue
        if own == naming:
            translated[k] = v
    aside = translated

    idem_pos = None
    if cfg.use_depth and naming in ("reference", "da3"):
        pk = (
            REF_DA3_BACKBONE if naming == "reference" else "model.backbone.pretrained."
        ) + "pos_embed"
        idem_pos = PosEmbed(cfg.idem.grid).transform(
            original=aside.get(pk), src_grid=cfg.idem.pos_grid
        )
    nm = name_map(naming, cfg, hf_prefix=hf_prefix, pos_transform=idem_pos)
    flat = flatten(variables, cfg)
    if not allow_non_finite:
        bad = [f"non-finite  {p}: {d}" for p, v in flat.items() if (d := non_finite(v))]
        if bad:
            raise ConversionError(
                f"{len(bad)} evojax tensor(s) hold NaN or inf (--allow-non-finite to "
                "export anyway):\n  " + "\n  ".join(bad)
            )
    out: dict[str, np.ndarray] = {}
    warnings: list[str] = []
    missing = sorted({p for r in nm.rules for p in r.jax if p not in flat})
    if missing:
        raise ConversionError(
            f"variables lack {len(missing)} leaves needed for the {naming} layout: {missing[:12]}"
            + (" ..." if len(missing) > 12 else "")
        )
    for rule in nm.rules:
        outs = rule.t.inv([flat[p] for p in rule.jax])
        for k, o in zip(rule.torch, outs):
            out[k] = _cast(o, dtype or torch_dtypes.get(k))
    for k, v in aside.items():
        if k not in out and matches(k, nm.ignored):
            out[k] = _cast(v, dtype or torch_dtypes.get(k))
    if naming == "reference" and cfg.use_depth and not any(matches(k, nm.ignored) for k in out):
        warnings.append(
            "DA3 head / cam_enc / cam_dec tensors are not available (convert from a source "
            "that has them, keeping unused tensors); the reference's strict load_state_dict "
            "needs them"
        )
    if key_order:
        pos = {k: i for i, k in enumerate(key_order)}
        out = dict(sorted(out.items(), key=lambda kv: pos.get(kv[0], len(pos))))
    return out, warnings


def _cast(a, dtype) -> np.ndarray:
    a = np.asarray(a)
    if dtype is not None:
        dt = np.dtype(ml_dtypes.bfloat16) if str(dtype) in ("bfloat16", "bf16") else np.dtype(dtype)
        if a.dtype != dt:
            a = a.astype(dt)
    return np.ascontiguousarray(a)
