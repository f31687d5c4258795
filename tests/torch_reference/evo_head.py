"""PyTorch port of the Evo-Depth SEM (`dpt_linear_film`) and flow-matching action head
(`action_head`).

Written from the paper and reference descriptions; module and parameter names equal the reference
checkpoint's (`EvoHead().state_dict()` keys = the checkpoint's `embedder.dpt_linear_film.*` without
`embedder.`, and `action_head.*`). Behaviour follows the reference, including its batch-1 SEM
pooling; optional extras for tests: explicit t / noise / x0 and a context key-padding mask.
fp32, no autocast.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def sinusoid(length: int, dim: int) -> torch.Tensor:
    """(1, length, dim): [p, 2i] = sin(p·exp(2i·(−ln 10000/dim))), [p, 2i+1] = cos(same)."""
    freqs = torch.exp(torch.arange(0, dim, 2).float() * (-math.log(10000.0) / dim))
    angles = torch.arange(length).float().unsqueeze(1) * freqs.unsqueeze(0)
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(angles)
    table[:, 1::2] = torch.cos(angles)
    return table.unsqueeze(0)


class SinusoidalPositionalEncoding(nn.Module):
    def __init__(self, dim: int, max_len: int):
        super().__init__()
        self.register_buffer("pe", sinusoid(max_len, dim))


class CategorySpecificLinear(nn.Module):
    """C = 1: `linear` (nn.Linear).
    C > 1: weight (C, in, out), bias (C, out), rows picked by category."""

    def __init__(self, d_in: int, d_out: int, num_categories: int = 1):
        super().__init__()
        self.num_categories = num_categories
        if num_categories == 1:
            self.linear = nn.Linear(d_in, d_out)
        else:
            self.weight = nn.Parameter(torch.randn(num_categories, d_in, d_out))
            self.bias = nn.Parameter(torch.randn(num_categories, d_out))

    def forward(self, x: torch.Tensor, cat: torch.Tensor) -> torch.Tensor:
        if self.num_categories == 1:
            return self.linear(x)
        rows = x.reshape(-1, x.shape[-1])
        cat = cat.reshape(-1)
        out = torch.bmm(rows.unsqueeze(1), self.weight[cat]).squeeze(1) + self.bias[cat]
        return out.reshape(*x.shape[:-1], out.shape[-1])


class CategorySpecificMLP(nn.Module):
    def __init__(self, d_in: int, d_hidden: int, d_out: int, num_categories: int = 1):
        super().__init__()
        self.fc1 = CategorySpecificLinear(d_in, d_hidden, num_categories)
        self.fc2 = CategorySpecificLinear(d_hidden, d_out, num_categories)

    def forward(self, x, cat):
        return self.fc2(torch.relu(self.fc1(x, cat)), cat)


class MultiEmbodimentActionEncoder(nn.Module):
    def __init__(self, d_action: int, embed: int, horizon: int, num_categories: int = 1):
        super().__init__()
        self.W1 = CategorySpecificLinear(d_action, embed, num_categories)
        self.W2 = CategorySpecificLinear(embed, embed, num_categories)
        self.W3 = CategorySpecificLinear(embed, embed, num_categories)
        self.pos_encoding = SinusoidalPositionalEncoding(embed, horizon)

    def forward(self, x: torch.Tensor, cat: torch.Tensor) -> torch.Tensor:
        b, h, d = x.shape
        rows_cat = cat.view(b, 1).expand(b, h).reshape(-1)
        y = torch.relu(self.W1(x.reshape(b * h, d), rows_cat)).view(b, h, -1)
        y = (y + self.pos_encoding.pe[:, :h]).reshape(b * h, -1)
        y = torch.relu(self.W2(y, rows_cat))
        return self.W3(y, rows_cat).view(b, h, -1)


class BasicTransformerBlock(nn.Module):
    def __init__(self, embed: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.attn = nn.MultiheadAttention(embed, heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(embed)
        self.norm2 = nn.LayerNorm(embed)
        self.ff = nn.Sequential(nn.Linear(embed, ff), nn.GELU(), nn.Linear(ff, embed))

    def forward(self, a, ctx, time_emb, key_padding_mask=None):
        attn_out, _ = self.attn(self.norm1(a), ctx, ctx, key_padding_mask=key_padding_mask)
        x = a + attn_out
        return x + self.ff(self.norm2(x) + time_emb.unsqueeze(1))


class FlowmatchingActionHead(nn.Module):
    def __init__(
        self,
        embed_dim=896,
        num_heads=8,
        num_layers=8,
        hidden_dim=1024,
        state_hidden_dim=1024,
        horizon=50,
        per_action_dim=24,
        state_dim=24,
        num_categories=1,
        dropout=0.2,
        num_time_positions=1000,
    ):
        super().__init__()
        self.horizon, self.per_action_dim, self.embed_dim = horizon, per_action_dim, embed_dim
        self.num_time_positions = num_time_positions
        self.time_pos_enc = SinusoidalPositionalEncoding(embed_dim, num_time_positions)
        self.transformer_blocks = nn.ModuleList(
            BasicTransformerBlock(embed_dim, num_heads, 4 * embed_dim, dropout)
            for _ in range(num_layers)
        )
        self.norm_out = nn.LayerNorm(embed_dim)
        self.seq_pool_proj = nn.Linear(horizon * embed_dim, embed_dim)
        self.mlp_head = CategorySpecificMLP(
            embed_dim, hidden_dim, horizon * per_action_dim, num_categories
        )
        self.state_encoder = CategorySpecificMLP(
            state_dim, state_hidden_dim, embed_dim, num_categories
        )
        self.action_encoder = MultiEmbodimentActionEncoder(
            per_action_dim, embed_dim, horizon, num_categories
        )

    def _context(self, fused, state, cat):
        return torch.cat([fused, self.state_encoder(state, cat).unsqueeze(1)], dim=1)

    def _velocity(self, ctx, x_seq, time_index, cat, key_padding_mask):
        time_emb = self.time_pos_enc.pe[0, time_index]  # (B, E)
        y = self.action_encoder(x_seq, cat)
        for blk in self.transformer_blocks:
            y = blk(y, ctx, time_emb, key_padding_mask)
        y = self.norm_out(y)
        return self.mlp_head(self.seq_pool_proj(y.reshape(y.shape[0], -1)), cat)

    @staticmethod
    def _padding(context_mask, b):
        if context_mask is None:
            return None
        valid = torch.cat([context_mask.bool(), torch.ones(b, 1, dtype=torch.bool)], dim=1)
        return ~valid

    def forward(
        self,
        fused_tokens,
        state,
        actions_gt,
        action_mask,
        embodiment_id=None,
        t=None,
        noise=None,
        context_mask=None,
    ):
        """Training pass -> (pred_velocity (B, H·D), noise (B, H, D));
        t ~ Beta(2,2)∈[0.02,0.98] unless given."""
        b = fused_tokens.shape[0]
        cat = torch.zeros(b, dtype=torch.long) if embodiment_id is None else embodiment_id
        ctx = self._context(fused_tokens, state, cat)
        param_dtype = next(self.parameters()).dtype
        if t is None:
            t = torch.distributions.Beta(2.0, 2.0).sample((b,)).clamp(0.02, 0.98)
        t = t.to(param_dtype)
        time_index = (t * self.num_time_positions).long()
        if noise is None:
            noise = torch.rand_like(actions_gt) * 2 - 1
        noise = noise * action_mask.to(noise.dtype)
        tb = t.view(b, 1, 1)
        x_t = (1 - tb) * noise + tb * actions_gt
        pred = self._velocity(ctx, x_t, time_index, cat, self._padding(context_mask, b))
        return pred, noise

    @torch.no_grad()
    def get_action(
        self,
        fused_tokens,
        state,
        action_mask,
        embodiment_id=None,
        num_steps=50,
        x0=None,
        context_mask=None,
    ):
        """Euler sampling -> (B, H·D), unmasked; action_mask (B, D) tiled over the horizon."""
        b = fused_tokens.shape[0]
        cat = torch.zeros(b, dtype=torch.long) if embodiment_id is None else embodiment_id
        ctx = self._context(fused_tokens, state, cat)
        kpm = self._padding(context_mask, b)
        h, d = self.horizon, self.per_action_dim
        x = torch.rand(b, h * d) * 2 - 1 if x0 is None else x0.clone()
        mask = action_mask.to(x.dtype).view(b, 1, d).repeat(1, h, 1)
        dt = 1.0 / num_steps
        for k in range(num_steps):
            idx = torch.full((b,), int((k / num_steps) * self.num_time_positions), dtype=torch.long)
            v = self._velocity(ctx, x.view(b, h, d) * mask, idx, cat, kpm)
            x = x + dt * v
        return x


def velocity_loss(pred, actions_gt, noise, action_mask):
    """The reference train.py loss: MSELoss(pred⊙m, a − ε) · numel(m) / (Σm + 1e-8)."""
    b = actions_gt.shape[0]
    m = action_mask.reshape(b, -1).to(pred.dtype)
    target = (actions_gt - noise).reshape(b, -1)
    return nn.functional.mse_loss(pred * m, target) * (m.numel() / (m.sum() + 1e-8))


class DPTLinearFilM(nn.Module):
    """SEM: z (1, V_real, T, d_in) -> gamma, beta (1, 1, d_out); pools all tokens
    (batch 1, as the reference)."""

    def __init__(self, dim_in: int = 1536, dim_out: int = 896):
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out)
        self.norm = nn.LayerNorm(dim_out)
        self.proj_c = nn.Sequential(nn.Linear(dim_out, 2 * dim_out))

    def forward(self, z):
        y = self.norm(torch.relu(self.proj(z)))
        c = self.proj_c(y.reshape(1, -1, y.shape[-1]).mean(dim=1, keepdim=True))
        return c.chunk(2, dim=-1)


def sem_per_sample(film: DPTLinearFilM, z: torch.Tensor, view_mask: torch.Tensor):
    """The reference pipeline per sample: keep valid views (all if none, as DAV3Module),
    run the SEM.

    z (B, V, T, d_in), view_mask (B, V) bool -> gamma, beta (B, d_out)."""
    gammas, betas = [], []
    for i in range(z.shape[0]):
        keep = view_mask[i].bool()
        views = z[i : i + 1, keep] if bool(keep.any()) else z[i : i + 1]
        g, b = film(views)
        gammas.append(g[0, 0])
        betas.append(b[0, 0])
    return torch.stack(gammas), torch.stack(betas)


class EvoHead(nn.Module):
    """Container whose state-dict names are `dpt_linear_film.*` and `action_head.*`."""

    def __init__(self, dim_in: int = 1536, **head_kwargs):
        super().__init__()
        self.dpt_linear_film = DPTLinearFilM(dim_in, head_kwargs.get("embed_dim", 896))
        self.action_head = FlowmatchingActionHead(**head_kwargs)
