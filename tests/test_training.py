"""Training on the tiny preset: sharded == single device, frozen params untouched, resume exactness,
stage hand-off, the optimizer recipe, FLOPs of stage 1 < stage 3, and the train.py CLI."""

import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from evojax.envs import TASKS
from evojax.models import evo_depth as ed
from evojax.training import freeze
from evojax.training.optimizer import decays, lr_schedule
from evojax.training.trainer import Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def tiny_config(workdir, stage="stage1", **kw):
    sys.path.insert(0, ROOT)
    from configs.common import base_config

    c = base_config(stage, num_steps=4)
    c.model.preset = "tiny"
    c.model.dtype = "float32"
    c.model.remat = "none"
    c.model.dropout = 0.0
    c.batch_size = 8
    c.lr, c.warmup_steps = 1e-4, 1
    c.log_every, c.ckpt_every = 1, 2
    c.workdir = str(workdir)
    c.data.seq_len = 64
    c.progress = False
    c.async_checkpoints = False
    c.frozen_dtype = "bfloat16"
    c.use_augmentation = False
    c.mesh_shape = (1, 1, 1)
    for k, v in kw.items():
        node = c
        *parents, leaf = k.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = v
    return c


def leaves(t):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]


def modules_held(t) -> set[str]:
    """Top-level modules of a train-state half that hold params (the rest are MaskedNodes)."""
    return {m for m, sub in t.items() if jax.tree_util.tree_leaves(sub)}


@pytest.fixture(scope="module")
def stage1_run(tmp_path_factory):
    wd = tmp_path_factory.mktemp("s1")
    tr = Trainer(tiny_config(wd))
    frozen0 = jax.device_get(tr.state.frozen)
    trainable0 = jax.device_get(tr.state.trainable)
    summary = tr.run()
    return dict(trainer=tr, workdir=wd, summary=summary, frozen0=frozen0, trainable0=trainable0)


@pytest.fixture(scope="module")
def stage3(tmp_path_factory):
    """stage3(remat=..., scan_layers=...) -> a stage-3 Trainer of the tiny config (`.trainer`),
    each built once for the module (an init each), its FLOP counts memoized (`.flops`,
    `.model_flops`)."""
    root = tmp_path_factory.mktemp("s3")
    made = {}

    class Stage3:
        def __init__(self, trainer):
            self.trainer, self._flops = trainer, {}

        def flops(self, compiled: bool) -> float:
            if compiled not in self._flops:
                self._flops[compiled] = self.trainer.flops_per_step(compiled=compiled)
            return self._flops[compiled]

        def model_flops(self) -> float:
            if "model" not in self._flops:
                self._flops["model"] = self.trainer.model_flops_per_step()
            return self._flops["model"]

    def get(remat: str = "none", scan_layers: bool = False) -> Stage3:
        if (remat, scan_layers) not in made:
            wd = root / f"{remat.replace('=', '_').replace('+', '_')}_{int(scan_layers)}"
            made[remat, scan_layers] = Stage3(
                Trainer(
                    tiny_config(
                        wd,
                        stage="stage3",
                        **{"model.remat": remat, "model.scan_layers": scan_layers},
                    )
                )
            )
        return made[remat, scan_layers]

    return get


def test_stage1_trains_only_sem_and_head_and_frozen_is_bitwise_constant(stage1_run):
    tr = stage1_run["trainer"]
    assert modules_held(tr.state.trainable) == {"sem", "action_head"}
    assert modules_held(tr.state.frozen) == {"vlm", "idem"}
    for a, b in zip(leaves(stage1_run["frozen0"]), leaves(tr.state.frozen)):
        assert a.dtype == np.dtype(jnp.bfloat16)
        np.testing.assert_array_equal(a, b)
    changed = [
        not np.array_equal(a, b)
        for a, b in zip(leaves(stage1_run["trainable0"]), leaves(tr.state.trainable))
    ]
    assert np.mean(changed) > 0.9
    # the optimizer holds moments for trainable leaves only
    n_train = sum(x.size for x in leaves(tr.state.trainable))
    n_opt = sum(x.size for x in leaves(tr.state.opt_state))
    assert 2 * n_train <= n_opt <= 2 * n_train + 16
    losses = stage1_run["summary"]["losses"]
    assert len(losses) == 4 and all(np.isfinite(losses))


