"""The evojax checkpoint directory (evojax/checkpoint.py) and the policy bundle read from it
(evojax/policy_bundle.py): checkpoints in the layout written so far load unchanged, a bad or
partial checkpoint fails naming the file and key, writes replace the directory atomically, every
field of the Checkpoint record round-trips, and checkpoint.py / params.py import no higher
package."""

import argparse
import json
import os
import pathlib
import re
import shutil

import numpy as np
import orbax.checkpoint as ocp
import pytest

from evojax import checkpoint as CK
from evojax.models.layers import ATTENTION_CHOICES
from evojax.policy_bundle import add_policy_args, load_policy
from evojax.testing.random_weights import example_norm_stats, random_variables, serving_tiny_config

SEQ = 64


class _Killed(BaseException):
    """Stands for the process being killed (not an Exception: nothing may catch it)."""


def _write_in_the_established_layout(path, cfg, variables, norm_stats, prompt_length=None):
    """A checkpoint directory as evojax has written them (convert and train.py's final/): every
    file and key spelled out here, independently of evojax.checkpoint's writer."""
    os.makedirs(path)
    ck = ocp.StandardCheckpointer()
    ck.save(os.path.join(path, "params"), variables)
    ck.wait_until_finished()
    with open(os.path.join(path, "model_config.json"), "w") as f:
        json.dump(
            {"format": "evojax.EvoDepthConfig", "version": 1, "config": CK.config_to_dict(cfg)},
            f,
            indent=1,
        )
    with open(os.path.join(path, "norm_stats.json"), "w") as f:
        json.dump(norm_stats, f, indent=1)
    tok = {"tokenizer": "OpenGVLab/InternVL3-1B"}
    if prompt_length is not None:
        tok["prompt_length"] = prompt_length
    with open(os.path.join(path, "tokenizer.json"), "w") as f:
        json.dump(tok, f)
    return path


@pytest.fixture(scope="module")
def model():
    cfg = serving_tiny_config(horizon=8, action_dim=4, state_dim=8)
    return cfg, random_variables(cfg, seed=1), example_norm_stats(8, 4, seed=2)


@pytest.fixture(scope="module")
def established(model, tmp_path_factory):
    """A checkpoint in the established layout, with the training prompt length recorded."""
    cfg, variables, stats = model
    return _write_in_the_established_layout(
        str(tmp_path_factory.mktemp("ckpt") / "ck"), cfg, variables, stats, SEQ
    )


def _flat(tree, prefix=""):
    if isinstance(tree, dict):
        return {k2: v for k, s in tree.items() for k2, v in _flat(s, f"{prefix}/{k}").items()}
    return {prefix: np.asarray(tree)}


def test_an_established_checkpoint_loads_as_a_policy_bundle(model, established):
    cfg, variables, stats = model
    bundle = load_policy(established)
    assert bundle.config == cfg.with_attention(None, None)  # --attention auto on a CPU
    assert bundle.attention == "xla"
    assert bundle.norm_stats == stats
    assert bundle.seq_len == bundle.prompt_builder.max_length == SEQ
    assert bundle.prompt_builder.num_views == cfg.backbone.max_views
    got, want = _flat(bundle.variables), _flat(variables)
    assert sorted(got) == sorted(want)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert load_policy(established, seq_len=96).seq_len == 96  # --seq-len overrides
    with pytest.raises(ValueError, match="needs a GPU"):
        load_policy(established, attention="cudnn")


def test_the_writer_keeps_the_established_layout(model, established, tmp_path):
    """save_checkpoint writes the same JSON files, byte for byte, and a params/ tree that reads
    back equal; a checkpoint without a prompt length takes training.json's, else 1024."""
    cfg, variables, stats = model
    new = CK.save_checkpoint(
        str(tmp_path / "new"), cfg, variables, norm_stats=stats, prompt_length=SEQ
    )
    assert sorted(os.listdir(new)) == sorted(os.listdir(established))
    for name in ("model_config.json", "norm_stats.json", "tokenizer.json"):
        written, kept = (pathlib.Path(d, name).read_bytes() for d in (new, established))
        assert written == kept, name
    old = _write_in_the_established_layout(str(tmp_path / "old"), cfg, variables, stats)
    assert load_policy(old).seq_len == CK.REFERENCE_PROMPT_LENGTH
    with open(os.path.join(old, "training.json"), "w") as f:
        json.dump({"step": 3, "config": {"data": {"seq_len": 48}}}, f)
    assert load_policy(old).seq_len == 48


