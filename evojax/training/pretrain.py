"""Tower pretraining on the simulator's truth: `python train.py --config=pretrain_depth` (IDEM ->
the renderer's depth) and `--config=pretrain_vision` (InternViT + mlp1 -> per-pixel classes).

Data: `evojax.envs.pretrain_scenes` pools, rendered once at the start: `scenes_per_env` scenes of
every (task, variant) env named by `config.pretrain.tasks` / `variants` ('all': the whole suite),
and a held-out pool of `heldout_per_env` other layouts (another key) for the metrics. Views: the
policy's cameras plus `extra_views` random viewpoints. Model: `evojax.models.pretrain_heads` on
the tower of the policy preset (`config.model`, the policy's own settings section), trained with
AdamW, warm-up and cosine decay, batches drawn uniformly from the pool.

Depth: the head predicts log-depth; the loss is the mean |log d̂ − log d| over pixels that see a
geom; metrics AbsRel = mean |d̂ − d| / d and δ1 = share of pixels with max(d̂/d, d/d̂) < 1.25.
Segmentation: per-pixel cross-entropy over `SEG_CLASSES`; metrics pixel accuracy and IoU per
class (mIoU over the classes present in the held-out pool).

Writes into WORKDIR (atomically, each file): `final/`, an evojax checkpoint of the whole policy
model of that preset whose params are a fresh init (`config.seed`) except the pretrained tower,
at the policy's own param path (`idem` or `vlm/vision`), so a policy run starts from it with
`config.init_towers`; its training.json holds the pretraining record (target, steps, held-out
metrics); `head.npz` (the head's params, numpy arrays); `metrics.json` (held-out metrics at every
evaluation); `pictures/<view>.png` per view: held-out input, truth and prediction side by side.
"""

from __future__ import annotations

import json
import math
import os
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax.core import meta
from flax.traverse_util import flatten_dict, unflatten_dict

from evojax import checkpoint, envs
from evojax.cli import name_list
from evojax.envs import pretrain_scenes as ps
from evojax.models.evo_depth import init_variables
from evojax.models.pretrain_heads import DepthPretrainModel, VisionPretrainModel
from evojax.training.model_config import build_model_config

TARGETS = {"depth": "idem", "segmentation": "vision"}  # pretraining target -> the tower trained
HEAD = "head"  # the head's top-level param name (everything else is the tower)
DELTA1 = 1.25
PICTURE_MIN_SIDE = 160  # pictures: small views are enlarged (pixel repeat) to at least this


def pretrain_problems(config) -> list[str]:
    """One line per bad key of a pretraining config."""
    out = []
    p = config.get("pretrain")
    target = p.get("target") if p is not None else None
    if target not in TARGETS:
        out.append(f"config.pretrain.target: expected one of {tuple(TARGETS)}, got {target!r}")
    for key, low in (
        ("pretrain.scenes_per_env", 1),
        ("pretrain.heldout_per_env", 1),
        ("pretrain.extra_views", 0),
        ("pretrain.pictures", 1),
        ("batch_size", 1),
        ("num_steps", 1),
        ("warmup_steps", 0),
        ("log_every", 1),
        ("eval.every", 0),
    ):
        node = config
        for part in key.split("."):
            node = node.get(part) if hasattr(node, "get") else None
        if not isinstance(node, int) or isinstance(node, bool) or node < low:
            out.append(f"config.{key}: expected an int >= {low}, got {node!r}")
    lr = config.get("lr")
    if not isinstance(lr, (int, float)) or not math.isfinite(lr) or lr <= 0:
        out.append(f"config.lr: expected a finite learning rate > 0, got {lr!r}")
    try:
        build_model_config(config.model)
    except ValueError as e:
        out.append(str(e))
    return out


