"""The online keypoint provider (controller, demos, evaluation, runtime) on the small synthetic scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dexknot.config import RobotParams
from dexknot.config.perception import KeypointGuardParams, KeypointParams, TrackerParams
from dexknot.correspondence.bundle import load_bundle
from dexknot.perception.identification_cloud import identification_cloud
from dexknot.perception.online_keypoints import Camera, KeypointPerceptionError, KeypointSettings, OnlineKeypoints
from tests.policy.demo_data import (CAMERA_TO_BASE, INTRINSICS, SHIFT_PX, SMALL_IDENTIFY_CLOUD, base_metres_per_px,
                                    make_episode, write_encoder)


def provider(tmp_path: Path, source: str, robot: RobotParams | None = None) -> OnlineKeypoints:
    write_encoder(tmp_path, make_episode(4, seed=0))
    settings = KeypointSettings(source, SMALL_IDENTIFY_CLOUD, TrackerParams(), KeypointParams(), 0.5, robot,
                                0.02 if robot is not None else 0.0)
    return OnlineKeypoints(load_bundle(tmp_path), Camera(INTRINSICS, 0.001, np.asarray(CAMERA_TO_BASE, np.float64)),
                           settings)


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


def guarded(tmp_path: Path, enabled: bool, robot: RobotParams | None = None,
            local_radius_m: float = 0.0) -> OnlineKeypoints:
    write_encoder(tmp_path, make_episode(4, seed=0))
    settings = KeypointSettings("track", SMALL_IDENTIFY_CLOUD, TrackerParams(), KeypointParams(), 0.5, robot,
                                0.02 if robot is not None else 0.0,
                                guard=KeypointGuardParams(enabled=enabled, max_step_m=0.05,
                                                          local_radius_m=local_radius_m, reidentify_every=1))
    return OnlineKeypoints(load_bundle(tmp_path), Camera(INTRINSICS, 0.001, np.asarray(CAMERA_TO_BASE, np.float64)),
                           settings)


def test_the_guard_reidentifies_a_keypoint_that_jumped_instead_of_holding_it(tmp_path: Path) -> None:
    episode = make_episode(1, seed=0)
    # The bag moved 20 px and shows another side (another texture): the tracker loses every point.
    jump_px = 20
    other_side = make_episode(1, seed=1)
    moved_rgb, moved_depth = (np.roll(other_side.head_rgb[0], jump_px, axis=1),
                              np.roll(other_side.head_depth[0], jump_px, axis=1))
    shift = np.array([0.0, -jump_px * base_metres_per_px(), 0.0])
    results = {}
    for enabled in (False, True):
        online = guarded(tmp_path / str(enabled), enabled)
        first = online.step(episode.head_rgb[0], episode.head_depth[0], np.random.default_rng(0))
        assert first.valid.all() and (first.confidence >= 0).all()
        results[enabled] = online.step(moved_rgb, moved_depth, np.random.default_rng(0))
        error = np.linalg.norm(results[enabled].positions - (first.positions + shift), axis=1)
        results[enabled].error = error
    found = results[True]
    assert found.reidentified.all() and found.valid.all(), "every lost keypoint is re-identified on the cloud"
    # Re-identified = what the encoder finds on this frame's cloud (as a first frame would be identified).
    fresh = guarded(tmp_path / "fresh", True).step(moved_rgb, moved_depth, np.random.default_rng(0))
    np.testing.assert_allclose(found.positions, fresh.positions)
    np.testing.assert_allclose(found.confidence, fresh.confidence)
    assert (found.confidence > 0).all()
    assert np.median(found.error) < 0.03, "near the moved bag's keypoints (an untrained encoder: roughly)"
    # A local re-identification searches near the last positions (10 cm): the moved bag still reaches there.
    local = guarded(tmp_path / "local", True, local_radius_m=0.1)
    local.step(episode.head_rgb[0], episode.head_depth[0], np.random.default_rng(0))
    last = local.last.copy()
    near = local.step(moved_rgb, moved_depth, np.random.default_rng(0))
    assert near.reidentified.all()
    cloud = identification_cloud(local.bundle.training_cloud, moved_depth, None, INTRINSICS, 0.001, CAMERA_TO_BASE,
                                 np.random.default_rng(0), SMALL_IDENTIFY_CLOUD.workspace_min,
                                 SMALL_IDENTIFY_CLOUD.workspace_max)
    reachable = (np.linalg.norm(cloud.points[None] - last[:, None], axis=-1) <= 0.1).any(axis=1)
    assert 0 < reachable.sum() < 10
    moved_by = np.linalg.norm(near.positions - last, axis=1)
    assert (moved_by[reachable] <= 0.1 + 1e-6).all(), "found among the points near where it was last valid"
    plain = results[False]
    assert not plain.reidentified.any()
    assert not plain.valid.any(), "without the guard the keypoints lost in the jump are held stale"
    np.testing.assert_array_equal(plain.confidence, 0.0)
    assert np.median(plain.error) > 0.2


def test_the_guard_rejects_keypoints_outside_the_box_on_the_robot_or_jumping(tmp_path: Path) -> None:
    online = guarded(tmp_path, True, RobotParams())
    episode = make_episode(1, seed=0)
    state = np.zeros(26)
    first = online.step(episode.head_rgb[0], episode.head_depth[0], np.random.default_rng(0), state)
    positions = first.positions.copy()
    ok = np.ones(10, bool)
    np.testing.assert_array_equal(online.plausible(positions, ok, state), ok)
    positions[0, 2] = 0.70  # under the table top: outside the identification box
    positions[1] += [0.0, 0.08, 0.0]  # 8 cm in one step
    online.self_filter.pose(state)
    on_robot = [g for g in online.self_filter.geoms
                if np.all((online.self_filter.data.geom_xpos[g] >= SMALL_IDENTIFY_CLOUD.workspace_min)
                          & (online.self_filter.data.geom_xpos[g] <= SMALL_IDENTIFY_CLOUD.workspace_max))]
    assert on_robot, "a robot geom inside the box"
    positions[2] = online.self_filter.data.geom_xpos[on_robot[0]]
    online.last[2] = positions[2]  # no jump: only the robot check can reject it
    ok[3] = False  # not lifted (no depth)
    expected = np.array([False, False, False, False] + [True] * 6)
    np.testing.assert_array_equal(online.plausible(positions, ok, state), expected)


def test_a_keypoint_off_its_handle_is_rejected_by_its_neighbours(tmp_path: Path) -> None:
    online = guarded(tmp_path, True)
    # The reference keypoints themselves, moved rigidly: every handle as long as in the reference.
    reference = online.reference
    positions = reference.cloud[reference.keypoint_idx].astype(np.float64) + [0.1, -0.2, 0.05]
    valid = np.ones(10, bool)
    n_far, n_valid = online.stretched(positions, valid)
    np.testing.assert_array_equal(n_far, 0)
    np.testing.assert_array_equal(n_valid, [1, 2, 2, 2, 1, 1, 2, 2, 2, 1])  # chains 0-4 and 5-9
    reach = online.neighbour_distance.max()
    positions[2] += [0.0, 0.0, 3 * reach + 0.05]  # far off the left handle
    n_far, n_valid = online.stretched(positions, valid)
    np.testing.assert_array_equal(np.flatnonzero(n_far), [1, 2, 3])
    assert n_far[2] == n_valid[2] == 2, "both neighbours disagree with 2: it is the wrong one"


def test_a_keypoint_behind_the_robot_is_invalid_carried_and_not_reidentified(tmp_path: Path) -> None:
    online = guarded(tmp_path, True, RobotParams())
    episode = make_episode(2, seed=0)
    state = np.zeros(26)
    online.step(episode.head_rgb[0], episode.head_depth[0], np.random.default_rng(0), state)
    online.self_filter.pose(state)
    box_min, box_max = np.asarray(SMALL_IDENTIFY_CLOUD.workspace_min), np.asarray(SMALL_IDENTIFY_CLOUD.workspace_max)
    centres = online.self_filter.data.geom_xpos[online.self_filter.geoms]
    centre = centres[np.flatnonzero(np.all((centres >= box_min) & (centres <= box_max), axis=1))[0]]
    origin = np.asarray(CAMERA_TO_BASE, np.float64)[:3, 3]
    behind = centre + 0.1 * (centre - origin) / np.linalg.norm(centre - origin)  # 10 cm past a robot geom
    online.last[0] = behind
    found = online.step(episode.head_rgb[1], episode.head_depth[1], np.random.default_rng(0), state)
    assert online.hidden[0], "the sight line to where keypoint 0 should be passes through the robot"
    assert not found.valid[0] and found.confidence[0] == 0.0 and not found.reidentified[0]
    np.testing.assert_allclose(found.positions[0], behind)
    assert found.valid[~online.hidden].all(), "the others are tracked as before"


def test_a_lost_keypoint_moves_with_the_closed_hand_that_holds_it(tmp_path: Path) -> None:
    from dexknot.core.joints import joint_slice
    from dexknot.robot.model import hand_command

    online = guarded(tmp_path, True, RobotParams())
    episode = make_episode(1, seed=0)
    state = np.zeros(26)
    for side in ("left", "right"):
        state[joint_slice(side, "hand")] = hand_command(1.0)
    online.step(episode.head_rgb[0], episode.head_depth[0], np.random.default_rng(0), state)
    held_at = online.self_filter.arms.pinch(state)["right"]
    online.last[0] = held_at
    online.hand_motion.predict(online.last, state)  # the hands' positions at this keypoint state
    moved = state.copy()
    moved[joint_slice("right", "arm").start] += 0.3
    no_depth = np.zeros_like(episode.head_depth[0])
    found = online.step(episode.head_rgb[0], no_depth, np.random.default_rng(0), moved)
    assert not found.valid.any(), "no depth: nothing is seen"
    carried_to = online.self_filter.arms.pinch(moved)["right"]
    assert np.linalg.norm(carried_to - held_at) > 0.01
    np.testing.assert_allclose(found.positions[0], carried_to, atol=1e-9)
