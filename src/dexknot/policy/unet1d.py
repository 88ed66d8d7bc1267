"""Conditional 1-D temporal U-Net with FiLM, the action head of Diffusion Policy and DP3.

Same call signature as :class:`dexknot.policy.dit.DiT`, so either head can sit behind
any observation encoder: the observation tokens ``(B, S, D)`` are flattened into the
global condition, which is concatenated with the timestep embedding and applied to
every residual block as a per-channel scale and bias (FiLM).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from dexknot.policy.dit import timestep_embedding


class Conv1dBlock(nn.Sequential):
    """Conv1d, GroupNorm, Mish."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_channels), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM (scale, bias) from the condition between them."""

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.residual = (nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity())

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.block2(scale * out + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Noise predictor over ``(B, H, action_dim)``; ``H`` must be divisible by ``2 ** (len(down_dims) - 1)``.

    Args:
        action_dim, horizon, n_cond_tokens, d_model: as for the DiT.
        down_dims: channels per level (diffusion_policy: 256, 512, 1024).
        kernel_size, n_groups: convolution kernel and GroupNorm groups.
        time_dim: width of the timestep embedding.
    """

    def __init__(self, action_dim: int = 26, horizon: int = 16, n_cond_tokens: int = 2, d_model: int = 256,
                 down_dims: Sequence[int] = (256, 512, 1024), kernel_size: int = 5, n_groups: int = 8,
                 time_dim: int = 128) -> None:
        super().__init__()
        factor = 2 ** (len(down_dims) - 1)
        if horizon % factor:
            raise ValueError(f"unet: horizon {horizon} must be divisible by {factor} for down_dims {tuple(down_dims)}")
        self.action_dim = action_dim
        self.horizon = horizon
        self.n_cond_tokens = n_cond_tokens
        self.d_model = d_model
        self.time_dim = time_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, 4 * time_dim), nn.Mish(), nn.Linear(4 * time_dim, time_dim))
        cond_dim = time_dim + n_cond_tokens * d_model
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for index, (dim_in, dim_out) in enumerate(pairs):
            last = index == len(pairs) - 1
            self.down.append(nn.ModuleList([
                ConditionalResidualBlock1D(dim_in, dim_out, cond_dim, kernel_size, n_groups),
                ConditionalResidualBlock1D(dim_out, dim_out, cond_dim, kernel_size, n_groups),
                nn.Identity() if last else nn.Conv1d(dim_out, dim_out, 3, stride=2, padding=1)]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, cond_dim, kernel_size, n_groups)
                                  for _ in range(2)])
        self.up = nn.ModuleList()
        # As in diffusion_policy: every up level upsamples, so two up levels undo the
        # two downsamples; the first level's skip is left unused.
        for dim_in, dim_out in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([
                ConditionalResidualBlock1D(2 * dim_out, dim_in, cond_dim, kernel_size, n_groups),
                ConditionalResidualBlock1D(dim_in, dim_in, cond_dim, kernel_size, n_groups),
                nn.ConvTranspose1d(dim_in, dim_in, 4, stride=2, padding=1)]))
        start = down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(start, start, kernel_size, n_groups), nn.Conv1d(start, action_dim, 1))

    def forward(self, sample: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``sample`` (B, H, action_dim), ``timesteps`` (B,) or scalar, ``cond`` (B, S, D) -> (B, H, action_dim)."""
        b = sample.shape[0]
        if sample.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(f"unet sample: shape {tuple(sample.shape)}, "
                             f"expected (B, {self.horizon}, {self.action_dim})")
        if cond.shape[1:] != (self.n_cond_tokens, self.d_model):
            raise ValueError(f"unet cond: shape {tuple(cond.shape)}, "
                             f"expected (B, {self.n_cond_tokens}, {self.d_model})")
        timesteps = torch.as_tensor(timesteps, device=sample.device).reshape(-1).expand(b)
        time = self.time_mlp(timestep_embedding(timesteps, self.time_dim).to(sample.dtype))
        global_cond = torch.cat([time, cond.flatten(1)], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, global_cond), global_cond)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, global_cond)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, global_cond), global_cond))
        return self.final(x).transpose(1, 2)
