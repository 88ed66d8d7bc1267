"""The online keypoint provider (controller, demos, evaluation, runtime) on the small synthetic scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dexknot.config import RobotParams
from dexknot.config.perception import KeypointParams, TrackerParams
from dexknot.correspondence.identification import ReferenceObservation
from dexknot.correspondence.pointnet2 import load_encoder
from dexknot.perception.online_keypoints import Camera, KeypointPerceptionError, KeypointSettings, OnlineKeypoints
from tests.policy.demo_data import (CAMERA_TO_BASE, INTRINSICS, SHIFT_PX, SMALL_IDENTIFY_CLOUD, base_metres_per_px,
                                    make_episode, write_encoder)


def provider(tmp_path: Path, source: str, robot: RobotParams | None = None) -> OnlineKeypoints:
    encoder_path, reference_path = write_encoder(tmp_path, make_episode(4, seed=0))
    settings = KeypointSettings(source, SMALL_IDENTIFY_CLOUD, TrackerParams(), KeypointParams(), 0.5, robot,
                                0.02 if robot is not None else 0.0)
    return OnlineKeypoints(load_encoder(encoder_path), ReferenceObservation.load(reference_path),
                           Camera(INTRINSICS, 0.001, np.asarray(CAMERA_TO_BASE, np.float64)), settings)


def test_tracking_follows_the_bag_and_holds_lost_points(tmp_path: Path) -> None:
    episode = make_episode(5, seed=0)
    online = provider(tmp_path, "track")
    rng = np.random.default_rng(0)
    first = online.step(episode.head_rgb[0], episode.head_depth[0], rng)
    assert first.valid.all() and first.reliable is not None
    assert np.allclose(first.positions[:, 2], 0.85, atol=0.01)
    for t in range(1, 5):
        found = online.step(episode.head_rgb[t], episode.head_depth[t], rng)
    np.testing.assert_allclose(found.positions[:, 1] - first.positions[:, 1],
                               -4 * SHIFT_PX * base_metres_per_px(), atol=0.003)
    held = online.step(episode.head_rgb[4], np.zeros_like(episode.head_depth[0]), rng)
    assert not held.valid.any(), "no depth: nothing can be lifted"
    np.testing.assert_array_equal(held.positions, found.positions)


def test_first_step_needs_a_cloud_and_source_is_checked(tmp_path: Path) -> None:
    online = provider(tmp_path, "reidentify")
    episode = make_episode(2, seed=0)
    with pytest.raises(KeypointPerceptionError, match="fewer than min_points=64"):
        online.step(episode.head_rgb[0], np.zeros_like(episode.head_depth[0]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="must be one of"):
        provider(tmp_path, "ground_truth")


def test_the_self_filter_needs_the_joint_state_and_keeps_a_bag_away_from_the_robot(tmp_path: Path) -> None:
    episode = make_episode(2, seed=0)
    plain = provider(tmp_path, "reidentify").step(episode.head_rgb[0], episode.head_depth[0],
                                                  np.random.default_rng(0))
    online = provider(tmp_path, "reidentify", RobotParams())
    with pytest.raises(ValueError, match="needs the joint state"):
        online.step(episode.head_rgb[0], episode.head_depth[0], np.random.default_rng(0))
    far = np.zeros(26)  # zero joint angles: the arms are nowhere near the synthetic scene
    filtered = online.step(episode.head_rgb[0], episode.head_depth[0], np.random.default_rng(0), far)
    np.testing.assert_array_equal(filtered.positions, plain.positions)
