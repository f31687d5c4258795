"""Training config validation: every bad value is reported before anything is built, one line per
key with its full path; unknown --config overrides name the key; train.py exits 2, no traceback."""

import os
import subprocess
import sys

import pytest

from evojax.training.config_check import (
    ConfigProblems,
    check_config,
    config_problems,
    override_problems,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def base(stage="stage1"):
    sys.path.insert(0, ROOT)
    from configs.common import base_config

    return base_config(stage, num_steps=10)


def test_the_shipped_configs_are_valid():
    sys.path.insert(0, ROOT)
    import importlib

    shipped = ("stage1", "stage2", "stage3", "sim_scratch", "demo", "demo_full")
    for name in (*shipped, "sim_stage1", "sim_stage2", "sim_stage3"):
        c = importlib.import_module(f"configs.{name}").get_config()
        if c.data.source == "lerobot":
            c.data.config_path = __file__  # any existing file: the YAML is checked when loaded
        assert config_problems(c) == [], name


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("batch_size", 0, "config.batch_size: expected a positive int, got 0"),
        ("ckpt_every", 0, "config.ckpt_every: expected a positive int, got 0"),
        ("lr", -1.0, "config.lr: expected a finite learning rate > 0, got -1.0"),
        ("lr", float("nan"), "config.lr: expected a finite learning rate > 0, got nan"),
        ("num_steps", -5, "config.num_steps: expected a positive int, got -5"),
        ("log_every", 0, "config.log_every: expected a positive int, got 0"),
        ("b2", 1.0, "config.b2: expected a value in [0, 1), got 1.0"),
        ("mesh_shape", (-1, -1, 1), "config.mesh_shape: expected 3 ints"),
        ("stage", "stage9", "config.stage: expected one of"),
        (
            "frozen_dtype",
            "int8",
            "config.frozen_dtype: expected one of ('', 'float32', 'bfloat16', 'float16')",
        ),
        (
            "model.dtype",
            "float8",
            "config.model.dtype: expected one of ('float32', 'bfloat16', 'float16'), got 'float8'",
        ),
        ("model.remat", "vision=some", "config.model.remat: expected one of"),
        (
            "model.image_size",
            30,
            "config.model.image_size: expected 0 (the preset's) or a positive multiple of 28",
        ),
        ("model.dropout", 1.5, "config.model.dropout: expected a probability in [0, 1)"),
        ("model.mask_mode", "causal", "config.model.mask_mode: expected one of ('flash', 'eager')"),
        (
            "model.film_mode",
            "x",
            "config.model.film_mode: expected one of ('reference', 'one_plus')",
        ),
        ("augment.hue", 0.6, "config.augment.hue: expected a value in [0, 0.5]"),
        ("augment.p", 1.5, "config.augment.p: expected a probability in [0, 1]"),
        ("augment.scale", (1.0, 0.9), "config.augment.scale: expected (low, high) with 0 < low"),
        ("augment.huee", 0.1, "config.augment.huee: unknown key (config.augment has: brightness"),
        ("data.source", "hdf5", "config.data.source: expected one of ('synthetic', 'lerobot')"),
        ("data.num_workers", -1, "config.data.num_workers: expected an int >= 0"),
        ("data.holdout_episodes", -1, "config.data.holdout_episodes: expected an int >= 0"),
        ("holdout_every", -1, "config.holdout_every: expected an int >= 0 (0: no held-out"),
        ("eval.every", -2, "config.eval.every: expected an int >= 0 (0: no evaluation)"),
        ("distributed", "yes", "config.distributed: expected one of ('auto', 'on', 'off')"),
        (
            "distributed_heartbeat_timeout_s",
            0,
            "config.distributed_heartbeat_timeout_s: expected a positive number of seconds",
        ),
    ],
)
def test_one_bad_value_is_one_line_naming_its_full_path(key, value, message):
    c = base()
    *parents, leaf = key.split(".")
    node = c
    for p in parents:
        node = node[p]
    node[leaf] = value
    problems = config_problems(c)
    assert len(problems) == 1 and problems[0].startswith(message), problems


def test_init_towers_names_known_towers_with_string_paths():
    import ml_collections

    c = base()
    assert dict(c.init_towers) == {"vision": "", "idem": ""}
    c.init_towers.vision = "runs/pretrain_vision"  # not checked here: the trainer resolves it
    assert config_problems(c) == []
    c.init_towers = ml_collections.ConfigDict({"vision": 3, "llm": "runs/x", "idem": ""})
    assert config_problems(c) == [
        "config.init_towers.llm: unknown tower (config.init_towers has: vision, idem)",
        "config.init_towers.vision: expected a checkpoint path (a string; '' keeps the init), "
        "got 3",
    ]
    assert override_problems(base(), ["--config.init_towers.depth=x"]) == [
        "config.init_towers.depth: unknown key (config.init_towers has: idem, vision)"
    ]


