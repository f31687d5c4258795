"""The evojax checkpoint directory: its files and keys, written atomically, read with errors that
name the file and key.

Layout of DIR (the names are the constants below):
  params/                  orbax (StandardCheckpointer) tree {'params': ..., 'buffers': ...}
  model_config.json        {"format": "evojax.EvoDepthConfig", "version": 1, "config": {...}}
                           (dtypes by name)
  norm_stats.json          optional: {arm: {"observation.state": {"min", "max"}, "action": {...}}}
  tokenizer.json           {"tokenizer": <local dir or hub name>, "prompt_length": L} (a reference
                           only; nothing is fetched; L = the padded prompt length the weights were
                           trained with; absent: training.json's data.seq_len, else the reference's
                           1024)
  training.json            optional (train.py's WORKDIR/final): {"step", "stage", "config": the
                           training config}
  conversion.json          optional: source formats, torch dtypes and key order, report (for exact
                           export)
  torch_aside.safetensors  optional: source tensors evojax does not use (DA3 head/cam, original
                           pos_embed ...)
  source_config.<fmt>.json optional: each source's config.json, byte for byte (<fmt> = its naming)
  deepspeed_meta.pt        optional: the DeepSpeed file's top-level entries other than 'module'

Writers: `save_checkpoint` (every field, the directory replaced atomically). Readers:
`load_checkpoint` (config, numpy variables, norm stats), `load_variables` (variables restored into a
target layout: the trainer's `init_from`), `prompt_length`, `tokenizer_reference`, `load_extras`.
`evojax.policy_bundle.load_policy` turns a directory into what a policy needs.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import secrets
import shutil
import tempfile
import typing
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax.core import meta
from orbax.checkpoint._src.metadata import array_metadata_store

from evojax.convert import formats
from evojax.data.normalize import validate_norm_stats
from evojax.models.evo_depth import EvoDepthConfig

PARAMS = "params"
MODEL_CONFIG = "model_config.json"
NORM_STATS = "norm_stats.json"
TOKENIZER = "tokenizer.json"
TRAINING = "training.json"
CONVERSION = "conversion.json"
TORCH_ASIDE = "torch_aside.safetensors"
SOURCE_CONFIG_PREFIX, SOURCE_CONFIG_SUFFIX = "source_config.", ".json"
DEEPSPEED_META = "deepspeed_meta.pt"
FINAL = "final"  # a training run's workdir keeps its exported checkpoint here

# Orbax writes a shard held by R devices (replicas) as R slices, one per replica, each cut by a
# jitted slice compiled per shard shape and device: hundreds of compiles at a sharded train state's
# first save (10 of the 20 s of a 4-step tiny run on 8 CPU devices) to split writes of a few MB.
# A shard whose per-replica slice would be smaller than this is written whole by one replica.
MIN_REPLICA_SLICE_BYTES = 16 * 2**20


def register_array_handler(min_replica_slice_bytes: int = MIN_REPLICA_SLICE_BYTES) -> None:
    """Makes orbax save jax.Arrays (process-wide) with orbax's default handler settings, except that
    shards are split across replicas only into slices of at least `min_replica_slice_bytes`."""
    ocp.type_handlers.register_type_handler(
        jax.Array,
        ocp.type_handlers.ArrayHandler(
            array_metadata_store=array_metadata_store.Store(),
            min_slice_bytes_for_replica_parallel=min_replica_slice_bytes,
        ),
        override=True,
    )


CONFIG_FORMAT = "evojax.EvoDepthConfig"
CONFIG_VERSION = 1
DEFAULT_TOKENIZER = "OpenGVLab/InternVL3-1B"  # tokenizer.json's "tokenizer" when none is known
REFERENCE_PROMPT_LENGTH = 1024  # the prompt length of a checkpoint that records none


# ------------------------------------------------------------------------------------ config JSON


def config_to_dict(cfg) -> dict:
    """Nested dataclass -> JSON-able dict; dtype fields as names ('float32', 'bfloat16')."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = config_to_dict(v)
        elif f.name.endswith("dtype"):
            out[f.name] = jnp.dtype(v).name
        else:
            out[f.name] = v
    return out


def config_from_dict(d: Mapping[str, Any], cls=None, where: str = MODEL_CONFIG):
    """Inverse of `config_to_dict`; unknown keys raise (naming the key), absent keys take
    defaults."""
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
    """`cfg` as a model_config.json at `path`."""
    _write_json(
        path, {"format": CONFIG_FORMAT, "version": CONFIG_VERSION, "config": config_to_dict(cfg)}
    )