def _copy(src, dst):
    shutil.copytree(src, dst)
    return str(dst)


def test_bad_or_partial_checkpoints_are_named(established, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such directory"):
        load_policy(str(tmp_path / "nowhere"))
    for missing in ("model_config.json", "params"):
        ck = _copy(established, tmp_path / f"no_{missing}")
        p = os.path.join(ck, missing)
        shutil.rmtree(p) if os.path.isdir(p) else os.remove(p)
        with pytest.raises(
            FileNotFoundError,
            match=re.escape(f"{ck}: not an evojax checkpoint (missing {missing})"),
        ):
            load_policy(ck)

    def broken(name, text):
        ck = _copy(established, tmp_path / f"bad_{len(os.listdir(tmp_path))}")
        with open(os.path.join(ck, name), "w") as f:
            f.write(text)
        return ck

    cases = [
        ("norm_stats.json", '{"a": {"observation.state"', "norm_stats.json: cannot read"),
        ("tokenizer.json", '{"tokenizer": ', "tokenizer.json: cannot read"),
        ("model_config.json", '{"format": ', "model_config.json: cannot read"),
        (
            "norm_stats.json",
            json.dumps({"a": {"observation.state": {"min": [0], "max": [1]}}}),
            "norm_stats.json: 'a' lacks 'action'",
        ),
        (
            "tokenizer.json",
            json.dumps({"prompt_length": "64"}),
            "tokenizer.json: the prompt length",
        ),
        ("tokenizer.json", json.dumps({"tokenizer": 3}), "tokenizer.json: key 'tokenizer'"),
        ("model_config.json", json.dumps({"config": {}}), "model_config.json: not an evojax model"),
        (
            "model_config.json",
            json.dumps({"format": "evojax.EvoDepthConfig", "version": 2, "config": {}}),
            "model_config.json: key 'version' = 2 unsupported",
        ),
        (
            "model_config.json",
            json.dumps({"format": "evojax.EvoDepthConfig", "version": 1, "config": {"bogus": 1}}),
            r"model_config.json: unknown EvoDepthConfig keys \['bogus'\]",
        ),
    ]
    for name, text, match in cases:
        with pytest.raises(ValueError, match=match):
            load_policy(broken(name, text))
    ck = _copy(established, tmp_path / "bad_params")
    for root, _, files in os.walk(os.path.join(ck, "params")):
        for fn in files:
            if fn != "_CHECKPOINT_METADATA":
                os.remove(os.path.join(root, fn))
    with pytest.raises(ValueError, match=re.escape(f"{ck}/params: cannot read")):
        load_policy(ck)


def test_load_variables_restores_into_a_target_and_names_mismatches(model, established, tmp_path):
    """The trainer's init_from: a checkpoint dir or a run's workdir (its final/), shapes checked."""
    import jax

    _, variables, _ = model
    target = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), variables)
    got = CK.load_variables(established, target)
    np.testing.assert_array_equal(
        _flat(got)["/params/sem/proj/kernel"], _flat(variables)["/params/sem/proj/kernel"]
    )
    workdir = tmp_path / "run"
    _copy(established, workdir / "final")
    assert sorted(_flat(CK.load_variables(str(workdir), target))) == sorted(_flat(variables))
    wrong = jax.tree_util.tree_map(lambda x: x, target)
    kernel = wrong["params"]["sem"]["proj"]["kernel"]
    wrong["params"]["sem"]["proj"]["kernel"] = jax.ShapeDtypeStruct(
        (kernel.shape[0] + 1, *kernel.shape[1:]), kernel.dtype
    )
    with pytest.raises(ValueError, match="shape: params/sem/proj/kernel checkpoint"):
        CK.load_variables(established, wrong)
    with pytest.raises(FileNotFoundError, match="final/params"):
        CK.load_variables(str(tmp_path / "nowhere"), target)