def test_lerobot_source_needs_an_existing_dataset_yaml(tmp_path):
    c = base()
    c.data.source = "lerobot"
    assert config_problems(c) == [
        "config.data.config_path: required with data.source='lerobot' (the dataset YAML)"
    ]
    c.data.config_path = str(tmp_path)  # a directory (IsADirectoryError once, deep in the loader)
    assert config_problems(c) == [f"config.data.config_path: no such file {str(tmp_path)!r}"]
    c.data.config_path, c.data.norm_stats_path = __file__, str(tmp_path / "stats.json")
    missing = str(tmp_path / "stats.json")
    assert config_problems(c) == [f"config.data.norm_stats_path: no such file {missing!r}"]


def test_holdout_every_needs_held_out_episodes_of_lerobot_data(tmp_path):
    c = base()
    c.holdout_every = 10
    assert config_problems(c) == [
        "config.holdout_every: 10 measures held-out episodes, but config.data.holdout_episodes "
        "is 0: set it > 0 (the last N episodes of each dataset are held out) or "
        "config.holdout_every=0"
    ]
    c.data.holdout_episodes, c.holdout_samples = 2, 0
    assert config_problems(c) == [
        "config.holdout_samples: expected a positive int, got 0",
        "config.data.holdout_episodes: needs data.source='lerobot' (episodes to hold out)",
    ]
    c.data.source, c.data.config_path, c.holdout_samples = "lerobot", __file__, 8
    assert config_problems(c) == []
    from evojax.training.trainer import Trainer

    c.data.holdout_episodes, c.workdir = 0, str(tmp_path / "wd")
    with pytest.raises(ConfigProblems, match="config.data.holdout_episodes is 0"):
        Trainer(c)  # at startup, before anything is built
    assert not (tmp_path / "wd").exists()


def test_all_problems_are_reported_together_and_resume_excludes_overwrite():
    c = base()
    c.batch_size, c.lr, c.model.dtype = 0, -1.0, "float8"
    c.resume = c.overwrite = True
    with pytest.raises(ConfigProblems) as err:
        check_config(c)
    assert [p.split(":")[0] for p in err.value.problems] == [
        "config.batch_size",
        "config.lr",
        "config.overwrite",
        "config.model.dtype",
    ]
    assert str(err.value).count("\n") == 4


def test_unknown_overrides_name_the_key_and_what_its_section_has():
    c = base()
    problems = override_problems(
        c,
        [
            "train.py",
            "--config=x.py",
            "--config.nonexistent=1",
            "--config.model.dtyp=float32",
            "--config.lr=1",
            "--config.lr.x=2",
        ],
    )
    assert len(problems) == 3
    assert problems[0].startswith("config.nonexistent: unknown key (config has: ")
    assert "batch_size" in problems[0]
    assert problems[1].startswith("config.model.dtyp: unknown key (config.model has: ")
    assert "dtype" in problems[1]
    assert problems[2] == "config.lr.x: unknown key (config.lr is not a section)"


def _train(*args):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "train.py", "--config=stage1", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