def load_config(path: str):
    """A model_config.json -> EvoDepthConfig; a file of another format or version raises, naming
    the file and the key."""
    d = _read_json(path)
    if not isinstance(d, dict) or d.get("format") != CONFIG_FORMAT or "config" not in d:
        raise ValueError(
            f"{path}: not an evojax model config (expected key 'format' = {CONFIG_FORMAT!r} "
            "and 'config')"
        )
    if d.get("version") != CONFIG_VERSION:
        raise ValueError(
            f"{path}: key 'version' = {d.get('version')!r} unsupported (this evojax reads "
            f"{CONFIG_VERSION})"
        )
    if not isinstance(d["config"], Mapping):
        raise ValueError(f"{path}: key 'config' must be an object")
    return config_from_dict(d["config"], where=path)


# ------------------------------------------------------------------------------------ JSON files


def _read_json(path: str):
    with formats.reading(path), open(path) as f:
        return json.load(f)


def _write_json(path: str, value, indent: int | None = 1) -> None:
    with open(path, "w") as f:
        json.dump(value, f, indent=indent)


def _optional_json(directory: str, name: str, kind: type = dict):
    """DIR/name parsed (None when absent); a value of another JSON type raises, naming the file."""
    path = os.path.join(directory, name)
    if not os.path.exists(path):
        return None
    value = _read_json(path)
    if not isinstance(value, kind):
        raise ValueError(f"{path}: expected a JSON {kind.__name__}, got {type(value).__name__}")
    return value


# ------------------------------------------------------------------------------------ writing


def _new_directory(parent: str, prefix: str) -> str:
    """A new directory parent/prefix<random> created with mode 0777 less the umask, as any
    directory the user makes (tempfile.mkdtemp's is 0700, which other users could not read)."""
    while True:
        path = os.path.join(parent, prefix + secrets.token_hex(4))
        try:
            os.mkdir(path)
            return path
        except FileExistsError:
            continue


def replace_directory(path: str, write: Callable[[str], Any]) -> str:
    """Directory `path` replaced atomically: `write(tmp)` fills a new directory beside it, which is
    then renamed into place, so a process killed meanwhile leaves the previous complete directory
    (or none). Leftovers of a write that was killed are removed first. Returns the absolute path."""
    path = os.path.abspath(path)
    parent, name = os.path.split(path)
    os.makedirs(parent, exist_ok=True)
    for kind in ("tmp", "old"):
        for stale in glob.glob(os.path.join(parent, f".{glob.escape(name)}.{kind}-*")):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = _new_directory(parent, f".{name}.tmp-")  # renamed to `path`: the umask's mode, not 0700
    old = None
    try:
        write(tmp)
        if os.path.exists(path):
            old = tempfile.mkdtemp(prefix=f".{name}.old-", dir=parent)
            os.rename(path, os.path.join(old, name))
        os.rename(tmp, path)
    except BaseException:
        if old is not None and not os.path.exists(path):  # put the previous directory back
            os.rename(os.path.join(old, name), path)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return path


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
    training: Mapping | None = None,
) -> str:
    """Writes DIR (see the module doc) atomically; returns its absolute path.

    `variables` = {'params', 'buffers'} (boxed or not; numpy or jax); `prompt_length`: the prompt
    length (tokens) of training, which evaluation and serving must reuse (the action expert attends
    to every context token, padding included); `training`: train.py's record (training.json)."""
    path = os.path.abspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists (pass overwrite=True / --overwrite)")
    tree = meta.unbox(variables)
    if not isinstance(tree, Mapping) or set(tree) - {"params", "buffers"} or "params" not in tree:
        raise ValueError(
            f"variables: expected collections {{'params', 'buffers'}}, got "
            f"{sorted(tree) if isinstance(tree, Mapping) else type(tree).__name__}"
        )
    if prompt_length is not None and not (
        isinstance(prompt_length, (int, np.integer))
        and not isinstance(prompt_length, bool)
        and prompt_length > 0
    ):
        raise ValueError(f"prompt_length: expected a positive int, got {prompt_length!r}")
    if norm_stats is not None:
        norm_stats = validate_norm_stats(norm_stats, NORM_STATS)
    extras = extras or Extras()

    def write(directory: str) -> None:
        _write_params(os.path.join(directory, PARAMS), tree)
        save_config(os.path.join(directory, MODEL_CONFIG), cfg)
        if norm_stats is not None:
            _write_json(os.path.join(directory, NORM_STATS), norm_stats)
        tok = {"tokenizer": tokenizer or extras.tokenizer or DEFAULT_TOKENIZER}
        if prompt_length is not None:
            tok["prompt_length"] = int(prompt_length)
        _write_json(os.path.join(directory, TOKENIZER), tok, indent=None)
        if training is not None:
            with open(os.path.join(directory, TRAINING), "w") as f:
                json.dump(training, f, indent=2, default=str)
        _write_extras(directory, extras)

    return replace_directory(path, write)


