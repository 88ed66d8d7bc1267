"""Normaliser: [-1, 1] mapping, round trip, constant dimensions, errors; joint-limit clamping of actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexknot.policy.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from dexknot.policy.normalizer import NormalizerError, PolicyNormalizer, RangeNormalizer


def test_fit_maps_data_range_to_unit_interval_and_round_trips() -> None:
    generator = torch.Generator().manual_seed(0)
    data = torch.randn(200, 16, 26, generator=generator) * torch.linspace(0.1, 3.0, 26) + torch.arange(26.0)
    norm = RangeNormalizer((26,), eps=1e-4, name="action")
    norm.fit(data)
    normalized = norm.normalize(data)
    assert torch.allclose(normalized.amin(dim=(0, 1)), torch.full((26,), -1.0), atol=1e-5)
    assert torch.allclose(normalized.amax(dim=(0, 1)), torch.full((26,), 1.0), atol=1e-5)
    assert torch.allclose(norm.unnormalize(normalized), data, atol=1e-4)


def test_constant_dimension_is_centred_not_divided() -> None:
    data = torch.stack([torch.linspace(-2, 4, 50), torch.full((50,), 0.7), 0.7 + 1e-6 * torch.randn(50)], dim=1)
    norm = RangeNormalizer((3,), eps=1e-4)
    norm.fit(data)
    out = norm.normalize(data)
    assert torch.allclose(out[:, 1], torch.zeros(50))
    # a sensor deviation of 0.01 on a constant joint stays 0.01, not 0.01 / 1e-6
    probe = torch.tensor([[1.0, 0.71, 0.71]])
    assert norm.normalize(probe)[0, 1].item() == pytest.approx(0.01, abs=1e-6)
    assert abs(norm.normalize(probe)[0, 2].item()) < 0.02
    assert torch.allclose(norm.unnormalize(norm.normalize(probe)), probe)


def test_per_keypoint_and_broadcast_statistics() -> None:
    keypoints = torch.rand(30, 2, 10, 3) * torch.arange(1.0, 11.0)[:, None]
    norm = RangeNormalizer((10, 3), name="keypoints")
    norm.fit(keypoints)
    assert norm.min.shape == (10, 3)
    cloud = torch.rand(4, 1, 128, 3) * torch.tensor([1.0, 2.0, 3.0])
    per_axis = RangeNormalizer((3,), name="pointcloud")
    per_axis.fit(cloud)
    assert torch.allclose(per_axis.max, cloud.amax(dim=(0, 1, 2)))
    images = PolicyNormalizer({"image": (3, 1, 1)}, fixed={"image": (0.0, 255.0)})
    pixels = torch.tensor([0.0, 127.5, 255.0]).view(1, 3, 1, 1).expand(1, 3, 4, 4)
    assert torch.allclose(images["image"].normalize(pixels)[0, :, 0, 0], torch.tensor([-1.0, 0.0, 1.0]))


def test_normalizer_errors_name_the_field() -> None:
    norm = PolicyNormalizer({"action": (26,), "state": (26,)})
    with pytest.raises(NormalizerError, match="missing fields \\['state'\\]"):
        norm.set_stats({"action": {"min": np.zeros(26), "max": np.ones(26)}})
    with pytest.raises(NormalizerError, match="'action'.*shape \\(25,\\).*expected \\(26,\\)"):
        norm.set_stats({"action": {"min": np.zeros(25), "max": np.ones(25)},
                        "state": {"min": np.zeros(26), "max": np.ones(26)}})
    with pytest.raises(NormalizerError, match="'state'.*max < min"):
        norm["state"].set_stats(np.ones(26), np.zeros(26))
    with pytest.raises(NormalizerError, match="'state'.*does not end in"):
        norm["state"].normalize(torch.zeros(4, 25))
    with pytest.raises(NormalizerError, match="no normaliser for field 'image'"):
        norm["image"]


def test_policy_actions_are_clamped_to_joint_limits() -> None:
    config = DiffusionPolicyConfig(d_model=16, n_layers=1, n_heads=2, keypoint_hidden=(16,), state_hidden=(16,))
    limits = np.stack([np.full(26, -0.1), np.full(26, 0.2)], axis=1)
    limits[0] = [-5.0, 5.0]
    policy = DiffusionPolicy(config, limits).eval()
    # Demonstrated actions span +-10 rad, so un-normalised samples leave the narrow limits.
    policy.set_normalizer_stats({"action": {"min": np.full(26, -10.0), "max": np.full(26, 10.0)},
                                 "state": {"min": np.zeros(26), "max": np.ones(26)},
                                 "keypoints": {"min": np.zeros((10, 3)), "max": np.ones((10, 3))}})
    obs = {"state": torch.zeros(4, 1, 26), "keypoints": torch.zeros(4, 1, 10, 3)}
    actions = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0), num_inference_steps=2)
    assert actions[..., 1:].min() >= -0.1 and actions[..., 1:].max() <= 0.2
    assert (actions[..., 1:] == 0.2).any() or (actions[..., 1:] == -0.1).any()
    assert actions[..., 0].abs().max() <= 5.0