def test_train_py_reports_bad_values_one_line_each_and_exits_2():
    r = _train(
        "--config.batch_size=0",
        "--config.ckpt_every=0",
        "--config.lr=-1",
        "--config.num_steps=-5",
        "--config.data.source=lerobot",
        "--config.model.dtype=float8",
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert lines[0] == "invalid training config:"
    assert [ln.split(":")[0].strip() for ln in lines[1:]] == [
        "config.batch_size",
        "config.num_steps",
        "config.ckpt_every",
        "config.lr",
        "config.data.config_path",
        "config.model.dtype",
    ]


def test_train_py_reports_an_unknown_key_without_a_traceback():
    r = _train("--config.nonexistent=1")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert "config.nonexistent: unknown key" in r.stderr and len(r.stderr.strip().splitlines()) == 2


def test_the_model_section_keeps_its_keys_and_defaults():
    """The `model` section is derived from the model's dataclasses: every key the configs, scripts
    and docs set keeps its name and default."""
    from evojax.training.model_config import model_section

    assert model_section("tiny").to_dict() == dict(
        preset="tiny",
        dtype="bfloat16",
        param_dtype="float32",
        attention_impl="auto",
        action_head="action_expert",
        use_depth=True,
        num_inference_steps=50,
        sampler_unroll=1,
        t_dtype="float32",
        time_alpha=2.0,
        time_beta=2.0,
        vit_pixels_bf16=True,
        image_size=0,
        drop_path_rate=0.1,
        downsample_ratio=0.5,
        scan_layers=False,
        remat="none",
        mask_mode="flash",
        film_mode="reference",
        horizon=50,
        per_action_dim=24,
        state_dim=24,
        num_categories=1,
        dropout=0.2,
        use_context_mask=False,
    )
    assert base().model.remat == "full" and base().model.preset == "full"


def test_downsample_ratio_sets_the_image_tokens_per_view():
    """config.model.downsample_ratio reaches InternViT's pixel shuffle: at 1.0 every 14-px patch
    is one LLM token (small preset at 112 px: 64 a view, not 16), and the prompt holds them."""
    from evojax.data.prompt import PromptBuilder
    from evojax.training.model_config import build_model_config, model_section

    section = model_section("small")
    assert build_model_config(section).backbone.vision.tokens_per_image == 16
    section.downsample_ratio = 1.0
    cfg = build_model_config(section)
    assert cfg.backbone.vision.tokens_per_image == 64
    builder = PromptBuilder.for_model(cfg, 256)
    assert builder.image_context_positions.shape == (3, 64)
    c = base()
    c.model.downsample_ratio = 0.3
    assert config_problems(c) == [
        "config.model.downsample_ratio: expected one of (0.25, 0.5, 1.0), got 0.3"
    ]


def test_unknown_and_mistyped_model_keys_are_named():
    import ml_collections

    from evojax.training.model_config import build_model_config, model_section

    c = base()
    c.model.dropuot = 0.1  # a typo in a config file (the CLI's overrides are checked before)
    # values of another type than the default's (ConfigDict's own type check stops most of them)
    c.model = ml_collections.ConfigDict(
        {**c.model.to_dict(), "use_depth": 1, "num_inference_steps": 2.5}
    )
    assert config_problems(c) == [
        "config.model.dropuot: unknown key (config.model has: action_head, attention_impl, "
        "downsample_ratio, drop_path_rate, dropout, dtype, film_mode, horizon, image_size, "
        "mask_mode, num_categories, num_inference_steps, param_dtype, per_action_dim, preset, "
        "remat, sampler_unroll, scan_layers, state_dim, t_dtype, time_alpha, time_beta, "
        "use_context_mask, use_depth, vit_pixels_bf16)",
        "config.model.use_depth: expected True or False, got 1",
        "config.model.num_inference_steps: expected a positive int, got 2.5",
    ]
    with pytest.raises(ValueError, match=r"config.model.dropuot: unknown key \(config.model has"):
        build_model_config(c.model)
    section = {**model_section("tiny").to_dict(), "use_depth": 1}
    with pytest.raises(ValueError, match="config.model.use_depth must be True or False, got 1"):
        build_model_config(section)


def test_the_augment_section_reaches_the_trainers_augmentation():
    """configs' `augment` section: the reference's parameters by default; set values (also after
    a JSON round trip, which turns tuples into lists) become the AugmentConfig the step uses;
    a config without the section gets the defaults."""
    import json

    import ml_collections

    from evojax.data.augment import AugmentConfig, augment_config

    def trainers(c):  # as Trainer._step builds it
        return augment_config(c.get("augment"), enabled=True, size=448)

    c = base()
    assert trainers(c) == AugmentConfig()
    assert (c.augment.p, c.augment.hue, tuple(c.augment.scale)) == (0.5, 0.08, (0.95, 1.0))
    c.augment.hue, c.augment.scale = 0.5, (0.8, 1.0)
    c = ml_collections.ConfigDict(json.loads(c.to_json()))
    got = trainers(c)
    assert (got.hue, got.scale, got.brightness) == (0.5, (0.8, 1.0), 0.3)
    del c["augment"]
    assert trainers(c) == AugmentConfig()


def test_command_line_problems_lists_unknown_keys_wrong_types_and_bad_values_together():
    from evojax.training.config_check import command_line_problems

    c = base()
    argv = [
        "train.py",
        "--config=x.py",
        "--config.batch_size=abc",
        "--config.no_such_key=1",
        "--config.lr",
        "-1",
        "--config.use_augmentation=maybe",
        "--config.mesh_shape=(1,1,1)",
        "--config.model.dtype=float8",
    ]
    problems = command_line_problems(c, argv)
    assert [p.split(":")[0] for p in problems] == [
        "config.no_such_key",
        "config.batch_size",
        "config.use_augmentation",
        "config.lr",
        "config.model.dtype",
    ], problems
    assert problems[1] == "config.batch_size: expected an int, got 'abc'"
    assert problems[2] == "config.use_augmentation: expected true or false, got 'maybe'"
    assert c.lr == 1e-5 and c.batch_size == 16  # the caller's config is left as it was
    assert command_line_problems(c, ["train.py", "--config.batch_size=8"]) == []


def test_the_eval_keys_moved_to_the_eval_section_and_the_old_names_are_refused():
    from evojax.training.config_check import RENAMED_KEYS, command_line_problems

    c = base()
    for old, new in RENAMED_KEYS.items():
        assert old not in c and c.eval[new.split(".", 1)[1]] is not None
    problems = command_line_problems(c, ["train.py", "--config.eval_every=5"])
    assert problems == ["config.eval_every was renamed: use config.eval.every"]
    c.unlock()
    c.eval_tasks = "press_button"  # a config file of the old layout
    assert config_problems(c) == ["config.eval_tasks was renamed: use config.eval.tasks"]


def test_train_py_reports_a_wrong_type_with_the_other_problems_and_exits_2():
    r = _train("--config.batch_size=abc", "--config.no_such_key=1", "--config.lr=-1")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert lines[0] == "invalid training config:", r.stderr[-2000:]
    assert [ln.split(":")[0].strip() for ln in lines[1:]] == [
        "config.no_such_key",
        "config.batch_size",
        "config.lr",
    ], r.stderr[-2000:]
