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

`Checkpoint` is DIR as a record, one field per file or key: config (model_config.json), variables
(params/), norm_stats, tokenizer and prompt_length (tokenizer.json), training, and the fields an
exact export needs: conversion, aside (torch_aside.safetensors), source_configs, deepspeed_meta.
`Checkpoint.save` (every field, the directory replaced atomically) and `Checkpoint.load` are the one
home of this layout; `save_checkpoint` / `load_checkpoint` are shorthands for them. Other readers:
`load_variables` (variables restored into a target layout: the trainer's `init_from`),
`load_norm_stats` (norm_stats.json alone), `resolve` (a run's workdir as its final/).
`evojax.policy_bundle` turns a record into what a policy needs.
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

from evojax import params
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
    with params.reading(path), open(path) as f:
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


# ------------------------------------------------------------------------------------ the record


@dataclasses.dataclass(frozen=True, eq=False)
class Checkpoint:
    """One checkpoint directory in memory: every field is one file or key of DIR (module doc).

    `variables` {'params', 'buffers'} (boxed or not, numpy or jax; numpy when loaded);
    `norm_stats` {embodiment: ...} or None; `tokenizer` a local directory or hub name (None: not
    known, saved as DEFAULT_TOKENIZER); `prompt_length` the prompt length (tokens) of training,
    which evaluation and serving must reuse (the action expert attends to every context token,
    padding included; None: not recorded, see `seq_len`); `training` train.py's record. The rest is
    what an exact export back to PyTorch needs, read only by `load(..., extras=True)`:
    `conversion` (source formats, torch dtypes and key order, report), `aside` (source tensors
    evojax does not use), `source_configs` ({naming: config.json bytes}), `deepspeed_meta`."""

    config: EvoDepthConfig
    variables: Mapping = dataclasses.field(repr=False)
    norm_stats: Mapping | None = None
    tokenizer: str | None = None
    prompt_length: int | None = None
    training: Mapping | None = None
    conversion: Mapping = dataclasses.field(default_factory=dict)
    aside: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict, repr=False)
    source_configs: Mapping[str, bytes] = dataclasses.field(default_factory=dict, repr=False)
    deepspeed_meta: Mapping | None = dataclasses.field(default=None, repr=False)

    @property
    def seq_len(self) -> int:
        """The prompt length the weights were trained with: `prompt_length`, else the training
        config's data.seq_len (`training`), else the reference's 1024."""
        if self.prompt_length is not None:
            return int(self.prompt_length)
        n = _training_seq_len(self.training)
        return REFERENCE_PROMPT_LENGTH if n is None else n

    def save(self, path: str, *, overwrite: bool = False) -> str:
        """Writes DIR atomically (every field checked before anything is written); returns its
        absolute path."""
        path = os.path.abspath(path)
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"{path} exists (pass overwrite=True / --overwrite)")
        tree = meta.unbox(self.variables)
        if (
            not isinstance(tree, Mapping)
            or set(tree) - {"params", "buffers"}
            or "params" not in tree
        ):
            raise ValueError(
                f"variables: expected collections {{'params', 'buffers'}}, got "
                f"{sorted(tree) if isinstance(tree, Mapping) else type(tree).__name__}"
            )
        if self.prompt_length is not None and not _positive_int(self.prompt_length):
            raise ValueError(f"prompt_length: expected a positive int, got {self.prompt_length!r}")
        norm_stats = self.norm_stats
        if norm_stats is not None:
            norm_stats = validate_norm_stats(norm_stats, NORM_STATS)

        def write(directory: str) -> None:
            at = lambda name: os.path.join(directory, name)
            _write_params(at(PARAMS), tree)
            save_config(at(MODEL_CONFIG), self.config)
            if norm_stats is not None:
                _write_json(at(NORM_STATS), norm_stats)
            tok = {"tokenizer": self.tokenizer or DEFAULT_TOKENIZER}
            if self.prompt_length is not None:
                tok["prompt_length"] = int(self.prompt_length)
            _write_json(at(TOKENIZER), tok, indent=None)
            if self.training is not None:
                with open(at(TRAINING), "w") as f:
                    json.dump(self.training, f, indent=2, default=str)
            if self.conversion:
                _write_json(at(CONVERSION), self.conversion)
            if self.aside:
                from safetensors.numpy import save_file

                save_file(
                    {k: np.ascontiguousarray(v) for k, v in self.aside.items()}, at(TORCH_ASIDE)
                )
            for naming, raw in self.source_configs.items():
                with open(at(f"{SOURCE_CONFIG_PREFIX}{naming}{SOURCE_CONFIG_SUFFIX}"), "wb") as f:
                    f.write(raw)
            if self.deepspeed_meta is not None:
                params.import_torch().save(self.deepspeed_meta, at(DEEPSPEED_META))

        return replace_directory(path, write)

    @classmethod
    def load(cls, path: str, *, extras: bool = False, trust_pickle: bool = False) -> Checkpoint:
        """The checkpoint directory `path`; the variables are checked against the config's shapes
        (every mismatch named). With `extras` the export fields too (absent files: empty):
        `deepspeed_meta.pt` is read with `torch.load(weights_only=True)`; only the caller's
        `trust_pickle` (the command line's --trust-pickle) allows full unpickling, never anything
        in the directory."""
        path = _require(path, MODEL_CONFIG, PARAMS)
        at = lambda name: os.path.join(path, name)
        config = load_config(at(MODEL_CONFIG))
        fields: dict[str, Any] = {"norm_stats": load_norm_stats(path)}
        tok = _optional_json(path, TOKENIZER) or {}
        fields["tokenizer"] = tok.get("tokenizer")
        if fields["tokenizer"] is not None and not isinstance(fields["tokenizer"], str):
            raise ValueError(f"{at(TOKENIZER)}: key 'tokenizer' must be a string")
        fields["training"] = _optional_json(path, TRAINING)
        if "prompt_length" in tok:
            fields["prompt_length"] = tok["prompt_length"]
            _check_prompt_length(tok["prompt_length"], at(TOKENIZER), "prompt_length")
        elif (n := _training_seq_len(fields["training"])) is not None:
            _check_prompt_length(n, at(TRAINING), "config.data.seq_len")
        variables = _to_numpy(_restore(at(PARAMS)))
        _check_shapes(path, config, variables)
        if extras:
            fields.update(_read_extras(path, trust_pickle))
        return cls(config, variables, **fields)


