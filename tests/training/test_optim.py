"""The training speedups that keep the math: fused AdamW against torch's loop, the foreach EMA against its formula."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from dexknot.policy.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from dexknot.training.ema import EMA, EmaConfig, ema_decay
from dexknot.training.optim import adamw

LIMITS = np.stack([np.full(26, -3.0), np.full(26, 3.0)], axis=1)


def tiny_policy(seed: int = 0) -> DiffusionPolicy:
    """A two-layer DexKnot DiT: attention, adaLN, MLPs, LayerNorms, biases and the keypoint encoder."""
    torch.manual_seed(seed)
    config = DiffusionPolicyConfig(d_model=32, n_layers=2, n_heads=2, keypoint_hidden=(32,), state_hidden=(32,),
                                   dropout=0.0, attn_dropout=0.0)
    return DiffusionPolicy(config, LIMITS)


def batch_for(policy: DiffusionPolicy, size: int, seed: int) -> dict:
    generator = torch.Generator().manual_seed(seed)
    config = policy.config
    return {"obs": {"state": torch.randn(size, 1, config.state_dim, generator=generator),
                    "keypoints": torch.randn(size, 1, *config.obs_shape, generator=generator)},
            "action": torch.randn(size, config.horizon, config.action_dim, generator=generator)}


def train(policy: DiffusionPolicy, optimizer: torch.optim.Optimizer, steps: int) -> None:
    for step in range(steps):
        loss = policy.compute_loss(batch_for(policy, 4, step), generator=torch.Generator().manual_seed(100 + step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def test_adamw_is_fused_on_cpu() -> None:
    optimizer = adamw(tiny_policy().parameters(), lr=1e-3)
    assert optimizer.defaults["fused"] is True
    assert not optimizer.defaults["foreach"]


def test_fused_adamw_follows_the_reference_loop() -> None:
    """Five steps of the fused kernel and of torch's per-tensor loop from the same weights and batches."""
    knobs = {"lr": 3e-3, "betas": (0.95, 0.999), "eps": 1e-8, "weight_decay": 1e-2}
    fused, looped = tiny_policy(), tiny_policy()
    start = {name: p.detach().clone() for name, p in fused.named_parameters()}
    train(fused, adamw(fused.parameters(), **knobs), 5)
    train(looped, torch.optim.AdamW(looped.parameters(), foreach=False, fused=False, **knobs), 5)
    reference = dict(looped.named_parameters())
    moved = 0.0
    for name, param in fused.named_parameters():
        # float32 rounding in a different order, amplified a little by the 5 steps' changed gradients.
        torch.testing.assert_close(param, reference[name], rtol=1e-4, atol=1e-6, msg=name)
        moved = max(moved, float((param.detach() - start[name]).abs().max()))
    assert moved > 1e-3, "the comparison needs weights that moved"


def test_fused_adamw_differs_from_a_changed_rule() -> None:
    """The tolerance above separates the rule: plain Adam (coupled weight decay) lands elsewhere."""
    fused, adam = tiny_policy(), tiny_policy()
    train(fused, adamw(fused.parameters(), lr=3e-3, weight_decay=0.5), 5)
    train(adam, torch.optim.Adam(adam.parameters(), lr=3e-3, weight_decay=0.5), 5)
    reference = dict(adam.named_parameters())
    assert any(not torch.allclose(p, reference[n], rtol=1e-4, atol=1e-6) for n, p in fused.named_parameters())


def reference_ema(average: dict[str, torch.Tensor], model: torch.nn.Module, decay: float) -> None:
    """The EMA formula one tensor at a time (the implementation before the foreach ops)."""
    for name, param in model.named_parameters():
        average[name].mul_(decay).add_(param.detach(), alpha=1.0 - decay)


def test_foreach_ema_follows_the_formula() -> None:
    policy = tiny_policy()
    ema = EMA(policy, EmaConfig(power=0.75))
    expected = {name: p.detach().clone() for name, p in policy.named_parameters()}
    optimizer = adamw(policy.parameters(), lr=3e-3)
    for step in range(6):
        train(policy, optimizer, 1)
        decay = ema.update(policy)
        assert decay == ema_decay(step, EmaConfig(power=0.75))
        reference_ema(expected, policy, decay)
    assert decay > 0.4
    averaged = dict(ema.averaged.named_parameters())
    for name, value in expected.items():
        # lerp rounds once where mul_ then add_ round twice: float32 rounding apart, not more.
        torch.testing.assert_close(averaged[name], value, rtol=1e-6, atol=1e-7, msg=name)
    assert any(not torch.equal(averaged[n], p) for n, p in policy.named_parameters()), "the average lags"
    assert torch.equal(ema.averaged.normalizer["action"].max, policy.normalizer["action"].max)


def test_ema_blends_each_dtype_and_copies_buffers() -> None:
    model = torch.nn.Module()
    model.narrow = torch.nn.Parameter(torch.ones(3))
    model.wide = torch.nn.Parameter(torch.ones(2, dtype=torch.float64))
    model.register_buffer("count", torch.zeros(1, dtype=torch.long))
    ema = EMA(model, EmaConfig(update_after_step=0))
    for value in (2.0, 4.0, 8.0):
        with torch.no_grad():
            model.narrow.fill_(value)
            model.wide.fill_(value)
            model.count.fill_(int(value))
        decay = ema.update(model)
    # steps 0 and 1 copy (decay 0), step 2 blends 4 and 8 with 1 - 2^-0.75.
    assert decay == pytest.approx(1 - 2 ** -0.75)
    expected = decay * 4.0 + (1 - decay) * 8.0
    assert torch.allclose(ema.averaged.narrow, torch.full((3,), expected))
    assert ema.averaged.wide.dtype == torch.float64 and torch.allclose(ema.averaged.wide,
                                                                          torch.full((2,), expected, dtype=torch.float64))
    assert int(ema.averaged.count) == 8


def test_ema_resumes_its_schedule_from_a_loaded_state() -> None:
    """The step count is mirrored in Python (no GPU sync per step); a load must replace the mirror."""
    policy = tiny_policy()
    ema = EMA(policy, EmaConfig())
    for _ in range(7):
        ema.update(policy)
    fresh = EMA(policy, EmaConfig())
    fresh.update(policy)  # its mirror now says 1
    fresh.load_state_dict(copy.deepcopy(ema.state_dict()))
    assert fresh.update(policy) == ema_decay(7, EmaConfig()) == ema.update(policy)
    assert int(fresh.optimization_step) == 8
