"""Observation encoders: token shapes, per-step structure, DP3 permutation invariance, spatial softmax."""

from __future__ import annotations

import pytest
import torch

from dexknot.policy.obs_encoders import DP3PointEncoder, KeypointEncoder, ResNetImageEncoder, SpatialSoftmax

D = 32


@pytest.mark.parametrize("n_obs_steps", [1, 2])
def test_keypoint_encoder_tokens(n_obs_steps: int) -> None:
    encoder = KeypointEncoder(n_keypoints=10, state_dim=26, d_model=D, hidden=(32,), state_hidden=(32,))
    obs = {"keypoints": torch.randn(4, n_obs_steps, 10, 3), "state": torch.randn(4, n_obs_steps, 26)}
    tokens = encoder(obs)
    assert tokens.shape == (4, 2 * n_obs_steps, D)
    # Token order [scene_0, state_0, scene_1, ...]: the state token depends on the state only.
    obs2 = {"keypoints": obs["keypoints"] + 1.0, "state": obs["state"]}
    tokens2 = encoder(obs2)
    assert torch.allclose(tokens[:, 1::2], tokens2[:, 1::2])
    assert not torch.allclose(tokens[:, 0::2], tokens2[:, 0::2])


def test_keypoint_identity_matters() -> None:
    """Keypoints are flattened, so swapping two keypoints changes the token (they are not a set)."""
    encoder = KeypointEncoder(d_model=D, hidden=(32,), state_hidden=(32,))
    keypoints = torch.randn(1, 1, 10, 3)
    swapped = keypoints[:, :, [1, 0, *range(2, 10)]]
    state = torch.zeros(1, 1, 26)
    assert not torch.allclose(encoder({"keypoints": keypoints, "state": state})[:, 0],
                              encoder({"keypoints": swapped, "state": state})[:, 0])


def test_keypoint_validity_is_a_fourth_channel_per_keypoint() -> None:
    encoder = KeypointEncoder(d_model=D, hidden=(32,), state_hidden=(32,), validity=True)
    keypoints, state = torch.randn(2, 3, 10, 3), torch.randn(2, 3, 26)
    valid = torch.ones(2, 3, 10)
    assert encoder.check_scene({"keypoints": keypoints, "keypoints_valid": valid}).shape == (2, 3, 10, 4)
    tokens = encoder({"keypoints": keypoints, "keypoints_valid": valid, "state": state})
    assert tokens.shape == (2, 6, D)
    stale = valid.clone()
    stale[:, :, 4] = 0.0  # keypoint 4 held at its last value: same positions, another token
    other = encoder({"keypoints": keypoints, "keypoints_valid": stale, "state": state})
    assert not torch.allclose(tokens[:, 0::2], other[:, 0::2])
    assert torch.allclose(tokens[:, 1::2], other[:, 1::2])
    with pytest.raises(KeyError, match="keypoints_valid"):
        encoder({"keypoints": keypoints, "state": state})
    with pytest.raises(ValueError, match=r"'keypoints_valid'.*expected \(B, T_obs, 10\)"):
        encoder({"keypoints": keypoints, "keypoints_valid": valid[..., None], "state": state})


def test_dp3_encoder_shapes_and_point_order_invariance() -> None:
    encoder = DP3PointEncoder(d_model=D, state_hidden=(32,)).eval()
    points = torch.randn(2, 1, 512, 3)
    tokens = encoder({"pointcloud": points, "state": torch.randn(2, 1, 26)})
    assert tokens.shape == (2, 2, D)
    shuffled = points[:, :, torch.randperm(512)]
    tokens_shuffled = encoder({"pointcloud": shuffled, "state": torch.zeros(2, 1, 26)})
    assert torch.allclose(tokens[:, 0], tokens_shuffled[:, 0], atol=1e-6)
    # Any number of points (1024 as in DP3's larger setting).
    assert encoder({"pointcloud": torch.randn(1, 1, 1024, 3), "state": torch.zeros(1, 1, 26)}).shape == (1, 2, D)
    # The DP3 layout: 3 -> 64 -> 128 -> 256 with LayerNorm, then 256 -> 64 and LayerNorm.
    widths = [m.out_features for m in encoder.point_mlp if isinstance(m, torch.nn.Linear)]
    assert widths == [64, 128, 256]
    assert encoder.projection[0].out_features == 64 and isinstance(encoder.projection[1], torch.nn.LayerNorm)