def _positive_int(n) -> bool:
    return isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0


def _check_prompt_length(n, path: str, key: str) -> None:
    if not (isinstance(n, int) and _positive_int(n)):
        raise ValueError(
            f"{path}: the prompt length must be a positive int (key {key!r}), got {n!r}"
        )


def _training_seq_len(training):
    """training.json's config.data.seq_len, None where any level is absent."""
    config = training.get("config") if isinstance(training, Mapping) else None
    data = config.get("data") if isinstance(config, Mapping) else None
    return data.get("seq_len") if isinstance(data, Mapping) else None


def save_checkpoint(path: str, cfg, variables, *, overwrite: bool = False, **fields) -> str:
    """`Checkpoint(cfg, variables, **fields).save(path, overwrite=overwrite)`."""
    return Checkpoint(cfg, variables, **fields).save(path, overwrite=overwrite)


def load_checkpoint(path: str):
    """-> (EvoDepthConfig, variables {'params', 'buffers'} as numpy arrays, norm_stats or None) of
    `Checkpoint.load(path)`."""
    ck = Checkpoint.load(path)
    return ck.config, ck.variables, ck.norm_stats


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
        with params.reading(params_dir), ocp.StandardCheckpointer() as ck:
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
    with params.reading(params_dir), alone as ck:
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
    with params.reading(params_dir), ocp.StandardCheckpointer() as ck:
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


def _check_shapes(path: str, cfg, variables) -> None:
    want = params.evojax_shapes(cfg)
    got = {k: v.shape for k, v in params.flatten(variables, cfg).items()}
    problems = [f"missing {k} {want[k][0]}" for k in want if k not in got]
    problems += [f"unexpected {k} {got[k]}" for k in got if k not in want]
    problems += [
        f"shape {k}: checkpoint {got[k]} vs config {want[k][0]}"
        for k in want
        if k in got and tuple(got[k]) != tuple(want[k][0])
    ]
    if problems:
        raise ValueError(f"{path}: params do not match {MODEL_CONFIG}:\n  " + "\n  ".join(problems))


def _read_extras(path: str, trust_pickle: bool) -> dict[str, Any]:
    """The export fields of DIR (`Checkpoint.load(..., extras=True)`)."""
    at = lambda name: os.path.join(path, name)
    out: dict[str, Any] = {"conversion": _optional_json(path, CONVERSION) or {}}
    if os.path.exists(at(TORCH_ASIDE)):
        from safetensors.numpy import load_file

        with params.reading(at(TORCH_ASIDE)):
            out["aside"] = load_file(at(TORCH_ASIDE))
    out["source_configs"] = {}
    for fn in sorted(os.listdir(path)):
        if fn.startswith(SOURCE_CONFIG_PREFIX) and fn.endswith(SOURCE_CONFIG_SUFFIX):
            with open(at(fn), "rb") as f:
                naming = fn[len(SOURCE_CONFIG_PREFIX) : -len(SOURCE_CONFIG_SUFFIX)]
                out["source_configs"][naming] = f.read()
    if os.path.exists(at(DEEPSPEED_META)):
        torch = params.import_torch()
        try:
            out["deepspeed_meta"] = torch.load(at(DEEPSPEED_META), weights_only=not trust_pickle)
        except Exception as e:
            raise ValueError(
                f"{at(DEEPSPEED_META)}: torch.load(weights_only={not trust_pickle}) "
                f"failed ({type(e).__name__}: {str(e)[:300]}); it holds objects other than "
                "tensors and plain containers: if you trust this checkpoint, pass "
                "--trust-pickle"
            ) from e
    return out
