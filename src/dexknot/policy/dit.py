"""Diffusion Transformer over an action chunk, conditioned on observation tokens.

Per block (pre-norm):
    x = x + g1 * SelfAttn(mod(LN(x), shift1, scale1))      bidirectional over the H action tokens
    x = x + g2 * CrossAttn(mod(LN(x), shift2, scale2), obs)  queries: actions, keys/values: obs tokens
    x = x + g3 * MLP(mod(LN(x), shift3, scale3))

The diffusion timestep conditions the blocks by adaLN-Zero (DiT, Peebles & Xie 2023):
an MLP of the timestep embedding regresses the shifts, scales and gates; the gates
and the final projection start at zero, so every block starts as the identity and
the untrained network predicts zero noise. The observation enters only through
cross-attention (the paper's design), the timestep only through adaLN.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def timestep_embedding(timesteps: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding ``(B,)`` -> ``(B, dim)`` (as in DiT / DDPM)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=timesteps.device, dtype=torch.float32) / half)
    args = timesteps.float()[:, None] * freqs[None]
    embedding = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        embedding = torch.cat([embedding, torch.zeros_like(embedding[:, :1])], dim=-1)
    return embedding


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """Self-attention, cross-attention and MLP, each gated and modulated by adaLN-Zero."""

    def __init__(self, d_model: int, n_heads: int, mlp_ratio: float, dropout: float, attn_dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.self_attn = nn.MultiheadAttention(d_model, n_heads, dropout=attn_dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.cross_attn = nn.MultiheadAttention(d_model, n_heads, dropout=attn_dropout, batch_first=True)
        self.norm3 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        hidden = int(d_model * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(d_model, hidden), nn.GELU(approximate="tanh"), nn.Dropout(dropout),
                                 nn.Linear(hidden, d_model))
        self.dropout = nn.Dropout(dropout)
        self.ada_ln = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 9 * d_model))
        nn.init.zeros_(self.ada_ln[-1].weight)
        nn.init.zeros_(self.ada_ln[-1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """``x`` (B, H, D) action tokens, ``cond`` (B, S, D) observation tokens, ``c`` (B, D) timestep."""
        (shift1, scale1, gate1, shift2, scale2, gate2,
         shift3, scale3, gate3) = self.ada_ln(c).chunk(9, dim=-1)
        h = _modulate(self.norm1(x), shift1, scale1)
        x = x + gate1[:, None] * self.dropout(self.self_attn(h, h, h, need_weights=False)[0])
        h = _modulate(self.norm2(x), shift2, scale2)
        x = x + gate2[:, None] * self.dropout(self.cross_attn(h, cond, cond, need_weights=False)[0])
        h = _modulate(self.norm3(x), shift3, scale3)
        return x + gate3[:, None] * self.dropout(self.mlp(h))


class DiT(nn.Module):
    """Noise predictor ``eps(a_k, k, obs_tokens)`` for action chunks.

    Args:
        action_dim: size of one action (26 joint angles).
        horizon: action tokens per chunk (H = 16).
        n_cond_tokens: observation tokens (2 per observation step).
        d_model: token width (D = 256).
        n_layers, n_heads: depth and attention heads.
        mlp_ratio: MLP hidden width / d_model.
        dropout: on residual branches and token embeddings.
        attn_dropout: on attention weights.
    """

    def __init__(self, action_dim: int = 26, horizon: int = 16, n_cond_tokens: int = 2, d_model: int = 256,
                 n_layers: int = 6, n_heads: int = 4, mlp_ratio: float = 4.0, dropout: float = 0.1,
                 attn_dropout: float = 0.1) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model ({d_model}) must be divisible by n_heads ({n_heads})")
        self.action_dim = action_dim
        self.horizon = horizon
        self.n_cond_tokens = n_cond_tokens
        self.d_model = d_model
        self.action_in = nn.Linear(action_dim, d_model)
        self.action_pos = nn.Parameter(torch.zeros(1, horizon, d_model))
        self.cond_pos = nn.Parameter(torch.zeros(1, n_cond_tokens, d_model))
        self.cond_norm = nn.LayerNorm(d_model)
        self.embed_dropout = nn.Dropout(dropout)
        self.time_mlp = nn.Sequential(nn.Linear(d_model, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
        self.blocks = nn.ModuleList(DiTBlock(d_model, n_heads, mlp_ratio, dropout, attn_dropout)
                                    for _ in range(n_layers))
        self.final_norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.final_ada_ln = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        self.action_out = nn.Linear(d_model, action_dim)
        nn.init.normal_(self.action_pos, std=0.02)
        nn.init.normal_(self.cond_pos, std=0.02)
        for module in (self.final_ada_ln[-1], self.action_out):
            nn.init.zeros_(module.weight)
            nn.init.zeros_(module.bias)

    def forward(self, sample: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``sample`` (B, H, action_dim), ``timesteps`` (B,) or scalar, ``cond`` (B, S, D) -> (B, H, action_dim)."""
        b = sample.shape[0]
        if sample.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(f"DiT sample: shape {tuple(sample.shape)}, expected (B, {self.horizon}, {self.action_dim})")
        if cond.shape[1:] != (self.n_cond_tokens, self.d_model):
            raise ValueError(f"DiT cond: shape {tuple(cond.shape)}, expected (B, {self.n_cond_tokens}, {self.d_model})")
        timesteps = torch.as_tensor(timesteps, device=sample.device).reshape(-1).expand(b)
        c = self.time_mlp(timestep_embedding(timesteps, self.d_model).to(sample.dtype))
        x = self.embed_dropout(self.action_in(sample) + self.action_pos)
        memory = self.cond_norm(cond + self.cond_pos)
        for block in self.blocks:
            x = block(x, memory, c)
        shift, scale = self.final_ada_ln(c).chunk(2, dim=-1)
        return self.action_out(_modulate(self.final_norm(x), shift, scale))
