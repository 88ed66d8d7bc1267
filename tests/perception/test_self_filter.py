"""The robot self-filter: signed distances of the primitive shapes, and the rendered robot masked out."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import dexknot.sim  # noqa: F401  (selects MUJOCO_GL=egl before mujoco is imported)
from dexknot.config import RobotParams
from dexknot.core.joints import SIDES, joint_slice
from dexknot.perception.self_filter import RobotSelfFilter, _box_sdf, _capsule_sdf, _cylinder_sdf
from dexknot.robot.model import home_posture
from dexknot.sim.camera import LABEL_BAG, LABEL_LEFT_HANDLE, LABEL_RIGHT_HANDLE, camera_to_base


def test_primitive_signed_distances_against_closed_forms() -> None:
    points = np.array([[0.05, 0.0, 0.0], [0.0, 0.0, 0.3], [0.0, 0.0, 0.0], [0.03, 0.04, 0.25]])
    # Capsule radius 0.02, half-length 0.2 along z.
    np.testing.assert_allclose(_capsule_sdf(points, 0.02, 0.2),
                               [0.03, 0.08, -0.02, np.linalg.norm([0.03, 0.04, 0.05]) - 0.02], atol=1e-12)
    # Cylinder: the flat cap is a plane, its rim a circle.
    np.testing.assert_allclose(_cylinder_sdf(points, 0.02, 0.2), [0.03, 0.1, -0.02, np.hypot(0.03, 0.05)],
                               atol=1e-12)
    # Box half sizes (0.01, 0.02, 0.03): face, edge and inside distances.
    box = np.array([0.01, 0.02, 0.03])
    np.testing.assert_allclose(_box_sdf(points, box), [0.04, 0.27, -0.01, np.linalg.norm([0.02, 0.02, 0.22])],
                               atol=1e-12)


@pytest.fixture(scope="module")
def self_filter() -> RobotSelfFilter:
    return RobotSelfFilter(RobotParams(), margin_m=0.02)


def test_points_on_the_links_are_on_the_robot_and_far_points_are_not(self_filter) -> None:
    state = home_posture(RobotParams())
    self_filter.pose(state)
    data = self_filter.data
    on_links = np.array([data.body(f"{side}_link{i}").xpos for side in SIDES for i in (2, 4, 6)])
    far = np.array([[0.6, 0.0, 0.8], [2.0, 2.0, 2.0]])
    assert self_filter.on_robot(on_links, state).all()
    assert not self_filter.on_robot(far, state).any()
    assert (self_filter.signed_distance(on_links) < 0).all()


def test_the_filter_follows_the_joint_state(self_filter) -> None:
    state = home_posture(RobotParams())
    self_filter.pose(state)
    palm = self_filter.data.body("right_palm").xpos.copy()[None]
    moved = state.copy()
    moved[joint_slice("right", "arm").start] += 0.8  # shoulder yaw swings the hand away
    assert self_filter.on_robot(palm, state).all()
    assert not self_filter.on_robot(palm, moved).any()


def test_a_bad_state_is_named(self_filter) -> None:
    with pytest.raises(ValueError, match=r"joint state must be finite \(26,\)"):
        self_filter.on_robot(np.zeros((1, 3)), np.zeros(7))
    with pytest.raises(ValueError, match="margin_m"):
        RobotSelfFilter(RobotParams(), margin_m=-0.01)


def test_the_rendered_robot_is_masked_and_the_bag_kept(self_filter, robot_over_bag) -> None:
    synth, world, camera = robot_over_bag.synth, robot_over_bag.world, robot_over_bag.camera
    frame = camera.render(world.data)
    depth = np.round(frame.depth * 1000.0).astype(np.uint16)
    to_base = camera_to_base(world.data, "head")
    box_min, box_max = np.array([0.15, -0.6, synth.world.table_height + 0.005]), np.array([1.05, 0.6, 1.5])
    mask = self_filter.background_mask(depth, camera.intrinsics, 0.001, to_base, world.robot.qpos(world.data),
                                       box_min, box_max)
    bag = np.isin(frame.labels, [LABEL_BAG, LABEL_LEFT_HANDLE, LABEL_RIGHT_HANDLE]) & (depth > 0)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u] * 0.001
    rays = np.stack([(u - camera.intrinsics.cx) * z / camera.intrinsics.fx,
                     (v - camera.intrinsics.cy) * z / camera.intrinsics.fy, z], axis=1)
    base = rays @ to_base[:3, :3].T + to_base[:3, 3]
    in_box = np.zeros(depth.shape, bool)
    in_box[v, u] = np.all((base >= box_min) & (base <= box_max), axis=1)
    # Inside the box the scene is table top, bag and robot: what is neither bag nor table is robot.
    robot = in_box & ~bag
    assert robot.sum() > 1000 and bag.sum() > 1000
    assert mask[bag & in_box].mean() > 0.95
    assert mask[robot].mean() < 0.02


def test_the_kd_tree_search_gives_the_plain_distances_below_the_cutoff(self_filter) -> None:
    self_filter.pose(home_posture(RobotParams()))
    centres = self_filter.data.geom_xpos[self_filter.geoms]
    rng = np.random.default_rng(0)
    points = np.concatenate([centres[rng.integers(0, len(centres), 3000)] + rng.normal(0, 0.05, (3000, 3)),
                             rng.uniform(-1, 1.5, (2000, 3))])
    plain = self_filter.signed_distance(points)  # no cutoff: every geom against every point
    cut = self_filter.signed_distance(points, cutoff=0.03)  # > KD_TREE_MIN_POINTS points: the tree path
    close = plain < 0.03
    assert close.sum() > 1000 and (~close).sum() > 1000
    np.testing.assert_allclose(cut[close], plain[close], atol=1e-12)
    assert (cut[~close] >= 0.03).all()


def test_the_strided_mask_keeps_the_bag_and_no_more_of_the_robot(self_filter, robot_over_bag) -> None:
    """Testing every 3rd pixel against the model: at most a few robot pixels kept (what the
    exact test calls robot), and the bag lost only within a few pixels of the robot's silhouette."""
    synth, world, camera = robot_over_bag.synth, robot_over_bag.world, robot_over_bag.camera
    frame = camera.render(world.data)
    depth = np.round(frame.depth * 1000.0).astype(np.uint16)
    to_base = camera_to_base(world.data, "head")
    state = world.robot.qpos(world.data)
    box_min, box_max = np.array([0.15, -0.6, synth.world.table_height + 0.005]), np.array([1.05, 0.6, 1.5])
    exact = self_filter.background_mask(depth, camera.intrinsics, 0.001, to_base, state, box_min, box_max)
    strided = RobotSelfFilter(RobotParams(), margin_m=0.02, stride_px=3).background_mask(
        depth, camera.intrinsics, 0.001, to_base, state, box_min, box_max)
    robot = (exact == 0) & (strided != 0)
    lost = (exact != 0) & (strided == 0)
    assert exact.sum() > 1000
    assert robot.sum() <= 0.002 * exact.sum()
    assert lost.sum() <= 0.05 * exact.sum()
    # What the strided mask drops lies next to what the exact test calls robot (its margin band).
    near_robot = cv2.dilate((exact == 0).astype(np.uint8), np.ones((7, 7), np.uint8))
    assert near_robot[lost].all()
    with pytest.raises(ValueError, match="stride_px"):
        RobotSelfFilter(RobotParams(), margin_m=0.02, stride_px=0)


