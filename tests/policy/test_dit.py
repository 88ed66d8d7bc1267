"""The DiT action head (and the U-Net alternative): shapes, adaLN-Zero start, conditioning paths."""

from __future__ import annotations

import pytest
import torch

from dexknot.policy.dit import DiT, timestep_embedding
from dexknot.policy.unet1d import ConditionalUnet1D

B, H, A, D = 3, 16, 26, 32


def _perturbed(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Give every parameter random values, so zero-initialised gates no longer hide the paths."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in model.parameters():
            param.copy_(0.2 * torch.randn(param.shape, generator=generator))
    return model.eval()


def test_dit_output_shape_and_zero_start() -> None:
    dit = DiT(action_dim=A, horizon=H, n_cond_tokens=4, d_model=D, n_layers=2, n_heads=4).eval()
    out = dit(torch.randn(B, H, A), torch.tensor([0, 50, 99]), torch.randn(B, 4, D))
    assert out.shape == (B, H, A)
    # adaLN-Zero: gates and the output projection start at zero, so the untrained net predicts zero noise.
    assert torch.count_nonzero(out) == 0


def test_dit_depends_on_timestep_observation_and_all_action_tokens() -> None:
    dit = _perturbed(DiT(action_dim=A, horizon=H, n_cond_tokens=2, d_model=D, n_layers=2, n_heads=4))
    sample, cond = torch.randn(1, H, A), torch.randn(1, 2, D)
    base = dit(sample, torch.tensor([10]), cond)
    assert not torch.allclose(base, dit(sample, torch.tensor([60]), cond))
    assert not torch.allclose(base, dit(sample, torch.tensor([10]), cond + 1.0))
    # Bidirectional self-attention: the last action token influences the first.
    changed = sample.clone()
    changed[:, -1] += 1.0
    assert not torch.allclose(base[:, 0], dit(changed, torch.tensor([10]), cond)[:, 0])
    # A scalar timestep is broadcast over the batch.
    assert torch.allclose(base, dit(sample, torch.tensor(10), cond))


def test_dit_refuses_wrong_shapes() -> None:
    dit = DiT(action_dim=A, horizon=H, n_cond_tokens=2, d_model=D, n_layers=1, n_heads=2)
    with pytest.raises(ValueError, match="cond"):
        dit(torch.randn(1, H, A), torch.tensor([1]), torch.randn(1, 3, D))
    with pytest.raises(ValueError, match="sample"):
        dit(torch.randn(1, H - 1, A), torch.tensor([1]), torch.randn(1, 2, D))
    with pytest.raises(ValueError, match="divisible"):
        DiT(d_model=30, n_heads=4)


def test_timestep_embedding_distinguishes_steps() -> None:
    emb = timestep_embedding(torch.arange(100), 64)
    assert emb.shape == (100, 64)
    distances = torch.cdist(emb, emb) + torch.eye(100)
    assert distances.min() > 1e-3


def test_unet_shape_and_conditioning() -> None:
    unet = _perturbed(ConditionalUnet1D(action_dim=A, horizon=H, n_cond_tokens=2, d_model=D, down_dims=(16, 32, 64),
                                        n_groups=8, time_dim=16))
    sample, cond = torch.randn(B, H, A), torch.randn(B, 2, D)
    out = unet(sample, torch.tensor([1, 2, 3]), cond)
    assert out.shape == (B, H, A)
    assert not torch.allclose(out, unet(sample, torch.tensor([1, 2, 3]), cond + 1.0))
    with pytest.raises(ValueError, match="divisible"):
        ConditionalUnet1D(horizon=10, down_dims=(16, 32, 64), n_groups=8)
