"""Per-stage freezing as one regex table over '/'-joined param paths -> 'trainable' | 'frozen' labels.

First matching pattern wins; every table ends with a catch-all so every path gets a label. Paths look
like `vlm/vision/vision_model/layers_3/attn/q/kernel`, `idem/blocks_0/...`, `sem/proj/kernel`,
`action_head/transformer_blocks_0/...`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import jax

TRAINABLE, FROZEN = "trainable", "frozen"

# The reference recipe (its freeze logic since commit a15aeec): stage 1 trains SEM + action head,
# stage 2 adds the DA3 module (IDEM), stage 3 trains everything.
STAGE_TABLES: dict[str, tuple[tuple[str, str], ...]] = {
    "stage1": ((r"^sem/", TRAINABLE), (r"^action_head/", TRAINABLE), (r".*", FROZEN)),
    "stage2": (
        (r"^sem/", TRAINABLE),
        (r"^action_head/", TRAINABLE),
        (r"^idem/", TRAINABLE),
        (r".*", FROZEN),
    ),
    "stage3": ((r".*", TRAINABLE),),
    # From-scratch runs (configs/sim_scratch.py): everything but the token embedding, which stays at its
    # random init (distinct tokens suffice for a handful of instructions; 151k rows of Adam state saved).
    "scratch": ((r"^vlm/embed_tokens/", FROZEN), (r".*", TRAINABLE)),
}


def path_str(path) -> str:
    parts = []
    for k in path:
        parts.append(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))))
    return "/".join(parts)


def label_params(params, table: Sequence[tuple[str, str]]):
    """A tree of labels with the structure of `params` (a plain nested dict)."""
    compiled = [(re.compile(p), lab) for p, lab in table]
    for _, lab in table:
        if lab not in (TRAINABLE, FROZEN):
            raise ValueError(f"freeze table label {lab!r} is not {TRAINABLE!r} or {FROZEN!r}")

    def one(path, _):
        s = path_str(path)
        for pat, lab in compiled:
            if pat.search(s):
                return lab
        raise ValueError(f"no freeze rule matches param {s!r}; end the table with ('.*', ...)")

    return jax.tree_util.tree_map_with_path(one, params)


def split(params, labels):
    """-> (trainable, frozen): two nested dicts with disjoint leaves (absent subtrees dropped)."""

    def pick(tree, lab_tree, want):
        if isinstance(tree, dict):
            out = {k: pick(v, lab_tree[k], want) for k, v in tree.items()}
            return {
                k: v
                for k, v in out.items()
                if v is not None and not (isinstance(v, dict) and not v)
            }
        return tree if lab_tree == want else None

    return pick(params, labels, TRAINABLE), pick(params, labels, FROZEN)


def merge(a: dict, b: dict) -> dict:
    """Union of two nested dicts with disjoint leaves."""
    out = dict(a)
    for k, v in b.items():
        if k in out:
            if not (isinstance(out[k], dict) and isinstance(v, dict)):
                raise ValueError(f"merge: key {k!r} present in both trees")
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out