def _write_params(path: str, tree) -> None:
    # orbax saves jax arrays with less host copying; with several JAX processes it accepts only
    # global jax arrays, and host (numpy) arrays are written as they are
    if jax.process_count() == 1:
        tree = jax.tree_util.tree_map(jax.device_put, tree)
    # the caller's host arrays, written by this process alone (of several JAX processes, process 0)
    register_array_handler()
    ck = ocp.StandardCheckpointer(
        multiprocessing_options=ocp.options.MultiprocessingOptions(
            primary_host=jax.process_index(), active_processes={jax.process_index()}
        )
    )
    ck.save(path, tree)
    ck.wait_until_finished()


def _write_extras(directory: str, extras: Extras) -> None:
    if extras.conversion:
        _write_json(os.path.join(directory, CONVERSION), extras.conversion)
    if extras.aside:
        from safetensors.numpy import save_file

        save_file(
            {k: np.ascontiguousarray(v) for k, v in extras.aside.items()},
            os.path.join(directory, TORCH_ASIDE),
        )
    for naming, raw in extras.source_configs.items():
        name = f"{SOURCE_CONFIG_PREFIX}{naming}{SOURCE_CONFIG_SUFFIX}"
        with open(os.path.join(directory, name), "wb") as f:
            f.write(raw)
    if extras.deepspeed_meta is not None:
        formats._torch().save(extras.deepspeed_meta, os.path.join(directory, DEEPSPEED_META))


# ------------------------------------------------------------------------------------ reading


def _require(path: str, *names: str) -> str:
    """The absolute checkpoint directory; FileNotFoundError naming the first missing entry."""
    path = os.path.abspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"{path}: not an evojax checkpoint (no such directory)")
    for name in names:
        if not os.path.exists(os.path.join(path, name)):
            raise FileNotFoundError(f"{path}: not an evojax checkpoint (missing {name})")
    return path


def resolve(path: str) -> str:
    """A checkpoint directory (holding params/) as is, or a run's workdir as its final/."""
    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, PARAMS)):
        return path
    if os.path.isdir(os.path.join(path, FINAL, PARAMS)):
        return os.path.join(path, FINAL)
    raise FileNotFoundError(
        f"{path}: not an evojax checkpoint: neither {path}/{PARAMS} nor {path}/{FINAL}/{PARAMS} "
        "exists"
    )


def _restore(params_dir: str, abstract=None):
    if abstract is not None or jax.process_count() == 1:
        with formats.reading(params_dir), ocp.StandardCheckpointer() as ck:
            return (
                ck.restore(params_dir, abstract) if abstract is not None else ck.restore(params_dir)
            )
    # One of several JAX processes, no target layout (load_checkpoint: host arrays on every
    # process): the stored shardings name the devices of the run that wrote the checkpoint, not
    # this group's, so each process reads every array onto its own first device, by itself.
    alone = ocp.StandardCheckpointer(
        multiprocessing_options=ocp.options.MultiprocessingOptions(
            primary_host=jax.process_index(), active_processes={jax.process_index()}
        )
    )
    with formats.reading(params_dir), alone as ck:
        stored = ck.metadata(params_dir)
        one = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        target = jax.tree_util.tree_map(
            lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=one),
            getattr(stored, "item_metadata", stored),
        )
        return ck.restore(params_dir, target)


def _to_numpy(tree):
    if isinstance(tree, Mapping):
        return {k: _to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)


def load_checkpoint(path: str):
    """-> (EvoDepthConfig, variables {'params', 'buffers'} as numpy arrays, norm_stats or None).

    The variables are checked against the config's shapes (every mismatch named)."""
    path = _require(path, MODEL_CONFIG, PARAMS)
    cfg = load_config(os.path.join(path, MODEL_CONFIG))
    stats = load_norm_stats(path)
    variables = _to_numpy(_restore(os.path.join(path, PARAMS)))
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
        raise ValueError(f"{path}: params do not match {MODEL_CONFIG}:\n  " + "\n  ".join(problems))
    return cfg, variables, stats


def _shapes(tree) -> dict[str, tuple]:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    name = lambda k: str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k))))
    return {"/".join(map(name, p)): tuple(np.shape(x)) for p, x in flat}