def test_directories_are_replaced_atomically(model, tmp_path):
    """A kill while the new directory is written keeps the previous one whole; a completed write
    replaces it; leftovers of a killed write are cleaned up by the next one."""

    def write(marker, die=False):
        def fn(path):
            with open(os.path.join(path, "params"), "w") as f:
                f.write(marker)
            if die:
                raise _Killed

        return fn

    final = str(tmp_path / "final")
    CK.replace_directory(final, write("one"))
    with pytest.raises(_Killed):
        CK.replace_directory(final, write("two", die=True))
    assert (tmp_path / "final" / "params").read_text() == "one"
    assert not list(tmp_path.glob(".final*"))
    os.makedirs(tmp_path / ".final.tmp-left-by-a-kill")
    CK.replace_directory(final, write("three"))
    assert (tmp_path / "final" / "params").read_text() == "three"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["final"]

    cfg, variables, stats = model
    ck = CK.save_checkpoint(
        str(tmp_path / "ck"), cfg, variables, norm_stats=stats, training={"step": 3}
    )
    assert '"step": 3' in (tmp_path / "ck" / "training.json").read_text()
    with pytest.raises(FileExistsError, match="overwrite"):
        CK.save_checkpoint(ck, cfg, variables)
    with pytest.raises(ValueError, match="lacks 'observation.state'"):  # before anything is written
        CK.save_checkpoint(ck, cfg, variables, norm_stats={"a": {}}, overwrite=True)
    assert (tmp_path / "ck" / "training.json").exists()


def test_eval_and_the_server_define_the_policy_flags_once():
    import eval as eval_cli
    from evojax.serving.__main__ import build_parser

    p = argparse.ArgumentParser()
    add_policy_args(p)
    shared = {a.dest: a for a in p._actions if a.dest != "help"}
    assert set(shared) == {"seq_len", "attention", "embodiment"}
    assert tuple(shared["attention"].choices) == ATTENTION_CHOICES
    serving = {a.dest: a for a in build_parser()._actions}
    for dest, a in shared.items():
        assert (serving[dest].option_strings, serving[dest].default, serving[dest].help) == (
            a.option_strings,
            a.default,
            a.help,
        )
    args = eval_cli.parse(["--seq-len", "48", "--attention", "xla", "--embodiment", "arm"])
    assert (args.seq_len, args.attention, args.embodiment) == (48, "xla", "arm")