def test_sharded_step_equals_single_device(stage1_run, tmp_path):
    tr8 = Trainer(tiny_config(tmp_path, mesh_shape=(2, 2, 2)))
    assert len(jax.tree_util.tree_leaves(tr8.state.trainable)[0].sharding.device_set) == 8
    # Adam's moments take the sharding of their param (optax.tree_map_params over the param
    # shardings)
    for key in ("mu", "nu"):
        ((_, moments),) = optax.tree_utils.tree_get_all_with_path(tr8.state.opt_state, key)
        pairs = list(
            zip(jax.tree_util.tree_leaves(moments), jax.tree_util.tree_leaves(tr8.state.trainable))
        )
        assert len(pairs) == len(jax.tree_util.tree_leaves(tr8.state.trainable)) > 50
        assert any(
            len(m.sharding.device_set) == 8 and not m.sharding.is_fully_replicated for m, _ in pairs
        )
        for m, p in pairs:
            assert m.shape == p.shape and m.sharding.is_equivalent_to(p.sharding, p.ndim)
    s8 = tr8.run()
    np.testing.assert_allclose(s8["losses"], stage1_run["summary"]["losses"], rtol=1e-6)
    a = np.concatenate([x.ravel() for x in leaves(tr8.state.trainable)])
    b = np.concatenate([x.ravel() for x in leaves(stage1_run["trainer"].state.trainable)])
    assert (
        np.linalg.norm(a - b) / np.linalg.norm(b) < 1e-6
    )  # relative error over all updated params


def test_host_init_equals_the_sharded_device_init(tmp_path):
    """host_init (default): the random init drawn on the host and placed into the shardings holds
    the values the jitted, sharded init draws on the devices, with the same shardings."""
    host = Trainer(tiny_config(tmp_path / "h", stage="stage3", mesh_shape=(2, 2, 2)))
    dev = Trainer(
        tiny_config(tmp_path / "d", stage="stage3", mesh_shape=(2, 2, 2), host_init=False)
    )
    pairs = list(
        zip(
            jax.tree_util.tree_leaves(host.state.trainable),
            jax.tree_util.tree_leaves(dev.state.trainable),
        )
    )
    assert len(pairs) > 50 and any(len(a.sharding.device_set) == 8 for a, _ in pairs)
    for a, b in pairs:
        assert a.sharding.is_equivalent_to(b.sharding, a.ndim), (a.sharding, b.sharding)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    # a GPU config (cuDNN attention) initialises on the host too: the init traces XLA's attention
    Trainer(tiny_config(tmp_path / "c", stage="stage3", **{"model.attention_impl": "cudnn"}))


def test_resume_is_bitwise_exact(stage1_run, tmp_path):
    first = Trainer(tiny_config(tmp_path)).run(until=2)
    assert first["steps"] == 2
    resumed = Trainer(tiny_config(tmp_path, resume=True))
    assert resumed.start_step == 2 and int(resumed.state.step) == 2
    rest = resumed.run()
    full = stage1_run["summary"]["losses"]
    assert first["losses"] + rest["losses"] == full  # bitwise on CPU
    for a, b in zip(leaves(resumed.state.trainable), leaves(stage1_run["trainer"].state.trainable)):
        np.testing.assert_array_equal(a, b)


def test_stage2_hand_off_loads_weights_only(stage1_run, tmp_path):
    tr2 = Trainer(tiny_config(tmp_path, stage="stage2", init_from=str(stage1_run["workdir"])))
    assert int(tr2.state.step) == 0
    assert modules_held(tr2.state.trainable) == {"sem", "action_head", "idem"}
    s1 = stage1_run["trainer"].state
    for a, b in zip(
        leaves(s1.trainable["action_head"]), leaves(tr2.state.trainable["action_head"])
    ):
        np.testing.assert_array_equal(a, b)
    from evojax.checkpoint import Checkpoint

    final = Checkpoint.load(os.path.join(stage1_run["workdir"], "final"))
    assert final.config == stage1_run["trainer"].model_cfg
    assert final.prompt_length == final.seq_len == 64  # data.seq_len, for eval/serving
    assert final.training["stage"] == "stage1" and final.training["config"]["data"]["seq_len"] == 64
    np.testing.assert_array_equal(
        final.variables["params"]["sem"]["proj"]["kernel"], s1.trainable["sem"]["proj"]["kernel"]
    )
    mu = [x for x in leaves(tr2.state.opt_state) if x.ndim > 0]
    assert all(not x.any() for x in mu)  # fresh optimizer
    with pytest.raises(FileNotFoundError, match="final/params"):
        Trainer(tiny_config(tmp_path / "x", init_from=str(tmp_path / "nowhere")))