def scene_envs(pre, image_size: int) -> list:
    """The (task, variant) envs of the pool, rendering at image_size."""
    tasks = list(envs.TASKS) if pre.tasks == "all" else name_list(str(pre.tasks))
    unknown = [t for t in tasks if t not in envs.TASKS]
    if unknown:
        raise ValueError(f"config.pretrain.tasks: unknown {unknown}; have {sorted(envs.TASKS)}")
    out = []
    for t in tasks:
        have = envs.task_variants(t)
        wanted = name_list(str(pre.variants))
        variants = have if pre.variants == "all" else [v for v in wanted if v in have]
        for v in variants:
            out.append(
                envs.make(
                    t, variant=v, image_size=image_size, randomize_table=bool(pre.randomize_table)
                )
            )
    if not out:
        raise ValueError(
            f"config.pretrain: no env for tasks {pre.tasks!r}, variants {pre.variants!r}"
        )
    return out


def _model(cfg, target):
    if target == "depth":
        return DepthPretrainModel(cfg), cfg.idem.image_size
    return VisionPretrainModel(cfg, len(ps.SEG_CLASSES)), cfg.backbone.vision.image_size


def loss_fn(target, out, batch):
    if target == "depth":
        d = batch["depth"]
        valid = d > 0
        err = jnp.abs(out - jnp.log(jnp.where(valid, d, 1.0)))
        return jnp.sum(jnp.where(valid, err, 0.0)) / jnp.maximum(valid.sum(), 1)
    logp = jax.nn.log_softmax(out, -1)
    labels = batch["classes"].astype(jnp.int32)
    return -jnp.mean(jnp.take_along_axis(logp, labels[..., None], -1))


def metric_sums(target, out, batch, rows) -> dict:
    """Sums over the batch's rows where `rows` (B,) bool holds, combined by `finish_metrics`."""
    if target == "depth":
        d = batch["depth"]
        valid = (d > 0) & rows[:, None, None, None]
        pred = jnp.exp(out)
        safe = jnp.where(valid, d, 1.0)
        ratio = jnp.maximum(pred / safe, safe / pred)
        return {
            "pixels": valid.sum(),
            "abs_rel": jnp.sum(jnp.where(valid, jnp.abs(pred - d) / safe, 0.0)),
            "delta1": jnp.sum(valid & (ratio < DELTA1)),
            "log_l1": jnp.sum(jnp.where(valid, jnp.abs(out - jnp.log(safe)), 0.0)),
        }
    k = len(ps.SEG_CLASSES)
    pred = jnp.argmax(out, -1).reshape(1, -1)
    labels = batch["classes"].astype(jnp.int32)
    valid = jnp.broadcast_to(rows.reshape((-1,) + (1,) * (labels.ndim - 1)), labels.shape)
    y = jnp.where(valid, labels, -1).reshape(1, -1)  # -1: a padded row, in no class
    pred = jnp.where(y >= 0, pred, -1)
    cls = jnp.arange(k)[:, None]
    return {
        "pixels": valid.sum(),
        "correct": jnp.sum((pred == y) & (y >= 0)),
        "intersection": jnp.sum((pred == cls) & (y == cls), 1),
        "union": jnp.sum((pred == cls) | (y == cls), 1),
        "present": jnp.sum(y == cls, 1),
    }


def finish_metrics(target, sums: dict) -> dict:
    s = {k: np.asarray(v, np.float64) for k, v in sums.items()}
    n = max(float(s["pixels"]), 1.0)
    if target == "depth":
        return {
            "abs_rel": float(s["abs_rel"] / n),
            "delta1": float(s["delta1"] / n),
            "log_l1": float(s["log_l1"] / n),
        }
    iou = s["intersection"] / np.maximum(s["union"], 1.0)
    present = s["present"] > 0
    out = {"pixel_accuracy": float(s["correct"] / n), "miou": float(iou[present].mean())}
    out.update({f"iou_{c}": float(iou[i]) for i, c in enumerate(ps.SEG_CLASSES) if present[i]})
    return out


