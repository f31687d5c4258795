"""The training loop: mesh, sharded init, freezing, optimizer, jitted step, checkpoints, logging."""

from __future__ import annotations

import json
import logging
import os
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax.core import meta
from jax.sharding import NamedSharding, PartitionSpec

from evojax import checkpoint, compile_cache, distributed, envs
from evojax.cli import name_list
from evojax.data.augment import augment_config, augment_images
from evojax.data.loader import make_training_loader
from evojax.data.prompt import PromptBuilder
from evojax.evaluation import mjx_eval
from evojax.evaluation.mjx_rollout import evojax_policy, make_rollout
from evojax.models import evo_depth as ed
from evojax.models.sharding import make_mesh, param_shardings
from evojax.training import freeze, holdout, metrics_log, towers
from evojax.training.checkpoints import RunCheckpoints, claim_workdir
from evojax.training.config_check import check_config
from evojax.training.interrupts import StopSignals, exit_status, signal_name
from evojax.training.model_config import build_model_config
from evojax.training.optimizer import lr_schedule, make_optimizer
from evojax.training.synthetic import SyntheticSource
from evojax.training.train_step import TrainState, init_train_state, make_train_step

log = logging.getLogger("evojax.train")

# the model's inputs in a training batch (what sample_chunk reads; the rest stays on the host)
SAMPLE_KEYS = (
    "images",
    "image_mask",
    "input_ids",
    "attention_mask",
    "state",
    "action_mask",
    "embodiment_id",
)


class NonFiniteError(RuntimeError):
    pass


def make_source(config, model_cfg):
    d = config.data
    if d.source == "synthetic":
        vis = model_cfg.backbone.vision
        e = model_cfg.expert
        return SyntheticSource(
            batch_size=config.batch_size,
            num_views=d.num_views,
            image_size=vis.image_size,
            seq_len=d.seq_len,
            tokens_per_image=vis.tokens_per_image,
            context_id=model_cfg.backbone.img_context_id,
            horizon=e.horizon,
            action_dim=e.per_action_dim,
            state_dim=e.state_dim,
            action_dims=min(d.action_dims, e.per_action_dim),
            seed=config.seed,
        )
    if d.source == "lerobot":
        return make_training_loader(config, model_cfg)
    raise ValueError(f"data.source must be 'synthetic' or 'lerobot', got {d.source!r}")


def _flops(cost) -> float:
    """The 'flops' entry of an XLA cost analysis (a dict, or a list of one), NaN when absent."""
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float((cost or {}).get("flops", float("nan")))


def param_table(state: TrainState) -> str:
    def count(t):
        return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(t))

    mods = sorted(set(state.trainable) | set(state.frozen))
    rows = [f"{'module':<14}{'trainable':>16}{'frozen':>16}"]
    for m in mods:
        rows.append(
            f"{m:<14}{count(state.trainable.get(m, {})):>16,}{count(state.frozen.get(m, {})):>16,}"
        )
    rows.append(f"{'total':<14}{count(state.trainable):>16,}{count(state.frozen):>16,}")
    return "\n".join(rows)


def _state_shardings(abstract_state: TrainState, param_sh: dict, labels, tx, mesh) -> TrainState:
    """Shardings of the train state: params by the rules table; the optimizer state's copies of the
    trainable tree (Adam's mu/nu) take the param shardings (`optax.tree_map_params`), its other
    leaves (counts) are replicated."""
    repl = NamedSharding(mesh, PartitionSpec())
    t_sh, f_sh = freeze.split(param_sh, labels)
    opt_sh = optax.tree_map_params(
        tx, lambda _, sh: sh, abstract_state.opt_state, t_sh, transform_non_params=lambda _: repl
    )
    rep = lambda t: jax.tree_util.tree_map(lambda _: repl, t)
    return TrainState(
        step=repl,
        trainable=t_sh,
        frozen=f_sh,
        buffers=rep(abstract_state.buffers),
        opt_state=opt_sh,
        skipped=repl,
        bad_streak=repl,
    )


def _has_cpu_backend() -> bool:
    try:
        return bool(jax.devices("cpu"))
    except RuntimeError:  # JAX_PLATFORMS without cpu
        return False