def test_stage1_step_costs_less_than_stage3(stage1_run, stage3):
    """XLA's FLOP counts of the lowered steps (no compile of the stage-3 step)."""
    f1 = stage1_run["trainer"].flops_per_step(compiled=False)
    f3 = stage3().flops(compiled=False)
    assert f1 < 0.8 * f3, (f1, f3)


def test_stage1_step_takes_no_gradient_of_the_frozen_towers(stage1_run, stage3):
    """The stage-1 step's jaxpr holds none of the frozen towers' weight-gradient matmuls: each
    frozen matmul kernel costs the stage-3 step at least one more dot_general."""
    from test_train_step import dot_output_shapes

    def dots(tr):
        step = tr._step(tr.model, tr.seed_key)
        return dot_output_shapes(jax.make_jaxpr(step)(tr.state, tr._probe_batch()))

    tr1 = stage1_run["trainer"]
    n_frozen_kernels = sum(
        1
        for p, x in jax.tree_util.tree_flatten_with_path(tr1.state.frozen)[0]
        if freeze.path_str(p).endswith("kernel") and x.ndim == 2
    )
    n1, n3 = len(dots(tr1)), len(dots(stage3().trainer))
    assert n_frozen_kernels > 20 and n3 - n1 >= n_frozen_kernels, (n1, n3, n_frozen_kernels)


def test_model_flops_exclude_remat_recompute(stage3):
    """MFU's numerator: with remat the compiled step recomputes forwards (more HLO FLOPs), the
    model's FLOPs stay those of the step without remat; with scanned layers XLA counts the loop body
    once (fewer HLO FLOPs), the model's FLOPs stay those of the unrolled layers."""
    plain, remat, scan = stage3(), stage3(remat="full"), stage3(scan_layers=True)
    f_plain, f_model = plain.model_flops(), remat.model_flops()
    f_hlo = remat.flops(compiled=False)
    np.testing.assert_allclose(f_model, f_plain, rtol=1e-6)
    assert f_hlo > 1.1 * f_model, (f_hlo, f_model)
    assert scan.flops(compiled=False) < 0.98 * f_plain
    np.testing.assert_allclose(scan.model_flops(), f_plain, rtol=1e-6)


def test_per_tower_remat(stage3):
    """model.remat 'vision=full+idem=full' recomputes only the image towers: the step's HLO FLOPs
    lie between those of no remat and full remat; bad specs name what is accepted."""
    from evojax.training.model_config import build_model_config, model_section, remat_policies

    assert remat_policies("dots") == dict(vision="dots", idem="dots", lm="dots", expert="dots")
    c = model_section("tiny")
    c.remat = "vision=full+idem=dots"
    m = build_model_config(c)
    assert (m.backbone.vision.remat, m.idem.remat, m.backbone.lm.remat, m.expert.remat) == (
        "full",
        "dots",
        "none",
        "none",
    )
    for bad in ("vision=all", "eyes=full", "vision"):
        with pytest.raises(ValueError, match="tower=policy"):
            remat_policies(bad)
    flops = {
        r: stage3(remat=r).flops(compiled=False) for r in ("none", "vision=full+idem=full", "full")
    }
    assert flops["none"] < flops["vision=full+idem=full"] < flops["full"], flops


