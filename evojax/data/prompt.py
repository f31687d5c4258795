"""The Evo-Depth prompt, tokenized in batches.

Reference string: "Image-1: <image>\\nImage-2: <image>\\n...Image-V: <image>\\n"
+ instruction.strip(), each <image> = <img> + <IMG_CONTEXT> x tokens_per_image + </img>; no BOS,
no chat template, right-padded with <|endoftext|> to max_length. Special tokens split the text, so
the constant image prefix (up to the last </img>) is tokenized once and "\\n" + instruction
separately.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
from tokenizers import Tokenizer

from evojax.data.tokenizer import (
    IMG_CONTEXT_ID,
    IMG_CONTEXT_TOKEN,
    IMG_END_ID,
    IMG_END_TOKEN,
    IMG_START_ID,
    IMG_START_TOKEN,
    PAD_ID,
    load_tokenizer,
)

_IMAGE_TOKENS = (IMG_START_TOKEN, IMG_END_TOKEN, IMG_CONTEXT_TOKEN)


def image_block(tokens_per_image: int) -> str:
    """The text an `<image>` placeholder expands to."""
    return IMG_START_TOKEN + IMG_CONTEXT_TOKEN * tokens_per_image + IMG_END_TOKEN


def prompt_text(instruction: str, num_views: int = 3, tokens_per_image: int = 256) -> str:
    """The reference's full prompt string for one instruction (for joint tokenization)."""
    views = "".join(
        f"Image-{k}: {image_block(tokens_per_image)}\n" for k in range(1, num_views + 1)
    )
    return views + instruction.strip()


