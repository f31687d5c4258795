"""Per-stage freezing as one regex table over '/'-joined param paths
-> 'trainable' | 'frozen' labels.

First matching pattern wins; every table ends with a catch-all so every path gets a label. Paths
look like `vlm/vision/vision_model/layers_3/attn/q/kernel`, `idem/blocks_0/...`, `sem/proj/kernel`,
`action_head/transformer_blocks_0/...`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import jax
import optax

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
    # From-scratch runs (configs/sim_scratch.py): everything but the token embedding, which stays at
    # its random init (distinct tokens suffice for a handful of instructions; 151k rows of Adam
    # state saved).
    "scratch": ((r"^vlm/embed_tokens/", FROZEN), (r".*", TRAINABLE)),
    # The reference's three stages for a model whose towers (vlm/vision/, idem/) are pretrained but
    # whose language model is not (configs/sim_stage1..3.py: the small preset's LLM starts at random
    # init). The reference freezes the LLM until stage 3 because it is pretrained; a random LLM
    # frozen for stages 1 and 2 would give SEM and the action expert random features of the vision
    # tokens and the prompt to align to, so these tables train it from stage 1 on, with SEM and the
    # action expert. The pretrained towers are frozen as the reference freezes them (vision until
    # stage 3, IDEM in stage 1), and the random token embedding stays frozen throughout, as in
    # 'scratch'.
    "stage1_scratch_lm": (
        (r"^sem/", TRAINABLE),
        (r"^action_head/", TRAINABLE),
        (r"^vlm/language_model/", TRAINABLE),
        (r".*", FROZEN),
    ),
    "stage2_scratch_lm": (
        (r"^sem/", TRAINABLE),
        (r"^action_head/", TRAINABLE),
        (r"^vlm/language_model/", TRAINABLE),
        (r"^idem/", TRAINABLE),
        (r".*", FROZEN),
    ),
}
STAGE_TABLES["stage3_scratch_lm"] = STAGE_TABLES["scratch"]  # everything but the token embedding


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
    """-> (trainable, frozen): two trees of the structure of `params`, each holding the leaves of
    its label and `optax.MaskedNode()` (an empty node) where the other holds one. The gradient, the
    optimizer state and the updates have the structure of `trainable`, so `multi_transform`'s
    masks of `labels` line up with them leaf for leaf and frozen leaves never reach it."""

    def pick(want):
        return jax.tree_util.tree_map(
            lambda lab, x: x if lab == want else optax.MaskedNode(), labels, params
        )

    return pick(TRAINABLE), pick(FROZEN)


def _masked(x) -> bool:
    return isinstance(x, optax.MaskedNode)


def merge(trainable, frozen):
    """The full tree of two `split` halves: at each leaf, the half that holds it."""

    def one(a, b):
        if _masked(a) == _masked(b):
            raise ValueError("merge: a leaf is held by both halves or by neither")
        return b if _masked(a) else a

    return jax.tree_util.tree_map(one, trainable, frozen, is_leaf=_masked)


def held(tree):
    """A `split` half as nested dicts of the leaves it holds (subtrees of MaskedNodes only
    dropped): the layout of the halves in train-state checkpoints."""
    if not isinstance(tree, dict):
        return tree
    out = {k: held(v) for k, v in tree.items()}
    return {k: v for k, v in out.items() if not (_masked(v) or (isinstance(v, dict) and not v))}