def test_optimizer_recipe():
    lr = lr_schedule(1e-5, 1000, 5000)
    assert (
        float(lr(0)) == 0.0
        and abs(float(lr(500)) - 5e-6) < 1e-12
        and abs(float(lr(1000)) - 1e-5) < 1e-12
    )
    assert abs(float(lr(3000)) - 0.5e-5) < 1e-11 and float(lr(5000)) == 0.0
    p = {
        "a": {"kernel": jnp.zeros((3, 4)), "bias": jnp.zeros(4)},
        "input_layernorm": {"scale": jnp.zeros((4, 4))},
        "ls1": jnp.zeros(4),
        "layers": {"ls1": jnp.zeros((2, 4)), "fc": {"kernel": jnp.zeros((2, 3, 4))}},
        "pos_embed": jnp.zeros((1, 5, 4)),
    }
    d = jax.tree_util.tree_map_with_path(decays, p)
    assert d == {
        "a": {"kernel": True, "bias": False},
        "input_layernorm": {"scale": False},
        "ls1": False,
        "layers": {"ls1": False, "fc": {"kernel": True}},
        "pos_embed": True,
    }
    labels = freeze.label_params(
        {"vlm": {"x": 0}, "sem": {"y": 0}, "idem": {"z": 0}}, freeze.STAGE_TABLES["stage2"]
    )
    assert labels == {"vlm": {"x": "frozen"}, "sem": {"y": "trainable"}, "idem": {"z": "trainable"}}


def test_scratch_table_freezes_only_the_token_embedding():
    from flax.core import meta

    cfg = ed.EvoDepthConfig.small()
    shapes = jax.eval_shape(
        lambda k: meta.unbox(ed.init_variables(cfg, k, 1, 3, seq_len=96)), jax.random.key(0)
    )
    labels = freeze.label_params(shapes["params"], freeze.STAGE_TABLES["scratch"])
    flat = {freeze.path_str(p): lab for p, lab in jax.tree_util.tree_flatten_with_path(labels)[0]}
    assert [p for p, lab in flat.items() if lab == "frozen"] == ["vlm/embed_tokens/embedding"]
    assert len(flat) > 100 and all(
        lab == "trainable" for p, lab in flat.items() if not p.startswith("vlm/embed")
    )


def test_non_finite_updates_are_skipped_and_counted():
    import optax

    from evojax.training.train_step import init_train_state, make_train_step

    params = {"w": jnp.array([1.0, -2.0]), "frozen_part": {"b": jnp.array([3.0])}}
    labels = freeze.label_params(params, ((r"^w", "trainable"), (r".*", "frozen")))
    tx = optax.multi_transform({"trainable": optax.sgd(0.1), "frozen": optax.set_to_zero()}, labels)

    def loss_fn(v, batch, rng):
        p = v["params"]
        return jnp.sum((p["w"] * batch["x"]) ** 2) + p["frozen_part"]["b"][0], {}

    step = jax.jit(make_train_step(loss_fn, tx, jax.random.key(0)))
    state = init_train_state({"params": params}, labels, tx)
    state, m = step(state, {"x": jnp.array([1.0, 1.0])})
    assert bool(m["finite"]) and int(state.skipped) == 0
    np.testing.assert_allclose(state.trainable["w"], [0.8, -1.6])  # w - 0.1 * 2w
    good = state
    for i in range(2):
        state, m = step(state, {"x": jnp.array([np.nan, 1.0])})
        assert not bool(m["finite"]) and int(state.bad_streak) == i + 1
    assert int(state.skipped) == 2 and int(state.step) == 3
    np.testing.assert_array_equal(state.trainable["w"], good.trainable["w"])
    state, m = step(state, {"x": jnp.array([1.0, 1.0])})
    assert int(state.bad_streak) == 0 and int(state.skipped) == 2
    assert state.frozen["frozen_part"]["b"][0] == 3.0


def test_run_stops_after_k_non_finite_steps_and_keeps_the_last_checkpoint(tmp_path):
    """Metrics are read one step late (the device runs ahead); the stop still names the K-th bad
    step, and the checkpoint before the bad data stays the latest."""
    from evojax.training.trainer import NonFiniteError

    tr = Trainer(tiny_config(tmp_path, num_steps=8, ckpt_every=2, max_bad_steps=2))
    source, calls = tr.source, []

    class PoisonAfter2:  # batches 3.. carry a NaN state
        def __getattr__(self, name):
            return getattr(source, name)

        def __next__(self):
            b = next(source)
            calls.append(1)
            return dict(b, state=np.full_like(b["state"], np.nan)) if len(calls) > 2 else b

    tr.source = PoisonAfter2()
    with pytest.raises(
        NonFiniteError, match="2 non-finite steps in a row at step 4; last good checkpoint: 2"
    ):
        tr.run()
    assert tr.ckpts.latest_step() == 2