class PromptBuilder:
    """Batched prompt tokenization with a cached image prefix.

    `encode(instructions)` -> {"input_ids": int32 (B, max_length), "attention_mask": bool (B,
    max_length)}. For V=3, T=256 the prefix is 791 tokens (0..790) and "\\n" sits at 791, leaving
    232 instruction tokens at 792..1023. An empty instruction gives the prefix and "\\n"
    (the reference's prompt for a sample without a task);
    `strict=True` makes empty instructions raise instead.
    """

    def __init__(
        self,
        tokenizer: Tokenizer,
        num_views: int = 3,
        tokens_per_image: int = 256,
        max_length: int = 1024,
        strict: bool = False,
    ):
        for name, v in (
            ("num_views", num_views),
            ("tokens_per_image", tokens_per_image),
            ("max_length", max_length),
        ):
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0):
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        if not isinstance(tokenizer, Tokenizer):
            raise ValueError(
                f"tokenizer: expected a tokenizers.Tokenizer, got {type(tokenizer).__name__}"
            )
        for token, tid in (
            (IMG_START_TOKEN, IMG_START_ID),
            (IMG_END_TOKEN, IMG_END_ID),
            (IMG_CONTEXT_TOKEN, IMG_CONTEXT_ID),
        ):
            if tokenizer.token_to_id(token) != tid:
                raise ValueError(
                    f"tokenizer: {token!r} has id {tokenizer.token_to_id(token)}, expected {tid}"
                )
        self.tokenizer = tokenizer
        self.strict = bool(strict)
        self.num_views, self.tokens_per_image, self.max_length = (
            int(num_views),
            int(tokens_per_image),
            int(max_length),
        )
        self._check_tokenizer_state()
        prefix = prompt_text("", self.num_views, self.tokens_per_image)[
            :-1
        ]  # up to the last </img>
        ids = tokenizer.encode(prefix, add_special_tokens=False).ids
        self.prefix_ids = np.asarray(ids, np.int32)
        self.prefix_ids.setflags(write=False)
        if len(ids) >= self.max_length:
            raise ValueError(
                f"max_length: the image prefix of {num_views} views x {tokens_per_image} "
                f"tokens is {len(ids)} tokens, leaving no room in max_length={max_length}"
            )
        context = np.flatnonzero(self.prefix_ids == IMG_CONTEXT_ID)
        if context.size != self.num_views * self.tokens_per_image:
            raise ValueError(
                f"tokenizer: the prefix has {context.size} {IMG_CONTEXT_TOKEN} tokens, "
                f"expected {self.num_views * self.tokens_per_image}"
            )
        self.image_context_positions = context.reshape(self.num_views, self.tokens_per_image)
        self.image_context_positions.setflags(write=False)

    @classmethod
    def for_model(
        cls,
        model_cfg,
        max_length: int,
        *,
        num_views: int | None = None,
        tokenizer: Tokenizer | None = None,
    ) -> PromptBuilder:
        """The prompts an `EvoDepthConfig` model reads: `num_views` image blocks (default: the
        backbone's max_views) of its vision tower's tokens_per_image, padded to `max_length`;
        `tokenizer` default: the offline-built InternVL3-1B tokenizer."""
        return cls(
            tokenizer if tokenizer is not None else load_tokenizer(),
            num_views=model_cfg.backbone.max_views if num_views is None else num_views,
            tokens_per_image=model_cfg.backbone.vision.tokens_per_image,
            max_length=max_length,
        )

    @property
    def prefix_length(self) -> int:
        """Tokens before "\\n" + instruction (791 for V=3, T=256)."""
        return int(self.prefix_ids.size)

    @property
    def max_instruction_tokens(self) -> int:
        """Room for instruction tokens after the prefix and the "\\n"."""
        return self.max_length - self.prefix_length - 1

    def _check_tokenizer_state(self) -> None:
        if self.tokenizer.padding is not None or self.tokenizer.truncation is not None:
            raise ValueError(
                "tokenizer: disable its padding and truncation (no_padding(), no_truncation())"
            )

    def encode(
        self, instructions: Sequence[str], image_masks: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Tokenize B instructions -> input_ids int32 (B, L) and attention_mask bool (B, L),
        L = max_length.

        `image_masks` (B, V) bool, optional: views with False get attention_mask 0 over their
        IMG_CONTEXT tokens only (their <img>, </img> and "Image-k: " stay visible), as the
        reference. Instructions are stripped; empty ones raise only with `strict`; overlong ones are
        truncated with a warning.
        """
        if (
            isinstance(instructions, str)
            or not isinstance(instructions, Sequence)
            or len(instructions) == 0
        ):
            raise ValueError(
                "instructions: expected a non-empty sequence of str, got "
                f"{type(instructions).__name__}"
            )
        stripped = []
        for i, s in enumerate(instructions):
            if not isinstance(s, str):
                raise ValueError(f"instructions[{i}]: expected str, got {type(s).__name__}")
            s = s.strip()
            if not s and self.strict:
                raise ValueError(
                    f"instructions[{i}]: empty or whitespace-only instruction (strict mode)"
                )
            if any(t in s for t in _IMAGE_TOKENS):
                raise ValueError(
                    f"instructions[{i}]: contains a reserved image token {_IMAGE_TOKENS}"
                )
            stripped.append(s)
        self._check_tokenizer_state()
        batch = len(stripped)
        encodings = self.tokenizer.encode_batch(
            ["\n" + s for s in stripped], add_special_tokens=False
        )
        room = self.max_length - self.prefix_length
        input_ids = np.full((batch, self.max_length), PAD_ID, np.int32)
        attention_mask = np.zeros((batch, self.max_length), bool)
        input_ids[:, : self.prefix_length] = self.prefix_ids
        truncated = []
        for b, enc in enumerate(encodings):
            ids = enc.ids
            if len(ids) > room:
                truncated.append((b, len(ids) - 1))
                ids = ids[:room]
            n = self.prefix_length + len(ids)
            input_ids[b, self.prefix_length : n] = ids
            attention_mask[b, :n] = True
        if truncated:
            warnings.warn(
                f"instructions truncated to {room - 1} tokens (index, tokens): {truncated}",
                stacklevel=2,
            )
        if image_masks is not None:
            masks = np.asarray(image_masks)
            if masks.shape != (batch, self.num_views) or masks.dtype != bool:
                raise ValueError(
                    f"image_masks: expected bool shape ({batch}, {self.num_views}), "
                    f"got {masks.dtype} {masks.shape}"
                )
            hidden = ~masks[:, :, None] & np.ones((1, 1, self.tokens_per_image), bool)  # (B, V, T)
            rows = np.broadcast_to(np.arange(batch)[:, None, None], hidden.shape)
            cols = np.broadcast_to(self.image_context_positions[None], hidden.shape)
            attention_mask[rows[hidden], cols[hidden]] = False
        return {"input_ids": input_ids, "attention_mask": attention_mask}
