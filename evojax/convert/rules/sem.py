"""The 'sem' unit: conversion rules of SEM, the depth-feature FiLM generator (`params/sem`:
proj, norm, proj_c), torch keys as in the reference's `dpt_linear_film`."""

from __future__ import annotations

import numpy as np

from evojax.convert.rules.base import Rule, dense, ln, register


def _init(ucfg):
    return (
        lambda m, z, mask: m.sem(z, mask),
        (np.zeros((1, 1, 4, ucfg.sem.in_dim), np.float32), np.ones((1, 1), bool)),
    )


@register("sem", config=lambda cfg: cfg.sem, init=_init)
def sem_rules(tprefix: str, jprefix: str = "params/sem") -> list[Rule]:
    t, j = tprefix, jprefix
    return (
        dense(t + "proj", f"{j}/proj")
        + ln(t + "norm", f"{j}/norm")
        + dense(t + "proj_c.0", f"{j}/proj_c")
    )