def test_eval_every_runs_mjx_rollouts_during_training(tmp_path):
    tr = Trainer(
        tiny_config(
            tmp_path,
            **{
                "eval.every": 2,
                "eval.episodes": 3,
                "eval.num_envs": 2,
                "eval.max_steps": 6,
                "eval.execute_steps": 3,
                "eval.image_size": 16,
            },
        )
    )
    tr.run(until=2)  # stage1_run's train step (num_steps=4 sets its schedule): compiled once
    assert [s for s, _ in tr.eval_history] == [2]
    (rows,) = [r for _, r in tr.eval_history]
    assert set(rows) == {"place_orange_in_box"}
    row = rows["place_orange_in_box"]
    # 3 episodes in two calls of 2 envs (the second call's extra env dropped), each counted once
    assert row["episodes"] == 3 and 0 <= row["successes"] <= 3
    assert row["stages"] == list(TASKS["place_orange_in_box"].stage_names)
    assert all(0 <= k <= 3 for k in row["reached"])


# tiny_config as train.py flags
TINY_FLAGS = (
    "--config.model.preset=tiny",
    "--config.model.dtype=float32",
    "--config.model.remat=none",
    "--config.model.dropout=0.0",
    "--config.batch_size=8",
    "--config.num_steps=4",
    "--config.lr=1e-4",
    "--config.warmup_steps=1",
    "--config.use_augmentation=False",
    "--config.data.seq_len=64",
    "--config.progress=False",
    "--config.log_every=1",
    "--config.mesh_shape=(1,1,1)",
)


