"""What a policy needs from a checkpoint, built in one place, and the flags that choose it.

`policy_bundle(Checkpoint, attention=, seq_len=, tokenizer=)` -> `PolicyBundle` (the record, its
model config with the attention set, the prompt builder of the trained length, attention);
`load_policy(DIR, ...)` does the same for `Checkpoint.load(DIR)`: eval.py, the server
(`evojax.serving.Policy.from_checkpoint`, also behind the Meta-World / LIBERO clients) read
checkpoints through it, and the rollout benchmark bundles random weights in memory
(`Checkpoint(cfg, variables)`). `add_policy_args(parser)` defines the flags of these choices
(--seq-len, --attention, --embodiment) for eval.py and `python -m evojax.serving`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Mapping

from evojax.checkpoint import REFERENCE_PROMPT_LENGTH, Checkpoint
from evojax.data.prompt import PromptBuilder
from evojax.data.tokenizer import load_tokenizer
from evojax.models.evo_depth import EvoDepthConfig
from evojax.models.layers import ATTENTION_CHOICES, resolve_attention_pair

ATTENTION_HELP = (
    "the model's attention: auto = cuDNN's fused kernel on GPUs for bf16/fp16 models (XLA's "
    "materializes every score matrix) and XLA's for the action expert, else XLA's"
)


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyBundle:
    """A checkpoint ready to act: the `checkpoint` record, its `config` with the attention
    implementations set, the `prompt_builder` of the length chosen (by default the one the weights
    were trained with), and `attention` (the towers' implementation: 'xla' or 'cudnn')."""

    checkpoint: Checkpoint
    config: EvoDepthConfig
    prompt_builder: PromptBuilder
    attention: str

    @property
    def variables(self) -> Mapping:
        """{'params', 'buffers'}."""
        return self.checkpoint.variables

    @property
    def norm_stats(self) -> Mapping | None:
        """{embodiment: ...} or None."""
        return self.checkpoint.norm_stats

    @property
    def seq_len(self) -> int:
        """The prompt length in tokens."""
        return self.prompt_builder.max_length


def tokenizer_from_reference(ref: str | None):
    """The tokenizer a checkpoint's tokenizer.json names: a local directory that exists is loaded
    (checked against the expected ids); a hub name (nothing is fetched) or none gives the
    offline-built InternVL3-1B tokenizer."""
    if ref and os.path.exists(os.path.expanduser(ref)):
        return load_tokenizer(ref)
    return load_tokenizer()


def policy_bundle(
    ck: Checkpoint, *, attention: str = "auto", seq_len: int | None = None, tokenizer=None
) -> PolicyBundle:
    """The bundle of the record `ck`; `attention` one of ATTENTION_CHOICES (resolved for this
    backend and the model's dtype: 'cudnn' without a GPU raises); `seq_len` default: the length the
    weights were trained with (`ck.seq_len`); `tokenizer` default: the one `ck.tokenizer` names
    (`tokenizer_from_reference`)."""
    impl, expert_impl = resolve_attention_pair(attention, ck.config.backbone.vision.dtype)
    cfg = ck.config.with_attention(impl, expert_impl)
    if tokenizer is None:
        tokenizer = tokenizer_from_reference(ck.tokenizer)
    builder = PromptBuilder.for_model(cfg, seq_len or ck.seq_len, tokenizer=tokenizer)
    return PolicyBundle(ck, cfg, builder, impl or "xla")


def load_policy(
    path: str, *, attention: str = "auto", seq_len: int | None = None, tokenizer=None
) -> PolicyBundle:
    """The checkpoint directory `path` as a PolicyBundle (numpy variables; `policy_bundle`'s
    defaults)."""
    return policy_bundle(
        Checkpoint.load(path), attention=attention, seq_len=seq_len, tokenizer=tokenizer
    )


def add_attention_arg(parser: argparse.ArgumentParser) -> None:
    """--attention (ATTENTION_CHOICES, default auto)."""
    parser.add_argument(
        "--attention", choices=ATTENTION_CHOICES, default="auto", help=ATTENTION_HELP
    )


def add_policy_args(parser: argparse.ArgumentParser) -> None:
    """The flags of `load_policy` and the norm-stats choice: --seq-len, --attention, --embodiment
    (args.seq_len, args.attention, args.embodiment)."""
    parser.add_argument(
        "--seq-len",
        type=int,
        default=None,
        help="prompt length in tokens (default: the checkpoint's training length, else "
        f"{REFERENCE_PROMPT_LENGTH})",
    )
    add_attention_arg(parser)
    parser.add_argument(
        "--embodiment",
        default=None,
        help="the checkpoint's norm_stats.json key (default: the only one)",
    )