def test_image_encoder_shapes() -> None:
    encoder = ResNetImageEncoder(image_shape=(3, 96, 128), d_model=D, base_width=8, group_size=4,
                                 n_spatial_keypoints=8, feature_dim=16, state_hidden=(32,))
    tokens = encoder({"image": torch.rand(2, 2, 3, 96, 128) * 2 - 1, "state": torch.randn(2, 2, 26)})
    assert tokens.shape == (2, 4, D)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in encoder.modules())
    n_blocks = sum(1 for m in encoder.modules() if m.__class__.__name__ == "BasicBlock")
    assert n_blocks == 8  # ResNet-18: 4 stages x 2 basic blocks


def test_spatial_softmax_finds_the_peak() -> None:
    pool = SpatialSoftmax(in_channels=1, n_keypoints=1)
    with torch.no_grad():
        pool.conv.weight.fill_(1.0)
        pool.conv.bias.zero_()
    feature = torch.zeros(1, 1, 5, 9)
    feature[0, 0, 4, 0] = 50.0  # bottom-left corner: x = -1, y = +1
    assert torch.allclose(pool(feature), torch.tensor([[-1.0, 1.0]]), atol=1e-4)


def test_encoders_name_bad_fields() -> None:
    encoder = KeypointEncoder(d_model=D, hidden=(32,), state_hidden=(32,))
    with pytest.raises(ValueError, match="'keypoints'.*expected"):
        encoder({"keypoints": torch.randn(1, 1, 9, 3), "state": torch.randn(1, 1, 26)})
    with pytest.raises(KeyError, match="state"):
        encoder({"keypoints": torch.randn(1, 1, 10, 3)})
    with pytest.raises(ValueError, match="disagree"):
        encoder({"keypoints": torch.randn(2, 1, 10, 3), "state": torch.randn(1, 1, 26)})


def test_image_crop_is_random_per_image_in_training_and_centred_at_inference() -> None:
    encoder = ResNetImageEncoder(image_shape=(3, 20, 30), base_width=8, group_size=4, n_spatial_keypoints=4,
                                 feature_dim=8, state_hidden=(8,), crop_fraction=0.9)
    assert encoder.crop_shape == (18, 27)
    # Each pixel holds its own coordinates, so a crop tells where it was cut.
    rows, cols = torch.meshgrid(torch.arange(20.0), torch.arange(30.0), indexing="ij")
    images = torch.stack([rows, cols, rows + cols]).expand(64, 3, 20, 30)
    torch.manual_seed(0)
    crops = encoder.train().crop(images)
    assert crops.shape == (64, 3, 18, 27)
    top, left = crops[:, 0, 0, 0], crops[:, 1, 0, 0]
    assert torch.equal(crops, torch.stack([images[0, :, int(t):int(t) + 18, int(x):int(x) + 27]
                                           for t, x in zip(top, left)]))
    assert len(set(zip(top.tolist(), left.tolist()))) > 10 and 0 <= top.min() and top.max() <= 2 and left.max() <= 3
    centred = encoder.eval().crop(images)
    assert torch.equal(centred, images[:, :, 1:19, 1:28])
    uncropped = ResNetImageEncoder(image_shape=(3, 20, 30), base_width=8, group_size=4, n_spatial_keypoints=4,
                                   feature_dim=8, state_hidden=(8,))
    assert uncropped.train().crop(images) is images
    with pytest.raises(ValueError, match="crop_fraction"):
        ResNetImageEncoder(image_shape=(3, 20, 30), crop_fraction=0.0)
