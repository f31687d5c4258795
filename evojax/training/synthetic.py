"""A deterministic in-memory data source for tests and smoke runs, with a checkpointable position.

Batch i is a pure function of (seed, i). Actions are a fixed smooth function of the state, so a
policy can learn them: a[h, d] = tanh(W s)[d] · (1 − h / H), masked to `action_dims` dims.
"""

from __future__ import annotations

import numpy as np


class SyntheticSource:
    global_position = True  # get_state() is the global batch index, the same on every process

    def __init__(
        self,
        *,
        batch_size: int,
        num_views: int,
        image_size: int,
        seq_len: int,
        tokens_per_image: int,
        context_id: int,
        horizon: int,
        action_dim: int,
        state_dim: int,
        action_dims: int | None = None,
        seed: int = 0,
    ):
        if num_views * (tokens_per_image + 3) + 4 > seq_len:
            raise ValueError(
                f"seq_len {seq_len} too short for {num_views} views of {tokens_per_image} tokens"
            )
        self.b, self.v, self.s, self.l = batch_size, num_views, image_size, seq_len
        self.tpi, self.ctx, self.h, self.d, self.ds = (
            tokens_per_image,
            context_id,
            horizon,
            action_dim,
            state_dim,
        )
        self.native = action_dims or action_dim
        self.seed = seed
        self.index = 0
        self._w = np.random.default_rng(seed + 7919).normal(
            size=(self.native, state_dim)
        ) / np.sqrt(state_dim)

    def get_state(self) -> dict:
        return {"index": self.index, "seed": self.seed}

    def set_state(self, state: dict) -> None:
        if state.get("seed") != self.seed:
            raise ValueError(f"data state seed {state.get('seed')} != source seed {self.seed}")
        self.index = int(state["index"])

    def batch(self, i: int) -> dict:
        rng = np.random.default_rng([self.seed, i])
        b, v = self.b, self.v
        ids = np.full((b, self.l), 151643, np.int32)
        attn = np.zeros((b, self.l), bool)
        for j in range(b):
            row = []
            for _ in range(v):
                row += [9906, 220, 151665] + [self.ctx] * self.tpi + [151666]
            row += list(rng.integers(100, 5000, 4))
            ids[j, : len(row)], attn[j, : len(row)] = row, True
        state = rng.uniform(-1, 1, (b, self.ds)).astype(np.float32)
        act = np.zeros((b, self.h, self.d), np.float32)
        ramp = 1.0 - np.arange(self.h, dtype=np.float32) / self.h
        act[:, :, : self.native] = np.tanh(state @ self._w.T)[:, None, :] * ramp[None, :, None]
        mask = np.zeros((b, self.h, self.d), bool)
        mask[:, :, : self.native] = True
        return {
            "images": rng.integers(0, 256, (b, v, self.s, self.s, 3), dtype=np.uint8),
            "image_mask": np.ones((b, v), bool),
            "input_ids": ids,
            "attention_mask": attn,
            "state": state,
            "actions": act,
            "action_mask": mask,
            "embodiment_id": np.zeros((b,), np.int32),
        }

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        """The next global batch, or this host's rows of it when several jax processes run."""
        import jax

        out = self.batch(self.index)
        self.index += 1
        n, i = jax.process_count(), jax.process_index()
        if n > 1:
            rows = self.b // n
            out = {k: v[i * rows : (i + 1) * rows] for k, v in out.items()}
        return out
