"""What a policy needs from a checkpoint, loaded in one place, and the flags that choose it.

`load_policy(DIR, attention=, seq_len=, tokenizer=)` -> `PolicyBundle` (model config with its
attention set, variables, norm stats, prompt builder, attention): eval.py, the server
(`evojax.serving.Policy.from_checkpoint`, also behind the Meta-World / LIBERO clients) read
checkpoints through it. `policy_bundle(cfg, variables, ...)` builds the same from weights in memory
(the rollout benchmark's random weights). `add_policy_args(parser)` defines the flags of these
choices (--seq-len, --attention, --embodiment) for eval.py and `python -m evojax.serving`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Mapping

from evojax import checkpoint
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
    """A checkpoint ready to act: `config` with the attention implementations set, `variables`
    {'params', 'buffers'}, `norm_stats` {embodiment: ...} or None, the `prompt_builder` of the
    length the weights were trained with, and `attention` (the towers' implementation: 'xla' or
    'cudnn')."""

    config: EvoDepthConfig
    variables: Mapping
    norm_stats: Mapping | None
    prompt_builder: PromptBuilder
    attention: str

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
    cfg: EvoDepthConfig,
    variables: Mapping,
    norm_stats: Mapping | None = None,
    *,
    attention: str = "auto",
    seq_len: int = checkpoint.REFERENCE_PROMPT_LENGTH,
    tokenizer=None,
) -> PolicyBundle:
    """The bundle of weights in memory; `attention` one of ATTENTION_CHOICES (resolved for this
    backend and the model's dtype: 'cudnn' without a GPU raises), `tokenizer` default: the
    offline-built one."""
    impl, expert_impl = resolve_attention_pair(attention, cfg.backbone.vision.dtype)
    cfg = cfg.with_attention(impl, expert_impl)
    builder = PromptBuilder.for_model(cfg, seq_len, tokenizer=tokenizer)
    return PolicyBundle(cfg, variables, norm_stats, builder, impl or "xla")


def load_policy(
    path: str, *, attention: str = "auto", seq_len: int | None = None, tokenizer=None
) -> PolicyBundle:
    """The checkpoint directory `path` as a PolicyBundle (numpy variables). `seq_len` default: the
    length the weights were trained with (`checkpoint.prompt_length`); `tokenizer` default: the one
    its tokenizer.json names (`tokenizer_from_reference`)."""
    cfg, variables, stats = checkpoint.load_checkpoint(path)
    if tokenizer is None:
        tokenizer = tokenizer_from_reference(checkpoint.tokenizer_reference(path))
    return policy_bundle(
        cfg,
        variables,
        stats,
        attention=attention,
        seq_len=seq_len or checkpoint.prompt_length(path),
        tokenizer=tokenizer,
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
        f"{checkpoint.REFERENCE_PROMPT_LENGTH})",
    )
    add_attention_arg(parser)
    parser.add_argument(
        "--embodiment",
        default=None,
        help="the checkpoint's norm_stats.json key (default: the only one)",
    )
