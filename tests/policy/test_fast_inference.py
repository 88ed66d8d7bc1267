"""The fast DDIM path equals the reference loop: DDIM coefficients, both heads, every encoder, cache invalidation."""

from __future__ import annotations

import copy

import pytest
import torch
from diffusers import DDIMScheduler

from dexknot.policy.diffusion_policy import DiffusionPolicy
from dexknot.policy.fast_inference import FastDiT, FastUnet, ddim_plan
from tests.policy.test_diffusion_policy import LIMITS, fitted_policy, make_obs, tiny_config

TOLERANCE = 1e-5  # radians, on the unnormalised chunk
# Weight scales giving noise predictions of std 0.3 (DiT) and 0.25 (U-Net): at larger scales the
# float32 reference itself drifts from a float64 run by more than 1e-5 (2e-5 for the DiT at 0.2).
SCALE = {"dit": 0.05, "unet": 0.2}


def _randomise(module: torch.nn.Module, seed: int, scale: float = 0.2) -> None:
    """Random values for every parameter, so the zero-initialised adaLN gates and output layers carry signal."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in module.parameters():
            param.copy_(scale * torch.randn(param.shape, generator=generator))


def _policy(seed: int = 0, scale: float | None = None, **overrides) -> DiffusionPolicy:
    policy = fitted_policy(tiny_config(**overrides), seed=seed)
    _randomise(policy, seed + 100, SCALE[policy.config.head] if scale is None else scale)
    return policy.eval()


def _both(policy: DiffusionPolicy, obs: dict, seed: int = 7, steps: int | None = None
          ) -> tuple[torch.Tensor, torch.Tensor]:
    fast = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(seed), num_inference_steps=steps)
    reference = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(seed),
                                            num_inference_steps=steps, reference=True)
    return fast, reference


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
@pytest.mark.parametrize("clip_sample", [True, False])
@pytest.mark.parametrize("steps", [1, 3, 10])
def test_ddim_plan_step_is_bitwise_diffusers_step(prediction_type: str, clip_sample: bool, steps: int) -> None:
    scheduler = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=clip_sample,
                              clip_sample_range=1.0, prediction_type=prediction_type, set_alpha_to_one=True,
                              steps_offset=0)
    plan = ddim_plan(scheduler, steps, torch.device("cpu"))
    generator = torch.Generator().manual_seed(0)
    sample = torch.randn(2, 16, 26, generator=generator)
    expected = sample.clone()
    for index, t in enumerate(scheduler.timesteps):
        output = 2.0 * torch.randn(2, 16, 26, generator=generator)
        sample = plan.step(index, output, sample)
        expected = scheduler.step(output, t, expected).prev_sample
        assert torch.equal(sample, expected), f"step {index} (t = {int(t)})"
    assert torch.equal(plan.timesteps, scheduler.timesteps)


@pytest.mark.parametrize("head", ["dit", "unet"])
@pytest.mark.parametrize("obs_type", ["keypoints", "pointcloud", "image"])
def test_fast_path_equals_reference_on_random_weights_and_inputs(obs_type: str, head: str) -> None:
    policy = _policy(obs_type=obs_type, head=head, n_obs_steps=2)
    obs = make_obs(policy.config, 3, seed=4)
    for steps in (None, 4):
        fast, reference = _both(policy, obs, steps=steps)
        assert fast.shape == (3, 16, 26)
        assert (fast - reference).abs().max() <= TOLERANCE
    # The chunks carry signal: another seed or another observation moves them by far more than the tolerance.
    other_seed, _ = _both(policy, obs, seed=8)
    other_obs, _ = _both(policy, make_obs(policy.config, 3, seed=5))
    assert (other_seed - fast).abs().max() > 1e3 * TOLERANCE
    assert (other_obs - fast).abs().max() > 1e3 * TOLERANCE


def test_fast_path_is_as_accurate_as_the_reference_against_float64() -> None:
    policy = _policy(scale=0.2)
    obs = make_obs(policy.config, 3, seed=4)
    fast, reference = _both(policy, obs)
    with torch.no_grad():
        cond = policy.encoder(policy.normalize_obs(obs)).double()
        net = copy.deepcopy(policy.net).double()
        scheduler = DDIMScheduler.from_config(policy.inference_scheduler.config)
        scheduler.set_timesteps(policy.config.num_inference_steps)
        scheduler.alphas_cumprod = scheduler.alphas_cumprod.double()
        scheduler.final_alpha_cumprod = scheduler.final_alpha_cumprod.double()
        sample = torch.randn(3, 16, 26, generator=torch.Generator().manual_seed(7)).double()
        for t in scheduler.timesteps:
            sample = scheduler.step(net(sample, t, cond), t, sample).prev_sample
        exact = policy.normalizer["action"].unnormalize(sample.float())
        exact = torch.clamp(exact, min=policy.joint_limits[:, 0], max=policy.joint_limits[:, 1])
    reference_error = (reference - exact).abs().max()
    assert reference_error > 0  # float32 rounding is visible at this scale
    assert (fast - exact).abs().max() <= 2 * reference_error


@pytest.mark.parametrize("head", ["dit", "unet"])
def test_fast_head_output_equals_forward_at_every_step(head: str) -> None:
    policy = _policy(head=head)
    net, plan = policy.net, ddim_plan(policy.inference_scheduler, 5, torch.device("cpu"))
    fast = (FastDiT if head == "dit" else FastUnet)(net, plan.timesteps)
    generator = torch.Generator().manual_seed(1)
    sample, cond = torch.randn(2, 16, 26, generator=generator), torch.randn(2, 2, 32, generator=generator)
    memory = fast.observe(cond)
    with torch.no_grad():
        for index, t in enumerate(plan.timesteps):
            expected = net(sample, t, cond)
            assert expected.abs().max() > 0.1
            assert (fast(index, sample, memory) - expected).abs().max() <= 1e-5 * max(1.0, expected.abs().max())


def test_same_seed_same_chunk_and_batch_rows_independent() -> None:
    policy = _policy()
    obs = make_obs(policy.config, 1, seed=2)
    first, reference = _both(policy, obs, seed=3)
    second, _ = _both(policy, obs, seed=3)
    assert torch.equal(first, second)
    assert (first - reference).abs().max() <= TOLERANCE


@pytest.mark.parametrize("head", ["dit", "unet"])
def test_cache_follows_the_weights(head: str) -> None:
    """A schedule cached for one set of weights must not serve another (stale adaLN/FiLM, K/V or layouts)."""
    policy, other = _policy(seed=0, head=head), _policy(seed=1, head=head)
    obs = make_obs(policy.config, 2, seed=3)
    before, _ = _both(policy, obs)
    # load_state_dict copies in place: same tensors, new values
    policy.load_state_dict(other.state_dict())
    loaded, reference = _both(policy, obs)
    assert (loaded - reference).abs().max() <= TOLERANCE
    assert (loaded - before).abs().max() > 1e3 * TOLERANCE
    # an optimiser-like in-place update of one weight (the output bias: not normalised away)
    parameters = list(policy.net.parameters())
    with torch.no_grad():
        parameters[-1].add_(0.5)
    updated, reference = _both(policy, obs)
    assert (updated - reference).abs().max() <= TOLERANCE
    assert (updated - loaded).abs().max() > 1e3 * TOLERANCE
    # new tensors: assignment through .data and load_state_dict(assign=True)
    parameters[-2].data = 1.5 * parameters[-2].data + 0.1
    assigned, reference = _both(policy, obs)
    assert (assigned - reference).abs().max() <= TOLERANCE
    assert (assigned - updated).abs().max() > 1e3 * TOLERANCE
    policy.load_state_dict(_policy(seed=2, head=head).state_dict(), assign=True)
    reassigned, reference = _both(policy, obs)
    assert (reassigned - reference).abs().max() <= TOLERANCE
    assert (reassigned - assigned).abs().max() > 1e3 * TOLERANCE


def test_deep_copy_starts_an_empty_cache_and_training_mode_uses_the_reference() -> None:
    policy = _policy(dropout=0.5, attn_dropout=0.5)
    obs = make_obs(policy.config, 1)
    policy.predict_action_chunk(obs)
    assert policy.fast_sampler._cache
    copied = copy.deepcopy(policy)
    assert not copied.fast_sampler._cache
    # In training mode dropout is live, so the chunk is random beyond the seed: the reference loop runs.
    policy.train()
    first, second = (policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0)) for _ in range(2))
    assert not torch.equal(first, second)
    policy.eval()
    first, second = (policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0)) for _ in range(2))
    assert torch.equal(first, second)


def test_untrained_policy_fast_path_gives_the_reference_chunk() -> None:
    # Zero-initialised adaLN gates: both paths give the initial noise through the same DDIM updates.
    policy = DiffusionPolicy(tiny_config(), LIMITS).eval()
    obs = make_obs(policy.config, 2)
    fast, reference = _both(policy, obs)
    assert (fast - reference).abs().max() <= TOLERANCE


def test_traced_loop_equals_the_reference_and_follows_the_weights() -> None:
    policy = _policy()
    policy.fast_sampler.trace = True
    obs = make_obs(policy.config, 1, seed=2)
    fast, reference = _both(policy, obs, steps=3)
    assert (fast - reference).abs().max() <= TOLERANCE
    with torch.no_grad():
        list(policy.net.parameters())[-1].add_(0.5)
    updated, reference = _both(policy, obs, steps=3)
    assert (updated - reference).abs().max() <= TOLERANCE
    assert (updated - fast).abs().max() > 1e3 * TOLERANCE
    with torch.inference_mode():  # as the runtime calls it
        again = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7), num_inference_steps=3)
    assert torch.equal(again, updated)