@pytest.mark.slow  # 3 train.py processes: each imports and compiles anew
def test_cli_stage1_then_stage2(tmp_path):
    # tiny_config as flags: train.py compiles the programs stage1_run has compiled (the cache's)
    common = [*TINY_FLAGS, "--config.mfu_estimate=False"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r1 = subprocess.run(
        [sys.executable, "train.py", "--config=stage1", f"--config.workdir={tmp_path}/s1", *common],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
    )
    assert r1.returncode == 0, r1.stderr[-3000:]
    assert "done: 4 steps" in r1.stdout and "action_head" in r1.stdout
    out = r1.stdout
    # progress off: one line per log step
    assert all(f"step {s}/4: loss" in out for s in range(1, 5)), out
    assert "stage1: mesh" in out and "stage stage1" not in out  # the stage named once
    assert out.index("compiling the train step") < out.index("step 1/4")
    assert "MFU" not in out  # no peak FLOP/s is known for a CPU
    loss = re.search(r"step 4/4: loss ([-+.e\d]+),", out).group(1)
    digits = loss.lstrip("-").split("e")[0].replace(".", "").lstrip("0")
    assert len(digits) == 4, loss  # 4 significant digits, trailing zeros kept ('0.4910')
    r2 = subprocess.run(
        [
            sys.executable,
            "train.py",
            "--config=stage2",
            f"--config.workdir={tmp_path}/s2",
            f"--config.init_from={tmp_path}/s1",
            *common,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
    )
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert os.path.isdir(f"{tmp_path}/s2/final/params") and os.path.isdir(f"{tmp_path}/s2/tb")
    bad = subprocess.run(
        [sys.executable, "train.py", "--config=stage1", "--config.no_such_key=1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
    )
    assert bad.returncode != 0 and "no_such_key" in bad.stderr


def test_mfu_needs_a_known_peak(monkeypatch):
    from configs.common import base_config
    from evojax.training.trainer import peak_flops

    c = base_config("stage1", num_steps=1)
    assert peak_flops(c) == 0.0  # the CPU: the configured figure is an accelerator's
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert peak_flops(c) == c.peak_tflops_per_device * 1e12 * jax.device_count()
    c.peak_tflops_per_device = 0.0
    assert peak_flops(c) == 0.0


def test_model_image_size_override():
    from evojax.training.model_config import build_model_config, model_section

    c = model_section("small")
    c.image_size = 56
    m = build_model_config(c)
    assert (
        m.backbone.vision.image_size,
        m.idem.image_size,
        m.backbone.vision.tokens_per_image,
    ) == (56, 56, 4)
    assert build_model_config(model_section("small")).backbone.vision.image_size == 112
    c.image_size = 50
    with pytest.raises(ValueError, match="multiple of 28"):
        build_model_config(c)


def test_attention_auto_is_the_default_and_resolves_per_backend():
    """`python train.py --config=stage3` on a GPU takes cuDNN's fused attention without a flag
    (XLA's materialized scores need ≈ 214 GB at batch 16 with remat); CPUs and fp32 stay on
    XLA's."""
    from configs import sim_scratch, stage3
    from evojax.training.model_config import build_model_config

    c = stage3.get_config().model
    assert c.attention_impl == "auto" and c.dtype == "bfloat16"
    towers = lambda m: [
        t.attention_impl for t in (m.backbone.vision, m.backbone.lm, m.idem, m.expert)
    ]
    assert towers(build_model_config(c, backend="gpu")) == ["cudnn", "cudnn", "cudnn", None]
    assert towers(build_model_config(c, backend="cpu")) == [None] * 4
    assert towers(build_model_config(c)) == [None] * 4  # this machine's backend
    c.dtype = "float32"
    assert towers(build_model_config(c, backend="gpu")) == [None] * 4
    c.attention_impl = "cudnn"  # explicit: as given, also on a host building a GPU config
    assert towers(build_model_config(c, backend="cpu")) == ["cudnn"] * 4
    c.attention_impl = "flash"
    with pytest.raises(ValueError, match="model.attention_impl must be one of"):
        build_model_config(c)
    assert (
        sim_scratch.get_config().model.attention_impl == "xla"
    )  # the learning proof's measured path


def test_from_scratch_depth_model_starts_as_evo1():
    """configs/sim_scratch: with film_mode one_plus (zero-initialised modulation) the freshly
    initialised depth model's context tokens equal those of the same weights without IDEM/SEM
    (use_depth=False)."""
    import dataclasses

    from configs import sim_scratch
    from evojax.models import evo_depth as ed
    from evojax.training.model_config import build_model_config

    c = sim_scratch.get_config().model
    c.preset, c.dtype = "tiny", "float32"
    cfg = build_model_config(c)
    assert cfg.sem.film_mode == "one_plus" and cfg.use_depth
    from flax.core import meta

    images, image_mask, ids, attn, *_ = ed.example_inputs(cfg, 2, 3)
    images = np.random.default_rng(0).integers(0, 256, images.shape, dtype=np.uint8)
    args = (jnp.asarray(images), jnp.array([[1, 1, 0], [1, 0, 0]], bool), ids, attn)
    variables = jax.jit(lambda k: meta.unbox(ed.init_variables(cfg, k, 2, 3)))(jax.random.key(0))
    prefix = lambda m: jax.jit(lambda v, *a: m.apply(v, *a, method=ed.EvoDepth.prefix))
    ctx, _ = prefix(ed.EvoDepth(cfg))(variables, *args)
    evo1 = ed.EvoDepth(dataclasses.replace(cfg, use_depth=False))
    v1 = {
        "params": {k: variables["params"][k] for k in ("vlm", "action_head")},
        "buffers": variables["buffers"],
    }
    ctx1, _ = prefix(evo1)(v1, *args)
    np.testing.assert_allclose(np.asarray(ctx), np.asarray(ctx1), rtol=1e-6, atol=1e-6)


def test_resume_at_num_steps_rewrites_a_half_written_final(stage1_run, tmp_path, monkeypatch):
    """The workdir of a run killed while writing final/ (checkpoints saved, final/ half-written):
    resume=True saves no checkpoint again (orbax: StepAlreadyExistsError) and writes final/ anew."""
    import shutil

    from evojax.checkpoint import load_checkpoint

    monkeypatch.setattr(Trainer, "model_flops_per_step", lambda self: float("nan"))  # no MFU here
    shutil.copytree(stage1_run["workdir"], tmp_path, dirs_exist_ok=True)
    final = tmp_path / "final"
    os.remove(final / "model_config.json")
    resumed = Trainer(tiny_config(tmp_path, resume=True))
    assert resumed.start_step == 4
    assert resumed.run()["steps"] == 4
    cfg, variables, _ = load_checkpoint(str(final))
    assert cfg == resumed.model_cfg
    np.testing.assert_array_equal(
        variables["params"]["sem"]["proj"]["kernel"],
        stage1_run["trainer"].state.trainable["sem"]["proj"]["kernel"],
    )


def test_fresh_run_refuses_a_used_workdir_unless_overwrite(stage1_run, tmp_path):
    import shutil

    from evojax.training.checkpoints import WorkdirInUse, checkpoint_steps, claim_workdir

    used = stage1_run["workdir"]
    with pytest.raises(
        WorkdirInUse,
        match=r"checkpoints at steps \[2, 4\] and final/.*resume=True"
        r".*another --config.workdir.*overwrite=True",
    ):
        Trainer(tiny_config(used))
    assert checkpoint_steps(used) == [2, 4]  # untouched
    claim_workdir(str(used), resume=True, overwrite=False)  # resuming is what a used workdir is for
    shutil.copytree(used, tmp_path, dirs_exist_ok=True)
    (tmp_path / "notes.txt").write_text("kept")
    claim_workdir(str(tmp_path), resume=False, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    claim_workdir(str(tmp_path), resume=False, overwrite=False)  # nothing left to refuse


# --------------------------------------------------------------- SIGINT / SIGTERM of train.py

# train.py with pauses, so that a signal sent when a pause's line appears lands there: "batch:N"
# (while the N-th batch of this process is drawn), "save" (the forced checkpoint save), "final"
# (the final/ export). A pause prints "PAUSE <where>", then sleeps 1 s and goes on.
_PAUSING_TRAIN = r"""
import runpy, sys, time
from evojax import checkpoint
from evojax.training import checkpoints, synthetic

pauses, sys.argv = sys.argv[1].split(","), ["train.py", *sys.argv[2:]]

def pause(where):
    if where in pauses:
        print("PAUSE", where, flush=True)
        time.sleep(1.0)

drawn, draw = [0], synthetic.SyntheticSource.__next__
def next_batch(self):
    drawn[0] += 1
    pause(f"batch:{drawn[0]}")
    return draw(self)
synthetic.SyntheticSource.__next__ = next_batch

save = checkpoints.RunCheckpoints.save
def forced_save(self, *args, force=False, **kw):
    if force:
        pause("save")
    return save(self, *args, force=force, **kw)
checkpoints.RunCheckpoints.save = forced_save

save_checkpoint = checkpoint.Checkpoint.save
def write_final(*args, **kw):
    pause("final")
    return save_checkpoint(*args, **kw)
checkpoint.Checkpoint.save = write_final
runpy.run_path("train.py", run_name="__main__")
"""
# tiny_config as flags (the programs stage1_run compiled, read from the cache); no periodic saves
_TRAIN_FLAGS = ("--config=stage1", *TINY_FLAGS, "--config.ckpt_every=1000")


class _PausingTrain:
    """`_PAUSING_TRAIN` as a subprocess; its stdout and stderr in one stream, read by a thread."""

    def __init__(self, pauses: str, *flags: str):
        import threading

        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-c", _PAUSING_TRAIN, pauses, *_TRAIN_FLAGS, *flags],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, JAX_PLATFORMS="cpu"),
        )
        self.lines, self.ended = [], False
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self.ended = True
            self._cond.notify_all()

    @property
    def output(self) -> str:
        with self._cond:
            return "".join(self.lines)

    def wait_for(self, text: str, timeout: float = 180.0) -> None:
        import time

        deadline = time.monotonic() + timeout
        with self._cond:
            while not any(text in line for line in self.lines):
                if self.ended or time.monotonic() > deadline:
                    self.proc.kill()
                    pytest.fail(f"train.py never printed {text!r}:\n{''.join(self.lines)[-4000:]}")
                self._cond.wait(0.5)

    def signal_and_wait(self, *steps) -> int:
        """steps: signals to send, each after the line given before it; -> the exit status."""
        try:
            for text, signum in steps:
                self.wait_for(text)
                self.proc.send_signal(signum)
            rc = self.proc.wait(180)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        self._reader.join(10)
        return rc


def test_second_sigint_during_the_interrupt_save_keeps_the_checkpoint(stage1_run, tmp_path):
    """Ctrl-C while batch 3 is drawn, a second one while the interrupt checkpoint is saved: the
    loop stops after the step in progress, the second signal cannot abort the save (it says so),
    exit status 130, and the checkpoint is complete and restorable."""
    import signal

    from evojax.training.checkpoints import RunCheckpoints, checkpoint_steps

    run = _PausingTrain(
        "batch:3,save",
        f"--config.workdir={tmp_path}",
        f"--config.init_from={stage1_run['workdir']}",
    )
    rc = run.signal_and_wait(("PAUSE batch:3", signal.SIGINT), ("PAUSE save", signal.SIGINT))
    out = run.output
    assert rc == 130, out[-4000:]
    assert "SIGINT: stopping at the next step boundary" in out, out[-4000:]
    assert "interrupted (SIGINT) at step 3: saving a checkpoint" in out, out[-4000:]
    assert "SIGINT: finishing the checkpoint of step 3 first" in out, out[-4000:]
    assert "Traceback" not in out, out[-4000:]
    assert checkpoint_steps(tmp_path) == [3] and not os.path.exists(tmp_path / "final")
    assert os.listdir(tmp_path / "checkpoints") == ["3"]  # no orbax-checkpoint-tmp left
    assert os.listdir(tmp_path / "checkpoints" / "3" / "state")  # orbax renames it once complete
    ckpts = RunCheckpoints(str(tmp_path))
    assert ckpts.latest_step() == 3 and ckpts.restore_meta()["step"] == 3  # what resume=True reads
    ckpts.close()


def test_sigint_during_the_final_write_finishes_it_and_exits_130(stage1_run, tmp_path):
    """Ctrl-C while final/ is written: final/ is complete and the exit status is 130, not death by
    the signal (-2)."""
    import json
    import signal

    from evojax.checkpoint import load_checkpoint

    run = _PausingTrain(
        "final", f"--config.workdir={tmp_path}", f"--config.init_from={stage1_run['workdir']}"
    )
    rc = run.signal_and_wait(("PAUSE final", signal.SIGINT))
    out = run.output
    assert rc == 130, out[-4000:]
    assert "SIGINT: finishing the final/ export first, then exit status 130" in out, out[-4000:]
    assert "Traceback" not in out and "done: 4 steps" not in out, out[-4000:]
    cfg, _, _ = load_checkpoint(str(tmp_path / "final"))
    assert cfg.expert.horizon > 0
    with open(tmp_path / "final" / "training.json") as f:
        assert json.load(f)["step"] == 4


def test_sigterm_stops_at_a_step_boundary_saves_and_exits_143(stage1_run, tmp_path):
    """SIGTERM (what schedulers send) takes Ctrl-C's path: the step in progress, a checkpoint,
    exit status 143."""
    import signal

    from evojax.training.checkpoints import checkpoint_steps

    run = _PausingTrain(
        "batch:2", f"--config.workdir={tmp_path}", f"--config.init_from={stage1_run['workdir']}"
    )
    rc = run.signal_and_wait(("PAUSE batch:2", signal.SIGTERM))
    out = run.output
    assert rc == 143, out[-4000:]
    assert "interrupted (SIGTERM) at step 2: saving a checkpoint" in out, out[-4000:]
    assert "Traceback" not in out, out[-4000:]
    assert checkpoint_steps(tmp_path) == [2] and not os.path.exists(tmp_path / "final")


def test_stop_signals_record_instead_of_raising_and_restore_the_handlers():
    import signal
    import threading

    from evojax.training import interrupts

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with interrupts.StopSignals() as stop:
        stop.check()  # nothing yet
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)  # a second signal changes nothing
        with pytest.raises(interrupts.Interrupted) as err:
            stop.check()
        assert stop.exit_code == 143 and interrupts.exit_status(err.value) == 143
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
    assert interrupts.exit_status(KeyboardInterrupt()) == 130
    seen = []  # outside the main thread nothing can be installed: nothing is
    t = threading.Thread(target=lambda: seen.append(interrupts.StopSignals().__enter__()._old))
    t.start()
    t.join()
    assert seen == [{}]


def test_overwrite_refuses_a_symlinked_checkpoints_dir(tmp_path):
    """overwrite=True deletes real directories only: a `checkpoints` link (to a bigger disk, say)
    is refused with a message, and nothing is deleted."""
    from evojax.training.checkpoints import WorkdirInUse, claim_workdir

    target = tmp_path / "big_disk" / "ckpts"
    (target / "2").mkdir(parents=True)
    work = tmp_path / "work"
    (work / "final").mkdir(parents=True)
    os.symlink(target, work / "checkpoints")
    with pytest.raises(WorkdirInUse, match=r"checkpoints/ -> .*big_disk/ckpts is a symbolic link"):
        claim_workdir(str(work), resume=False, overwrite=True)
    assert (target / "2").is_dir() and (work / "final").is_dir()