def load_variables(path: str, target: Any) -> dict:
    """Variables of the checkpoint `path` (a directory, or a run's workdir: its final/) restored
    into the layout of `target` (arrays or ShapeDtypeStructs, with shardings), every path and
    shape checked first."""
    directory = resolve(path)
    params_dir = os.path.join(directory, PARAMS)
    with formats.reading(params_dir), ocp.StandardCheckpointer() as ck:
        stored_meta = ck.metadata(params_dir)
    stored = _shapes(getattr(stored_meta, "item_metadata", stored_meta))
    wanted = _shapes(target)
    missing = sorted(set(wanted) - set(stored))
    extra = sorted(set(stored) - set(wanted))
    wrong = sorted(k for k in set(wanted) & set(stored) if wanted[k] != stored[k])
    if missing or extra or wrong:
        lines = [f"{params_dir}: do not match the model"]
        lines += [f"  missing: {k} {wanted[k]}" for k in missing[:20]]
        lines += [f"  unexpected: {k} {stored[k]}" for k in extra[:20]]
        lines += [f"  shape: {k} checkpoint {stored[k]} vs model {wanted[k]}" for k in wrong[:20]]
        raise ValueError("\n".join(lines))
    return _restore(params_dir, jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target))


def load_norm_stats(path: str) -> dict | None:
    """DIR's norm_stats.json (JSON values, as stored), None when absent."""
    stats = _optional_json(path, NORM_STATS)
    return None if stats is None else validate_norm_stats(stats, os.path.join(path, NORM_STATS))


def tokenizer_reference(path: str) -> str | None:
    """tokenizer.json's "tokenizer" (a local directory or a hub name), None when absent."""
    tok = _optional_json(os.path.abspath(path), TOKENIZER)
    ref = None if tok is None else tok.get("tokenizer")
    if ref is not None and not isinstance(ref, str):
        raise ValueError(f"{os.path.join(path, TOKENIZER)}: key 'tokenizer' must be a string")
    return ref


def prompt_length(path: str) -> int:
    """The prompt length DIR's weights were trained with: tokenizer.json's `prompt_length`, else
    the training config train.py stored beside it (training.json, data.seq_len), else the
    reference's 1024."""
    path = os.path.abspath(path)
    n, where = REFERENCE_PROMPT_LENGTH, None
    tok = _optional_json(path, TOKENIZER)
    if tok is not None and "prompt_length" in tok:
        n, where = tok["prompt_length"], (os.path.join(path, TOKENIZER), "prompt_length")
    training = _optional_json(path, TRAINING) if where is None else None
    if training is not None:
        data = training.get("config") if isinstance(training.get("config"), dict) else {}
        data = data.get("data") if isinstance(data.get("data"), dict) else {}
        if data.get("seq_len") is not None:
            n, where = data["seq_len"], (os.path.join(path, TRAINING), "config.data.seq_len")
    if not (isinstance(n, int) and not isinstance(n, bool) and n > 0):
        raise ValueError(
            f"{where[0]}: the prompt length must be a positive int (key {where[1]!r}), got {n!r}"
        )
    return n


def load_extras(path: str, trust_pickle: bool = False) -> Extras:
    """The round-trip extras of a checkpoint directory (empty where absent).

    `deepspeed_meta.pt` is read with `torch.load(weights_only=True)`; only the caller's
    `trust_pickle` (the command line's --trust-pickle) allows full unpickling, never anything in
    the directory."""
    ex = Extras()
    p = lambda n: os.path.join(path, n)
    ex.conversion = _optional_json(path, CONVERSION) or {}
    if os.path.exists(p(TORCH_ASIDE)):
        from safetensors.numpy import load_file

        with formats.reading(p(TORCH_ASIDE)):
            ex.aside = load_file(p(TORCH_ASIDE))
    for fn in sorted(os.listdir(path)):
        if fn.startswith(SOURCE_CONFIG_PREFIX) and fn.endswith(SOURCE_CONFIG_SUFFIX):
            with open(p(fn), "rb") as f:
                ex.source_configs[fn[len(SOURCE_CONFIG_PREFIX) : -len(SOURCE_CONFIG_SUFFIX)]] = (
                    f.read()
                )
    if os.path.exists(p(DEEPSPEED_META)):
        torch = formats._torch()
        try:
            ex.deepspeed_meta = torch.load(p(DEEPSPEED_META), weights_only=not trust_pickle)
        except Exception as e:
            raise ValueError(
                f"{p(DEEPSPEED_META)}: torch.load(weights_only={not trust_pickle}) "
                f"failed ({type(e).__name__}: {str(e)[:300]}); it holds objects other than "
                "tensors and plain containers: if you trust this checkpoint, pass "
                "--trust-pickle"
            ) from e
    ex.tokenizer = tokenizer_reference(path)
    return ex