def _pool_batch(pool, idx, target):
    keys = ("rgb", "depth") if target == "depth" else ("rgb", "classes")
    return {k: pool[k][idx] for k in keys}


def _depth_image(d, lo, hi):
    x = np.clip((np.log(np.maximum(d, 1e-3)) - lo) / max(hi - lo, 1e-6), 0, 1)
    g = (255 * (1 - x)).astype(np.uint8)  # near = bright
    return np.where((d > 0)[..., None], np.stack([g, g, g], -1), 0).astype(np.uint8)


PALETTE = np.array(
    [
        [150, 180, 220],
        [140, 110, 80],
        [90, 90, 100],
        [255, 140, 0],
        [180, 60, 200],
        [240, 240, 240],
    ],
    np.uint8,
)


def write_pictures(directory, target, pool, pred, view_names) -> list[str]:
    """pictures/<view>.png: a row per held-out scene: input | truth | prediction."""
    from PIL import Image

    os.makedirs(directory, exist_ok=True)
    paths = []
    n = pred.shape[0]
    for v, name in enumerate(view_names):
        rows = []
        for i in range(n):
            rgb = pool["rgb"][i, v]
            if target == "depth":
                d = pool["depth"][i, v]
                lo, hi = np.log(max(d[d > 0].min(), 1e-3)), np.log(d.max())
                truth, guess = _depth_image(d, lo, hi), _depth_image(np.exp(pred[i, v]), lo, hi)
            else:
                truth = PALETTE[pool["classes"][i, v]]
                guess = PALETTE[np.argmax(pred[i, v], -1)]
            row = np.concatenate([rgb, truth, guess], 1)
            zoom = max(1, PICTURE_MIN_SIDE // rgb.shape[0])
            rows.append(np.repeat(np.repeat(row, zoom, 0), zoom, 1))
        path = os.path.join(directory, f"{name}.png")
        tmp = path + ".tmp.png"
        Image.fromarray(np.concatenate(rows, 0)).save(tmp)
        os.replace(tmp, path)
        paths.append(path)
    return paths


def _atomic_json(path, value):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(value, f, indent=1)
    os.replace(tmp, path)


def run(config: ml_collections.ConfigDict) -> dict:
    """Pretrains the tower of config.pretrain.target; returns {'steps', 'final_loss', 'metrics',
    'checkpoint'}."""
    problems = pretrain_problems(config)
    if problems:
        raise ValueError("invalid pretraining config:\n" + "\n".join(f"  {p}" for p in problems))
    c, pre = config, config.pretrain
    target = pre.target
    cfg = build_model_config(c.model)
    model, size = _model(cfg, target)
    final_dir = os.path.join(c.workdir, "final")
    if os.path.exists(final_dir) and not c.get("overwrite", False):
        raise FileExistsError(f"{final_dir} exists (set config.overwrite=True to replace it)")
    os.makedirs(c.workdir, exist_ok=True)

    t0 = time.time()
    env_list = scene_envs(pre, size)
    key = jax.random.PRNGKey(c.seed)
    pool = ps.scene_pool(env_list, jax.random.fold_in(key, 1), pre.scenes_per_env, pre.extra_views)
    held = ps.scene_pool(env_list, jax.random.fold_in(key, 2), pre.heldout_per_env, pre.extra_views)
    n_pool, n_views = pool["rgb"].shape[:2]
    print(
        f"pretrain {target}: {len(env_list)} envs, {n_pool} scenes of {n_views} views "
        f"({size}²; held out {held['rgb'].shape[0]}), rendered in {time.time() - t0:.0f} s",
        flush=True,
    )

    variables = model.init(jax.random.fold_in(key, 3), jnp.asarray(pool["rgb"][:1]))
    params = meta.unbox(variables["params"])
    sched = optax.warmup_cosine_decay_schedule(
        0.0, c.lr, max(c.warmup_steps, 1), max(c.num_steps, c.warmup_steps + 1), c.lr * 0.05
    )
    tx = optax.adamw(sched, weight_decay=c.weight_decay)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, batch):
        def f(p):
            return loss_fn(target, model.apply({"params": p}, batch["rgb"]), batch)

        loss, grads = jax.value_and_grad(f)(params)
        upd, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, upd), opt, loss

    predict = jax.jit(lambda p, rgb: model.apply({"params": p}, rgb))
    measure = jax.jit(lambda p, b, rows: metric_sums(target, predict(p, b["rgb"]), b, rows))

    def evaluate(p):
        """Held-out metrics, in batches of batch_size (the last one padded with rows that count
        nothing, so one compile)."""
        sums, n = None, held["rgb"].shape[0]
        for s in range(0, n, c.batch_size):
            idx = np.arange(s, s + c.batch_size)
            rows = idx < n
            part = jax.device_get(
                measure(p, _pool_batch(held, np.minimum(idx, n - 1), target), rows)
            )
            sums = part if sums is None else jax.tree.map(np.add, sums, part)
        return finish_metrics(target, sums)

    rng = np.random.default_rng(c.seed)
    history, loss = [], None
    t1 = time.time()
    for i in range(1, c.num_steps + 1):
        idx = rng.integers(0, n_pool, c.batch_size)
        params, opt, loss = step(params, opt, _pool_batch(pool, idx, target))
        if i % c.log_every == 0 or i == c.num_steps:
            rate = i * c.batch_size / max(time.time() - t1, 1e-9)
            print(
                f"step {i}/{c.num_steps}: loss {float(loss):.4g}, {rate:.1f} scenes/s", flush=True
            )
        if (c.eval.every and i % c.eval.every == 0) or i == c.num_steps:
            m = evaluate(params)
            history.append({"step": i, **m})
            print(
                f"step {i}: held out " + ", ".join(f"{k} {v:.4g}" for k, v in m.items()), flush=True
            )
            _atomic_json(os.path.join(c.workdir, "metrics.json"), history)

    k = min(pre.pictures, held["rgb"].shape[0])
    pred = np.asarray(predict(params, held["rgb"][:k]))
    names = [*env_list[0].cameras, *(f"random_view_{j}" for j in range(pre.extra_views))]
    write_pictures(
        os.path.join(c.workdir, "pictures"),
        target,
        {x: v[:k] for x, v in held.items()},
        pred,
        names,
    )

    flat = flatten_dict(jax.device_get(params), sep="/")
    head = {k: np.asarray(v) for k, v in flat.items() if k.split("/")[0] == HEAD}
    tmp = os.path.join(c.workdir, "head.tmp.npz")
    np.savez(tmp, **head)
    os.replace(tmp, os.path.join(c.workdir, "head.npz"))

    full = jax.device_get(meta.unbox(init_variables(cfg, jax.random.fold_in(key, 4))))
    merged = flatten_dict(full["params"], sep="/")
    tower = {k: v for k, v in flat.items() if k.split("/")[0] != HEAD}
    for k_, v in tower.items():
        if k_ not in merged or merged[k_].shape != v.shape:
            raise RuntimeError(f"pretrained tower param {k_} {v.shape} is not in the policy model")
        merged[k_] = np.asarray(v, merged[k_].dtype)
    variables = {"params": unflatten_dict(merged, sep="/"), "buffers": full.get("buffers", {})}
    record = {
        "pretrain": target,
        "tower": TARGETS[target],
        "step": c.num_steps,
        "final_loss": float(loss),
        "metrics": history[-1],
        "config": c.to_dict(),
    }
    checkpoint.Checkpoint(cfg, variables, training=record).save(
        final_dir, overwrite=bool(c.get("overwrite", False))
    )
    print(f"pretrained {TARGETS[target]} saved to {final_dir}", flush=True)
    return {
        "steps": c.num_steps,
        "final_loss": float(loss),
        "metrics": history[-1],
        "checkpoint": final_dir,
    }
