"""Episodes of one MJX task/variant -> its result row: the loop eval.py (`--suite=mjx`) and the
trainer's in-training evaluation (`config.eval`) share.

`run_episodes(fn, params, episodes, num_envs, key)` calls a compiled rollout (`make_rollout`'s
fn(key, params) -> (success (B,), length (B,), frames (T, B, ...) | None, reached (B, S))) until
`episodes` episodes are done, with a fresh key per call, and keeps the first `videos` envs' frames
of the first success and first failure. `task_row(...)` turns the outcomes into the row that
results.json, the printed table and TensorBoard read: successes, the Wilson 95% interval, mean
length, throughput and where the failed episodes stopped (`envs.stages.summarize`).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from evojax import distributed
from evojax.envs import stages
from evojax.evaluation.mjx_rollout import wilson_interval


@dataclasses.dataclass
class Episodes:
    """Outcomes of `n` episodes: success (n,) bool, length (n,) int, reached (n, S) bool, and
    `videos` {'success'|'failure': (frames (T, ...) uint8, success, length, episode index)} of the
    first episode of each outcome among the recorded envs."""

    success: np.ndarray
    length: np.ndarray
    reached: np.ndarray
    videos: dict

    @property
    def n(self) -> int:
        return len(self.success)


def run_episodes(
    fn,
    params,
    episodes: int,
    num_envs: int,
    key: jax.Array,
    *,
    mesh=None,
    videos: int = 0,
) -> Episodes:
    """`episodes` episodes of the rollout `fn` in calls of `num_envs` envs (the last call's extra
    envs are dropped), call i with the i-th split of `key`. With `mesh` (several processes) the key
    is replicated on it and the outputs gathered on every host. `videos`: how many of each call's
    first envs may give a recorded episode."""
    succ, lens, reached, videos_out, n = [], [], [], {}, 0
    rng = key
    while n < episodes:
        rng, k_run = jax.random.split(rng)
        if mesh is None:
            ok, length, frames, got = jax.device_get(fn(k_run, params))
        else:
            ok, length, frames, got = distributed.fetch(
                fn(distributed.replicate(k_run, mesh), params)
            )
        take = min(num_envs, episodes - n)
        for j in range(min(take, videos) if frames is not None else 0):
            outcome = "success" if ok[j] else "failure"
            if outcome not in videos_out:
                videos_out[outcome] = (np.asarray(frames[:, j]), bool(ok[j]), int(length[j]), n + j)
        succ += list(ok[:take])
        lens += list(length[:take])
        reached += list(got[:take])
        n += take
    return Episodes(
        np.asarray(succ, bool), np.asarray(lens), np.stack(reached).astype(bool), videos_out
    )


def task_row(task: str, variant: str, stage_names, eps: Episodes, seconds: float) -> dict:
    """The result row of one task/variant: name 'task/variant', episodes, successes, success_rate,
    ci95 (Wilson), mean_length, episodes_per_s, seconds, and the stage summary (stages, reached,
    failed_at)."""
    s = int(np.sum(eps.success))
    return dict(
        name=f"{task}/{variant}",
        task=task,
        variant=variant,
        episodes=eps.n,
        successes=s,
        success_rate=s / eps.n,
        ci95=wilson_interval(s, eps.n),
        mean_length=float(np.mean(eps.length)),
        episodes_per_s=eps.n / max(seconds, 1e-9),
        seconds=seconds,
        **stages.summarize(stage_names, eps.reached, eps.success),
    )


def describe_row(row: dict) -> str:
    """One line of the printed table: name, successes, rate, interval, length, throughput and
    where the failures stopped."""
    return (
        f"{row['name']:<40} {row['successes']:>4}/{row['episodes']:<4} {row['success_rate']:6.1%}  "
        f"CI [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]  "
        f"len {row['mean_length']:.0f}  {row['episodes_per_s']:.2f} ep/s  "
        f"{stages.describe(row)}"
    )


def stage_scalars(row: dict) -> dict[str, float]:
    """TensorBoard scalars of a row: success, and per stage the fraction of episodes that reached
    it ('<task>/success', '<task>/reached_<stage>')."""
    out = {f"{row['task']}/success": row["success_rate"]}
    for name, k in zip(row["stages"], row["reached"]):
        out[f"{row['task']}/reached_{name}"] = k / row["episodes"]
    return out