def test_small_replicated_shards_are_saved_whole(tmp_path, monkeypatch):
    """A train-state checkpoint of arrays sharded over 4 devices and replicated over 2 is written
    without orbax's per-replica slices (a jitted slice per shard shape and device) while a slice
    would be under MIN_REPLICA_SLICE_BYTES, and restores exactly with its shardings; under a
    threshold below the slice size the same save slices."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from evojax.training.checkpoints import RunCheckpoints

    mesh = Mesh(np.array(jax.devices()[:8]).reshape(2, 4), ("data", "fsdp"))
    state = {
        "w": jax.device_put(  # 64 KiB: 16 KiB shards, two 8 KiB replica slices each
            np.arange(64 * 256, dtype=np.float32).reshape(64, 256),
            NamedSharding(mesh, PartitionSpec("fsdp")),
        ),
        "b": jax.device_put(np.ones(8, np.float32), NamedSharding(mesh, PartitionSpec())),
    }
    cuts = []
    cut = jax.lax.slice_in_dim
    monkeypatch.setattr(jax.lax, "slice_in_dim", lambda *a, **k: cuts.append(1) or cut(*a, **k))

    ck = RunCheckpoints(str(tmp_path / "default"), async_save=False)
    ck.save(1, state, {"n": 1})
    ck.wait()
    assert cuts == []
    restored, meta_, step = ck.restore(state)
    assert step == 1 and meta_ == {"n": 1}
    for k in state:
        np.testing.assert_array_equal(np.asarray(restored[k]), np.asarray(state[k]))
        assert restored[k].sharding.is_equivalent_to(state[k].sharding, state[k].ndim)
    ck.close()
    try:
        ck = RunCheckpoints(str(tmp_path / "sliced"), async_save=False)
        CK.register_array_handler(1024)  # the 8 KiB slices are above it: replica-parallel
        ck.save(1, state, {"n": 1})
        ck.close()
        assert len(cuts) >= 4
    finally:
        CK.register_array_handler()


def test_a_replaced_directory_gets_the_umask_mode(tmp_path):
    """final/ (and every directory save_checkpoint writes) is readable as the umask allows, not the
    0700 of a temporary directory."""
    import stat

    old = os.umask(0o022)
    try:
        CK.replace_directory(str(tmp_path / "final"), lambda d: os.mkdir(os.path.join(d, "params")))
        os.umask(0o027)
        CK.replace_directory(str(tmp_path / "other"), lambda d: None)
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "final").st_mode) == 0o755
    assert stat.S_IMODE(os.stat(tmp_path / "other").st_mode) == 0o750


def _every_field(cfg, variables, stats):
    """A Checkpoint with every field away from its default."""
    rng = np.random.default_rng(3)
    return CK.Checkpoint(
        cfg,
        variables,
        norm_stats=stats,
        tokenizer="/models/InternVL3-1B",
        prompt_length=SEQ,
        training={"step": 3, "stage": "stage1", "config": {"data": {"seq_len": 48}}},
        conversion={"sources": [{"path": "/x/model.safetensors", "format": "lerobot"}]},
        aside={"model.head.w": rng.standard_normal((3, 2)).astype(np.float32)},
        source_configs={"lerobot": b'{"type": "evo1"}\n'},
        deepspeed_meta={"global_steps": 7, "ds_version": "0.0.0"},
    )


def test_a_checkpoint_round_trips_every_field(model, tmp_path):
    """Checkpoint.save then Checkpoint.load(extras=True) gives back every field; a plain load
    leaves the export fields at their defaults."""
    import dataclasses

    cfg, variables, stats = model
    ck = _every_field(cfg, variables, stats)
    for f in dataclasses.fields(CK.Checkpoint):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        assert getattr(ck, f.name) is not default and getattr(ck, f.name) != {}, f.name
    path = ck.save(str(tmp_path / "ck"))
    got = CK.Checkpoint.load(path, extras=True)
    arrays = {"variables": _flat, "aside": lambda d: {k: np.asarray(v) for k, v in d.items()}}
    for f in dataclasses.fields(CK.Checkpoint):
        a, b = getattr(got, f.name), getattr(ck, f.name)
        if f.name in arrays:
            a, b = arrays[f.name](a), arrays[f.name](b)
            assert sorted(a) == sorted(b), f.name
            for k in b:
                assert a[k].dtype == b[k].dtype, (f.name, k)
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{f.name} {k}")
        else:
            assert a == b, f.name
    assert got.seq_len == SEQ
    plain = CK.Checkpoint.load(path)
    assert (plain.conversion, plain.aside, plain.source_configs) == ({}, {}, {})
    assert plain.deepspeed_meta is None and plain.training == ck.training
    assert CK.Checkpoint(cfg, variables).seq_len == CK.REFERENCE_PROMPT_LENGTH
    assert CK.Checkpoint(cfg, variables, training=ck.training).seq_len == 48


def _evojax_imports(path):
    """Every evojax module `path` imports, at the top or inside a function."""
    import ast

    tree = ast.parse(pathlib.Path(path).read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return {n for n in names if n == "evojax" or n.startswith("evojax.")}


def test_checkpoint_and_params_import_nothing_above_them():
    """checkpoint.py and params.py sit below convert/, training/, serving/ and evaluation/: neither
    imports them, directly (any import statement) or through what they import."""
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    above = ("evojax.convert", "evojax.training", "evojax.serving", "evojax.evaluation")
    above += ("evojax.policy_bundle",)
    for name in ("checkpoint.py", "params.py"):
        bad = [m for m in _evojax_imports(root / "evojax" / name) if m.startswith(above)]
        assert not bad, (name, bad)
    params_imports = _evojax_imports(root / "evojax" / "params.py")
    assert all(m.startswith("evojax.models") for m in params_imports), params_imports
    code = (
        "import sys, evojax.checkpoint, evojax.params\n"
        "print(' '.join(m for m in sys.modules if m.startswith('evojax')))\n"
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(root)}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    loaded = p.stdout.split()
    assert "evojax.checkpoint" in loaded
    assert not [m for m in loaded if m.startswith(above)], loaded
