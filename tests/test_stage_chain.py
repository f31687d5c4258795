"""The paper's stage chain on MJX demonstrations (configs/sim_stage1..3.py): the freeze tables of a
random-init LLM, and stage 1 (from pretrained towers, init_towers) -> stage 2 -> stage 3 at the
tiny preset, each a Trainer of its sim_stage config (in this process, as train.py builds it: the
config's checks, then Trainer(config).run()) from the previous stage's final/ on disk. train.py's
command line itself is tests/test_training.py's test_cli_stage1_then_stage2."""

import os
import sys

import jax
import numpy as np
import pytest

from evojax.checkpoint import load_checkpoint, save_checkpoint
from evojax.training import freeze

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIZE, SEQ = 56, 64  # the tiny preset's image size (no resize); press_button's prompt fits 64 tokens
# the sim_stage configs scaled to the tiny preset, 2 steps a stage (the first update has lr 0)
OVERRIDES = {
    "model.preset": "tiny",
    "model.dtype": "float32",
    "model.dropout": 0.0,
    "batch_size": 8,
    "num_steps": 2,
    "warmup_steps": 1,
    "data.seq_len": SEQ,
    "progress": False,
    "log_every": 1,
    "mesh_shape": (1, 1, 1),
}


def sim_config(stage: int):
    sys.path.insert(0, ROOT)
    import importlib

    return importlib.import_module(f"configs.sim_stage{stage}").get_config()


def flat(params) -> dict[str, np.ndarray]:
    return {
        freeze.path_str(p): np.asarray(x)
        for p, x in jax.tree_util.tree_flatten_with_path(params)[0]
    }


def flat_prefix(flat_params: dict, prefix: str) -> dict[str, np.ndarray]:
    return {k: v for k, v in flat_params.items() if k.startswith(prefix)}


def modules(labels, want: str) -> set[str]:
    """'vlm/vision'-style modules (two levels under vlm/, one elsewhere) labelled `want`."""
    out = set()
    for p, lab in jax.tree_util.tree_flatten_with_path(labels)[0]:
        parts = freeze.path_str(p).split("/")
        if lab == want:
            out.add("/".join(parts[:2]) if parts[0] == "vlm" else parts[0])
    return out


def test_the_random_lm_stage_tables_train_the_lm_from_stage_1_and_keep_the_towers_frozen():
    from flax.core import meta

    from evojax.models import evo_depth as ed

    cfg = ed.EvoDepthConfig.small()
    params = jax.eval_shape(
        lambda k: meta.unbox(ed.init_variables(cfg, k, 1, 3, seq_len=16)), jax.random.key(0)
    )["params"]
    assert [sim_config(s).stage for s in (1, 2, 3)] == [
        "stage1_scratch_lm",
        "stage2_scratch_lm",
        "stage3_scratch_lm",
    ]
    everything = {"sem", "action_head", "idem", "vlm/vision", "vlm/language_model"}
    trained = {
        1: {"sem", "action_head", "vlm/language_model"},
        2: {"sem", "action_head", "vlm/language_model", "idem"},
        3: everything,
    }
    for s, want in trained.items():
        labels = freeze.label_params(params, freeze.STAGE_TABLES[sim_config(s).stage])
        assert modules(labels, freeze.TRAINABLE) == want, s
        assert modules(labels, freeze.FROZEN) == (everything - want) | {"vlm/embed_tokens"}, s
    # the reference's stage 1 leaves the LLM frozen (pretrained there): these tables differ there
    labels = freeze.label_params(params, freeze.STAGE_TABLES["stage1"])
    assert "vlm/language_model" in modules(labels, freeze.FROZEN)


@pytest.fixture(scope="module")
def mjx_data(tmp_path_factory):
    """One scripted-expert press_button episode at the tiny preset's image size (the generator's
    programs as tests/test_train_eval_inputs.py's: the session's compile cache may hold them)."""
    from evojax.envs import generate

    out = tmp_path_factory.mktemp("sim_data")
    generate.generate(
        ["press_button"],
        1,
        out,
        seed=3,
        batch=2,
        image_size=SIZE,
        image_storage="parquet",
        progress=False,
    )
    return out / "dataset.yaml"


def pretrained(path, seed: int) -> dict[str, np.ndarray]:
    """A pretraining run's workdir (`path`/final): a full evojax checkpoint of the chain's tiny
    model, random weights of `seed`; -> its params."""
    from evojax.testing.random_weights import random_variables
    from evojax.training.model_config import build_model_config

    c = sim_config(1)
    c.model.preset, c.model.dtype, c.model.dropout = "tiny", "float32", 0.0  # OVERRIDES' model keys
    cfg = build_model_config(c.model)
    assert cfg.expert.horizon == 16 and cfg.sem.film_mode == "one_plus" and cfg.use_depth
    variables = random_variables(cfg, seed=seed, views=c.data.num_views, seq_len=SEQ)
    save_checkpoint(os.path.join(path, "final"), cfg, variables)
    return flat(variables["params"])


def train(stage: int, workdir, capsys, **overrides) -> str:
    """Stage `stage`'s config with OVERRIDES and `overrides` ('a.b' keys), checked and trained as
    train.py does; -> what it printed."""
    from evojax.training.config_check import config_problems
    from evojax.training.trainer import Trainer

    c = sim_config(stage)
    for k, v in {**OVERRIDES, "workdir": str(workdir), **overrides}.items():
        node = c
        *parents, leaf = k.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = v
    assert config_problems(c) == []
    capsys.readouterr()
    summary = Trainer(c).run()
    out = capsys.readouterr().out
    assert summary["steps"] == 2 and "step 2/2: loss" in out, out[-3000:]
    return out


def final_params(workdir) -> dict[str, np.ndarray]:
    return flat(load_checkpoint(os.path.join(workdir, "final"))[1]["params"])


@pytest.mark.slow  # 3 stages, each compiling its own train step (its own freeze table)
def test_sim_stage_chain_from_pretrained_towers(mjx_data, tmp_path, capsys):
    vision = flat_prefix(pretrained(tmp_path / "pretrain_vision", 1), "vlm/vision/")
    idem = flat_prefix(pretrained(tmp_path / "pretrain_depth", 2), "idem/")
    data = {"data.config_path": str(mjx_data)}
    out = train(
        1,
        tmp_path / "s1",
        capsys,
        **data,
        **{
            "init_towers.vision": str(tmp_path / "pretrain_vision"),
            "init_towers.idem": str(tmp_path / "pretrain_depth"),
        },
    )
    assert f"init_towers: vision (vlm/vision/) from {tmp_path / 'pretrain_vision' / 'final'}" in out
    assert f"init_towers: idem (idem/) from {tmp_path / 'pretrain_depth' / 'final'}" in out
    s1 = final_params(tmp_path / "s1")
    for k, v in {**vision, **idem}.items():  # frozen in stage 1: the pretrained towers, bit for bit
        np.testing.assert_array_equal(s1[k], v, err_msg=k)
    train(2, tmp_path / "s2", capsys, **data, init_from=str(tmp_path / "s1"))
    s2 = final_params(tmp_path / "s2")
    for k in vision:  # still frozen
        np.testing.assert_array_equal(s2[k], s1[k], err_msg=k)
    assert any(not np.array_equal(s2[k], s1[k]) for k in idem)  # stage 2 trains IDEM
    train(3, tmp_path / "s3", capsys, **data, init_from=str(tmp_path / "s2"))
    s3 = final_params(tmp_path / "s3")
    assert any(not np.array_equal(s3[k], s2[k]) for k in vision)  # stage 3 trains everything