def test_the_robot_hides_what_lies_behind_it_from_the_camera(self_filter) -> None:
    state = home_posture(RobotParams())
    self_filter.pose(state)
    palm = self_filter.data.body("right_palm").xpos.copy()
    camera = palm + [0.0, 0.0, 0.6]  # straight above the right palm
    below_palm = palm - [0.0, 0.0, 0.1]
    beside = palm + [0.3, 0.3, -0.1]
    hidden = self_filter.hides(np.stack([below_palm, beside, np.full(3, np.nan)]), state, camera, 0.01, 0.02)
    assert hidden.tolist() == [True, False, False]
    # A point 1 cm under the palm's surface as the camera sees it (a handle the fingers touch) is hidden only
    # when the last skip_m of its sight line are tested too.
    height = np.linspace(0.1, 0.0, 201)
    line = palm + height[:, None] * [0.0, 0.0, 1.0]
    surface = height[np.flatnonzero(self_filter.signed_distance(line) < 0)[0]]
    held = palm + [0.0, 0.0, surface - 0.01]
    assert self_filter.hides(held[None], state, camera, 0.005, 0.0).all()
    assert not self_filter.hides(held[None], state, camera, 0.005, 0.02).any()
    # Swinging the arm away clears the sight line.
    moved = state.copy()
    moved[joint_slice("right", "arm").start] += 0.8
    assert not self_filter.hides(below_palm[None], moved, camera, 0.01, 0.02).any()