def _host_init(init, key, shardings):
    """init(key) drawn by the host CPU, then placed into `shardings` (every process draws the same
    values and keeps its shards). XLA's GPU compile of the jitted random init of the full model took
    90 s on an H100; the CPU draws it in about 27 s on 2 cores."""
    cpu = jax.local_devices(backend="cpu")[0]
    with jax.default_device(cpu):
        host = jax.tree_util.tree_map(np.asarray, jax.jit(init)(jax.device_put(key, cpu)))
    return jax.tree_util.tree_map(
        lambda x, sh: jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx]), host, shardings
    )


class Trainer:
    """Builds everything from a config; `run()` trains and returns a summary dict."""

    def __init__(self, config: ml_collections.ConfigDict):
        self.config = config
        c = config
        check_config(c)  # every bad value, one line per key, before anything is built
        compile_cache.enable(c.get("compilation_cache_dir", ""))  # before the first compile
        if c.eval.every and jax.process_count() > 1:
            raise ValueError(
                f"eval.every={c.eval.every} with {jax.process_count()} processes: the in-training "
                "rollouts run on one process's devices and cannot take the weights of a "
                "multi-process mesh. Set eval.every=0 and evaluate the checkpoints or final/ with "
                "eval.py --suite=mjx, which runs across the same processes"
            )
        claim_workdir(c.workdir, resume=bool(c.resume), overwrite=bool(c.get("overwrite", False)))
        if c.stage not in freeze.STAGE_TABLES:
            raise ValueError(f"stage must be one of {sorted(freeze.STAGE_TABLES)}, got {c.stage!r}")
        # W&B asked for but not installed: fail before building anything
        metrics_log.check_config(c)
        self.mesh = make_mesh(tuple(c.mesh_shape))
        batch_shards = self.mesh.shape["data"] * self.mesh.shape["fsdp"]
        if c.batch_size % batch_shards:
            raise ValueError(
                f"batch_size {c.batch_size} is not divisible by data×fsdp = {batch_shards}"
            )
        self.model_cfg = build_model_config(c.model)
        self.model = ed.EvoDepth(self.model_cfg)
        self.source = make_source(c, self.model_cfg)
        key = jax.random.key(c.seed)
        init_key, self.seed_key = jax.random.split(key)
        # the init's values do not depend on the attention kernel; XLA's traces anywhere
        # (no cuDNN on a CPU)
        init_fn = self._init_fn(self.model_cfg.with_attention(None))
        boxed = jax.eval_shape(init_fn, init_key)
        repl = NamedSharding(self.mesh, PartitionSpec())
        self.param_sh = param_shardings(boxed["params"], self.mesh)
        var_sh = {
            "params": self.param_sh,
            "buffers": jax.tree_util.tree_map(lambda _: repl, meta.unbox(boxed["buffers"])),
        }
        # config.init_towers: every source checked before anything is initialized
        tower_sources = towers.check_towers(
            c.get("init_towers"), meta.unbox(boxed)["params"], self.model_cfg
        )
        if (
            c.init_from
        ):  # restored straight into the shardings: no random init to compile and discard
            target = jax.tree_util.tree_map(
                lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh),
                meta.unbox(boxed),
                var_sh,
            )
            variables = checkpoint.load_variables(c.init_from, target)
            log.info("initialized weights from %s", c.init_from)
        elif c.get("host_init", True) and _has_cpu_backend():
            variables = _host_init(lambda k: meta.unbox(init_fn(k)), init_key, var_sh)
        else:
            variables = jax.jit(lambda k: meta.unbox(init_fn(k)), out_shardings=var_sh)(init_key)
        if tower_sources:  # after the init (random or init_from): each tower's subtree replaced
            variables = dict(
                variables, params=towers.restore_towers(tower_sources, variables["params"])
            )
            for name, directory in tower_sources.items():
                line = f"init_towers: {name} ({towers.TOWERS[name].prefix}/) from {directory}"
                log.info(line)
                if distributed.is_primary():
                    print(line, flush=True)
            for warning in towers.config_warnings(tower_sources, self.model_cfg):
                log.warning(warning)
                if distributed.is_primary():
                    print(f"warning: {warning}", flush=True)
        self.labels, self.tx, make_state = self._optimizer_for(variables["params"])
        # the lr of update k is lr_fn(k)
        self.lr_fn = lr_schedule(c.lr, c.warmup_steps, c.num_steps)
        abstract = jax.eval_shape(make_state, variables)
        self.state_sh = _state_shardings(abstract, self.param_sh, self.labels, self.tx, self.mesh)
        self.state = jax.jit(make_state, out_shardings=self.state_sh)(variables)
        del variables
        self.batch_sh = NamedSharding(self.mesh, PartitionSpec(("data", "fsdp")))
        distributed.check_process_rows(self.batch_sh, c.batch_size)
        self.step_fn = self._jit_step(self.model)
        self.ckpts = RunCheckpoints(
            c.workdir,
            keep=c.keep_checkpoints,
            save_every=c.ckpt_every,
            async_save=c.async_checkpoints,
        )
        self.start_step = 0
        if c.resume:
            if self.ckpts.latest_step() is None:
                raise FileNotFoundError(f"resume: no checkpoint under {self.ckpts.directory}")
            saved, meta_, self.start_step = self.ckpts.restore(
                self._abstract_state().to_checkpoint()
            )
            self.state = self.state.from_checkpoint(saved)
            self.source.set_state(
                distributed.data_state_for_process(
                    meta_,
                    jax.process_index(),
                    jax.process_count(),
                    global_position=getattr(self.source, "global_position", False),
                )
            )
            log.info("resumed from step %d", self.start_step)
        self._evaluators = None
        self._holdout = None

    def _init_fn(self, model_cfg):
        """key -> boxed variables of `model_cfg` at the run's input shapes (batch 1)."""
        c = self.config
        v, s = c.data.num_views, model_cfg.backbone.vision.image_size
        return lambda k: ed.init_variables(model_cfg, k, 1, v, image_size=s, seq_len=c.data.seq_len)

    def _optimizer_for(self, params):
        """params (or their shapes) -> (labels, optax transform, variables -> TrainState) of
        this stage."""
        c = self.config
        labels = freeze.label_params(params, freeze.STAGE_TABLES[c.stage])
        tx = make_optimizer(
            labels,
            lr=c.lr,
            warmup_steps=c.warmup_steps,
            max_steps=c.num_steps,
            weight_decay=c.weight_decay,
            b1=c.b1,
            b2=c.b2,
            eps=c.eps,
            clip_norm=c.clip_norm or None,
        )
        frozen_dtype = jnp.dtype(c.frozen_dtype) if c.frozen_dtype else None
        return labels, tx, lambda vv: init_train_state(vv, labels, tx, frozen_dtype)

    def _step(self, model, seed_key, tx=None):
        """The train step (not jitted) of `model` (with optimizer tx, default the run's)."""
        c = self.config
        augment = augment_config(
            c.get("augment"),
            enabled=bool(c.use_augmentation),
            size=self.model_cfg.backbone.vision.image_size,
        )

        def loss_fn(vars_, batch, rng):
            if augment.enabled:
                rng, k_aug = jax.random.split(rng)
                batch = dict(batch, images=augment_images(batch["images"], k_aug, augment))
            return ed.policy_loss(model, vars_, batch, rng)

        return make_train_step(loss_fn, tx or self.tx, seed_key)

    def _jit_step(self, model):
        repl = NamedSharding(self.mesh, PartitionSpec())
        return jax.jit(
            self._step(model, self.seed_key),
            in_shardings=(self.state_sh, self.batch_sh),
            out_shardings=(self.state_sh, repl),
            donate_argnums=(0,),
        )

    def model_flops_per_step(self) -> float:
        """FLOPs of one (global) train step as the model defines them, the MFU numerator: XLA's cost
        analysis of the same step lowered for the CPU, unsharded, with remat off (no recompute
        counted), layers unrolled (a scanned layer stack is a while loop whose body XLA counts
        once) and XLA attention (cuDNN's custom calls count no FLOPs). Lowered only, never compiled
        or run; the CPU because GPU lowerings have no cost analysis before compiling."""
        c_model = self.config.model.copy_and_resolve_references()
        c_model.remat, c_model.attention_impl, c_model.scan_layers = "none", "xla", False
        model_cfg = build_model_config(c_model)
        plain = lambda t: jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), t
        )
        batch = {
            k: jax.ShapeDtypeStruct(
                (np.shape(v)[0] * jax.process_count(),) + np.shape(v)[1:], np.asarray(v).dtype
            )
            for k, v in self._probe_batch().items()
        }
        with jax.default_device(jax.local_devices(backend="cpu")[0]):
            state, tx = plain(self.state), self.tx
            if (
                self.config.model.scan_layers
            ):  # the unrolled model's state: other param paths, same values
                variables = jax.eval_shape(
                    lambda k: meta.unbox(self._init_fn(model_cfg)(k)), jax.random.key(0)
                )
                _, tx, make_state = self._optimizer_for(variables["params"])
                state = jax.eval_shape(make_state, variables)
            step = jax.jit(self._step(ed.EvoDepth(model_cfg), jax.random.key(0), tx))
            return _flops(step.lower(state, batch).cost_analysis())

    def _abstract_state(self):
        return jax.tree_util.tree_map(
            lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
            self.state,
            self.state_sh,
        )

    def _device_batch(self, batch: dict) -> dict:
        """Host-local rows (all rows on one host) -> global arrays sharded over (data, fsdp)."""
        n = jax.process_count()
        return {
            k: jax.make_array_from_process_local_data(
                self.batch_sh, np.asarray(v), (np.shape(v)[0] * n,) + np.shape(v)[1:]
            )
            for k, v in batch.items()
        }

    def flops_per_step(self, compiled: bool = True) -> float:
        """XLA's FLOP count of one train step: of the compiled executable, or (cheaper, no compile)
        of the lowered HLO."""
        lowered = self.step_fn.lower(
            self._abstract_state(), self._device_batch(self._probe_batch())
        )
        return _flops(lowered.compile().cost_analysis() if compiled else lowered.cost_analysis())

    def _probe_batch(self) -> dict:
        """One host batch, for lowering (shapes and dtypes only)."""
        return self.source.batch(0) if hasattr(self.source, "batch") else next(iter(self.source))

    def evaluate(self) -> dict[str, dict]:
        """The current weights on each `config.eval.tasks` MJX task: {task: its result row
        (`mjx_eval.task_row`: success_rate, ci95, stages reached, ...)}. The rollouts are compiled
        once and take the weights as an argument; every evaluation runs the same episodes."""
        c = self.config
        if self._evaluators is None:
            builder = PromptBuilder.for_model(
                self.model_cfg, c.data.seq_len, num_views=c.data.num_views
            )
            self._evaluators = {}
            for task in name_list(c.eval.tasks):
                env = envs.make(task, image_size=c.eval.image_size)
                policy, init = evojax_policy(
                    self.model,
                    env,
                    prompt_builder=builder,
                    norm_stats=_jsonable(getattr(self.source, "norm_stats", None)),
                    num_views=c.data.num_views,
                )
                num_envs = min(c.eval.num_envs, c.eval.episodes)
                fn = make_rollout(
                    env,
                    policy,
                    init,
                    num_envs=num_envs,
                    execute_steps=c.eval.execute_steps,
                    max_steps=c.eval.max_steps or None,
                )
                self._evaluators[task] = (env, fn, num_envs)
        variables = self.state.variables()
        key = jax.random.fold_in(self.seed_key, 10**6)
        rows = {}
        for task, (env, fn, num_envs) in self._evaluators.items():
            t0 = time.perf_counter()
            eps = mjx_eval.run_episodes(fn, variables, c.eval.episodes, num_envs, key)
            rows[task] = mjx_eval.task_row(
                task, "default", env.task.stage_names, eps, time.perf_counter() - t0
            )
        return rows

    def _holdout_setup(self):
        """(windows (W,) padded to whole global batches, stage names (W,), valid (W,) bool, the
        jitted fn(state, batch, i) -> (chunk, actions, action_mask, valid) of global batch i,
        replicated)."""
        c = self.config
        source = getattr(self.source, "holdout", None)
        if source is None:
            raise ValueError("holdout_every needs held-out episodes: config.data.holdout_episodes")
        n = min(int(c.holdout_samples), len(source))
        ks = np.unique(np.round(np.linspace(0, len(source) - 1, n)).astype(np.int64))
        stages = [source.stage_name(int(k)) for k in ks]
        b = c.batch_size
        pad = -len(ks) % b
        valid = np.arange(len(ks) + pad) < len(ks)
        ks = np.concatenate([ks, np.full(pad, ks[-1])])
        key = jax.random.fold_in(self.seed_key, 2 * 10**6)
        model, num_steps = self.model, self.model_cfg.num_inference_steps

        def sample(state, batch, i):
            obs = {k: batch[k] for k in SAMPLE_KEYS}
            chunk = ed.sample_chunk(
                model, state.variables(), obs, jax.random.fold_in(key, i), num_steps=num_steps
            )
            return chunk, batch["actions"], batch["action_mask"], batch["valid"]

        repl = NamedSharding(self.mesh, PartitionSpec())
        fn = jax.jit(sample, in_shardings=(self.state_sh, self.batch_sh, repl), out_shardings=repl)
        return ks, stages + [None] * pad, valid, fn

    def holdout_metrics(self) -> dict[str, float]:
        """`holdout.holdout_mse` of the current weights: chunks sampled (num_inference_steps, a
        fixed noise) for a fixed set of held-out windows, chosen once and spread over the held-out
        episodes, in global batches of batch_size; the first eval.execute_steps actions count."""
        c = self.config
        if self._holdout is None:
            self._holdout = self._holdout_setup()
        ks, stages, valid, fn = self._holdout
        b, n, p = c.batch_size, jax.process_count(), jax.process_index()
        rows = b // n  # this process's rows of each global batch: [p·rows, (p+1)·rows)
        out = []
        for i in range(0, len(ks), b):
            mine = slice(i + p * rows, i + (p + 1) * rows)
            batch, ok = self.source.holdout_batch(ks[mine])
            host = {k: batch[k] for k in (*SAMPLE_KEYS, "actions")}
            host["valid"] = ok & valid[mine]
            out.append(jax.device_get(fn(self.state, self._device_batch(host), np.int32(i // b))))
        chunk, actions, mask, ok = (np.concatenate(x) for x in zip(*out))
        return holdout.holdout_mse(
            chunk, actions, mask, c.eval.execute_steps, stages=stages, valid=ok
        )

    def _meta(self, step: int) -> dict:
        data = self.source.get_state()  # every process's iterator position (a collective)
        return _jsonable(
            {
                "step": step,
                "data": data,
                "data_shards": distributed.allgather_json(_jsonable(data)),
                "config": self.config.to_dict(),
                "skipped": int(self.state.skipped),
                "norm_stats": getattr(self.source, "norm_stats", None),
            }
        )

    def run(self, until: int | None = None) -> dict:
        """Trains to `num_steps` (or stops after step `until`, checkpointing as an
        interruption would). SIGINT / SIGTERM stop it at the next step boundary with a checkpoint
        and SystemExit(130 / 143); a signal during the last step or the final/ export lets it
        finish, then exits the same way (`evojax.training.interrupts`)."""
        with StopSignals(enabled=jax.process_count() == 1) as self._signals:
            summary = self._run(until)
            if self._signals.signum is not None:
                print(f"interrupted ({self._signals.name}) after the last step", flush=True)
                raise SystemExit(self._signals.exit_code)
        return summary

    def _run(self, until: int | None) -> dict:
        c = self.config
        stop = c.num_steps if until is None else min(until, c.num_steps)
        primary = distributed.is_primary()  # prints and run-level files come from process 0 only
        if primary:
            print(
                f"{c.stage}: mesh {dict(self.mesh.shape)}, batch {c.batch_size}, "
                f"steps {c.num_steps}, "
                f"{jax.process_count()} process(es)"
            )
            print(param_table(self.state))
        peak = peak_flops(c)  # 0 where no peak is known (the CPU): no MFU
        with_mfu = bool(peak) and bool(c.get("mfu_estimate", False))  # lowers a second train step
        step_flops = float("nan")  # MFU counts the model's FLOPs, not remat's recompute
        if with_mfu:
            try:
                step_flops = self.model_flops_per_step()
            except Exception as e:  # cost analysis is best-effort on some backends
                log.warning("no FLOP estimate for MFU: %s", e)
        # TensorBoard, and W&B if asked for
        writer = metrics_log.open_writer(c, _jsonable(c.to_dict()))
        exit_code = 1  # what the W&B run is finished with unless the loop ends normally
        losses = []
        t_last, n_last = time.perf_counter(), self.start_step
        # opened once the first step has compiled, so its ETA leaves compiling out
        progress = _NoProgress()
        self.eval_history = []
        self.holdout_history = []
        step = self.start_step

        def account(s: int, metrics: dict) -> None:
            """Host side of step s (waits for it): non-finite streak, loss, logging."""
            nonlocal t_last, n_last
            if int(metrics["bad_streak"]) >= c.max_bad_steps:
                raise NonFiniteError(
                    f"{c.max_bad_steps} non-finite steps in a row at step {s}; "
                    f"last good checkpoint: {self.ckpts.latest_step()}"
                )
            loss = float(metrics["loss"])
            losses.append(loss)
            progress.update(1)
            if s % c.log_every == 0 or s == c.num_steps:
                dt = time.perf_counter() - t_last
                sps = (s - n_last) * c.batch_size / max(dt, 1e-9)
                lr = float(self.lr_fn(s - 1))
                scalars = {
                    "loss": loss,
                    "grad_norm": float(metrics["grad_norm"]),
                    "lr": lr,
                    "samples_per_s": sps,
                    "skipped": int(metrics["skipped"]),
                }
                shown = {"loss": f"{loss:#.4g}", "lr": f"{lr:.2e}"}
                if s > n_last:  # no step timed yet at the first step's log
                    shown["samples/s"] = f"{sps:.1f}"
                if with_mfu:
                    scalars["mfu"] = step_flops * sps / c.batch_size / peak
                    shown["MFU"] = f"{scalars['mfu']:.1%}"
                progress.set_postfix(**shown)
                if (
                    not c.progress and primary
                ):  # logs of unattended runs still show how training goes
                    left = (
                        f", {(c.num_steps - s) * c.batch_size / sps / 60:.1f} min left"
                        if s > n_last
                        else ""
                    )
                    print(
                        f"step {s}/{c.num_steps}: "
                        + ", ".join(f"{k} {v}" for k, v in shown.items())
                        + left,
                        flush=True,
                    )
                writer.scalars("train", scalars, s)
                t_last, n_last = time.perf_counter(), s

        # Step s's metrics are read after step s+1 is queued, so the device never waits for the host
        # between steps; evaluation and checkpoints (which need step s's state) read them first.
        pending = None
        step_fn = self.step_fn
        try:
            while step < stop:
                self._signals.check()  # a signal since the last step: the interrupt path below
                batch = self._device_batch(next(self.source))
                first = step == self.start_step
                if first:
                    if primary:
                        print(
                            "compiling the train step (the first step waits for XLA)...", flush=True
                        )
                    t_compile = time.perf_counter()
                    if jax.process_count() > 1:
                        # compile times differ across processes; the first step's collectives
                        # must not wait
                        step_fn = step_fn.lower(self.state, batch).compile()
                        distributed.sync("train_step_compiled")
                self.state, metrics = step_fn(self.state, batch)
                step += 1
                if first:
                    jax.block_until_ready(metrics)
                    if primary:
                        print(
                            f"first step done in {time.perf_counter() - t_compile:.0f} s",
                            flush=True,
                        )
                    progress = _progress(self.start_step, c.num_steps, c.progress and primary)
                    t_last, n_last = time.perf_counter(), step
                if pending is not None:
                    account(*pending)
                pending = (step, metrics)
                evaluate = bool(c.eval.every) and step % c.eval.every == 0
                held_out = bool(c.get("holdout_every", 0)) and (
                    step % c.holdout_every == 0 or step == c.num_steps
                )
                save = step % c.ckpt_every == 0 and step < stop
                if evaluate or held_out or save or step == stop:
                    account(*pending)
                    pending = None
                if evaluate:
                    rows = self.evaluate()
                    self.eval_history.append((step, rows))
                    if primary:
                        for row in rows.values():
                            print(f"step {step}: eval {mjx_eval.describe_row(row)}", flush=True)
                    scalars = {}
                    for row in rows.values():
                        scalars.update(mjx_eval.stage_scalars(row))
                    writer.scalars("eval", scalars, step)
                if held_out:
                    mse = self.holdout_metrics()
                    self.holdout_history.append((step, mse))
                    if primary:
                        print(f"step {step}: holdout {holdout.describe(mse)}", flush=True)
                    writer.scalars("holdout", mse, step)
                if save:
                    self.ckpts.save(step, self.state.to_checkpoint(), self._meta(step))
            exit_code = 0
        except KeyboardInterrupt as e:  # `interrupts.Interrupted`, or a KeyboardInterrupt raised
            exit_code = exit_status(e)  # where no handler was installed
            print(
                f"\ninterrupted ({signal_name(e)}) at step {step}: saving a checkpoint", flush=True
            )
            with self._signals.finishing(f"the checkpoint of step {step}"):
                self.ckpts.save(step, self.state.to_checkpoint(), self._meta(step), force=True)
                self.ckpts.close()
            raise SystemExit(exit_code) from None
        finally:
            progress.close()
            writer.close(exit_code)
        with self._signals.finishing(f"the checkpoint of step {step}"):
            self.ckpts.save(step, self.state.to_checkpoint(), self._meta(step), force=True)
            self.ckpts.close()
        if step < c.num_steps:
            return {
                "steps": step,
                "final_loss": losses[-1] if losses else None,
                "losses": losses,
                "skipped": int(self.state.skipped),
            }
        variables = distributed.fetch(self.state.variables())  # every process joins the gather
        summary = {
            "steps": step,
            "final_loss": losses[-1] if losses else None,
            "losses": losses,
            "skipped": int(self.state.skipped),
        }
        if primary:
            with self._signals.finishing("the final/ export"):
                self._write_final(step, variables, summary)
        distributed.sync("evojax_final_written")
        return summary

    def _write_final(self, step: int, variables: dict, summary: dict) -> None:
        """WORKDIR/final (the weights for eval.py / the next stage, replaced atomically) and
        WORKDIR/summary.json."""
        c = self.config
        norm_stats = _jsonable(getattr(self.source, "norm_stats", None))
        checkpoint.Checkpoint(
            self.model_cfg,
            variables,
            norm_stats=norm_stats,
            prompt_length=int(c.data.seq_len),
            training={"step": step, "stage": c.stage, "config": c.to_dict()},
        ).save(os.path.join(c.workdir, checkpoint.FINAL), overwrite=True)
        path = os.path.join(c.workdir, "summary.json")
        with open(path + ".tmp", "w") as f:
            json.dump({k: v for k, v in summary.items() if k != "losses"}, f, indent=2)
        os.replace(path + ".tmp", path)


def peak_flops(config) -> float:
    """Peak FLOP/s of all devices for the MFU estimate; 0 where none is known (config 0, or a CPU:
    `peak_tflops_per_device` is an accelerator's figure)."""
    if config.peak_tflops_per_device <= 0 or jax.default_backend() == "cpu":
        return 0.0
    return config.peak_tflops_per_device * 1e12 * jax.device_count()


def _jsonable(x):
    """numpy arrays/scalars and tuples inside -> lists and Python numbers (for orbax's
    JSON items)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


class _NoProgress:
    def update(self, n):
        pass

    def set_postfix(self, **kw):
        pass

    def close(self):
        pass


def _progress(start: int, total: int, enabled: bool):
    if not enabled:
        return _NoProgress()
    from tqdm import tqdm

    return tqdm(total=total, initial=start, desc="train", dynamic_ncols=True)
