"""RGB-D geometry on synthetic depth: planes, clouds of exactly n_pc points, keypoint lifting."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tests.perception.perception_synth import CX, CY, FX, FY, looking_down_camera, render_plane_depth

from dexknot.config.perception import CloudParams
from dexknot.core.camera import Intrinsics
from dexknot.perception.geometry import (
    attach_to_cloud,
    back_project,
    box_pixels,
    build_cloud,
    crop_to_box,
    drop_small_components,
    farthest_point_sample,
    image_statistical_outliers,
    keypoint_visibility,
    lift_keypoints,
    lookup_depth,
    transform_points,
)

K = Intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, width=640, height=480)
SCALE = 0.001
# The test scenes put the table at z = 0 under a camera 0.6 m above it (not the sim world).
CLOUD = dataclasses.replace(
    CloudParams(), workspace_min=[-1.0, -1.0, -0.05], workspace_max=[1.0, 1.0, 1.0], max_points_before_filter=12288
)


def test_back_projection_of_a_plane_recovers_the_plane():
    T = looking_down_camera(0.6, 25.0)
    depth = render_plane_depth(T, 0.02, SCALE)
    cam, pix = back_project(depth, K, SCALE)
    assert len(cam) == np.count_nonzero(depth)
    base = transform_points(T, cam)
    # every point lies on z = 0.02 m up to the 1 mm depth quantisation (scaled by the tilt)
    assert np.abs(base[:, 2] - 0.02).max() < 1.5e-3
    centroid = base.mean(axis=0)
    normal = np.linalg.svd(base - centroid, full_matrices=False)[2][2]
    assert abs(abs(normal[2]) - 1.0) < 1e-4
    # pixel indices address the depth image
    v, u = np.divmod(pix, 640)
    np.testing.assert_allclose(cam[:, 2], depth[v, u] * SCALE)


def test_back_projection_honours_mask_and_rejects_bad_input():
    depth = np.full((480, 640), 500, np.uint16)
    mask = np.zeros((480, 640), np.uint8)
    mask[100:110, 200:220] = 1
    cam, pix = back_project(depth, K, SCALE, mask)
    assert len(cam) == 200
    with pytest.raises(ValueError, match="mask"):
        back_project(depth, K, SCALE, mask[:10])
    with pytest.raises(ValueError, match="depth_scale"):
        back_project(depth, K, 0.0)
    with pytest.raises(ValueError, match="camera_to_base"):
        transform_points(np.eye(3), cam)


def test_cloud_has_exactly_n_pc_points_in_the_workspace():
    T = looking_down_camera(0.6, 20.0)
    depth = render_plane_depth(T, 0.0, SCALE)
    mask = np.zeros_like(depth)
    mask[100:400, 150:500] = 1
    cloud = build_cloud(depth, mask, K, SCALE, T, CLOUD, np.random.default_rng(0))
    assert cloud.points.shape == (4096, 3) and cloud.points.dtype == np.float32
    assert cloud.valid and not cloud.resampled and cloud.n_unique == 4096
    assert len(np.unique(cloud.pixel_index)) == 4096
    assert np.all(mask.ravel()[cloud.pixel_index] == 1)
    assert np.abs(cloud.points[:, 2]).max() < 2e-3
    # FPS spreads points: the sample covers the masked region's extent
    cam, _ = back_project(depth, K, SCALE, mask)
    full = transform_points(T, cam)
    np.testing.assert_allclose(cloud.points[:, :2].min(0), full[:, :2].min(0), atol=0.01)
    np.testing.assert_allclose(cloud.points[:, :2].max(0), full[:, :2].max(0), atol=0.01)
    # deterministic
    again = build_cloud(depth, mask, K, SCALE, T, CLOUD, np.random.default_rng(1))
    np.testing.assert_array_equal(cloud.points, again.points)


@pytest.mark.parametrize("method", ["image", "open3d"])
def test_workspace_crop_and_outlier_removal(method):
    T = looking_down_camera(0.6, 0.0)
    depth = render_plane_depth(T, 0.0, SCALE)
    mask = np.zeros_like(depth)
    mask[100:400, 150:500] = 1
    noisy = depth.copy()
    rng = np.random.default_rng(3)
    rows, cols = rng.integers(100, 400, 40), rng.integers(150, 500, 40)
    noisy[rows, cols] = 300  # flying pixels 30 cm in front of the table
    params = dataclasses.replace(CLOUD, max_points_before_filter=200_000, outlier_method=method)
    cloud = build_cloud(noisy, mask, K, SCALE, T, params, np.random.default_rng(0))
    assert cloud.counts["inliers"] <= cloud.counts["cropped"] - 40
    assert cloud.points[:, 2].max() < 2e-3  # none of the flying pixels survived
    cropped = build_cloud(
        depth, mask, K, SCALE, T, dataclasses.replace(CLOUD, workspace_min=[0.0, -1.0, -1.0]), np.random.default_rng(0)
    )
    assert cropped.points[:, 0].min() >= 0.0
    assert cropped.counts["cropped"] < cloud.counts["masked"]


def test_small_cloud_is_resampled_with_replacement_and_flagged():
    T = looking_down_camera(0.6, 0.0)
    depth = render_plane_depth(T, 0.0, SCALE)
    mask = np.zeros_like(depth)
    mask[200:220, 300:330] = 1  # 600 points
    cloud = build_cloud(depth, mask, K, SCALE, T, CLOUD, np.random.default_rng(0))
    assert cloud.points.shape == (4096, 3)
    # outlier removal may drop a few corner points of the regular grid
    assert cloud.resampled and cloud.valid and cloud.n_unique == cloud.counts["inliers"]
    assert 550 <= cloud.n_unique <= 600
    assert len(np.unique(cloud.pixel_index)) == cloud.n_unique
    tiny = mask * 0
    tiny[200:210, 300:310] = 1  # 100 points < min_points
    small = build_cloud(depth, tiny, K, SCALE, T, CLOUD, np.random.default_rng(0))
    assert small.resampled and not small.valid and 0 < small.n_unique <= 100
    empty = build_cloud(depth, mask * 0, K, SCALE, T, CLOUD, np.random.default_rng(0))
    assert not empty.valid and empty.n_unique == 0 and np.all(empty.pixel_index == -1)
    assert empty.points.shape == (4096, 3)


def test_fps_returns_exactly_n_distinct_points():
    pts = np.random.default_rng(0).random((20000, 3))
    idx = farthest_point_sample(pts, 4096, 7)
    assert idx.shape == (4096,) and len(np.unique(idx)) == 4096
    with pytest.raises(ValueError, match="n_samples"):
        farthest_point_sample(pts[:10], 4096, 7)


def test_depth_lookup_is_a_robust_median_and_flags_holes():
    depth = np.zeros((480, 640), np.uint16)
    depth[95:106, 95:106] = 800
    depth[100, 100] = 0  # hole right at the point
    depth[99, 101] = 5000  # spike
    z, ok = lookup_depth(depth, np.array([[100.2, 99.8], [300, 300], [-5, 10]]), SCALE, 2, 3)
    assert ok.tolist() == [True, False, False]
    assert z[0] == pytest.approx(0.8)
    assert np.isnan(z[1])


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_depth_lookup_equals_numpy_nanmedian_bitwise(dtype):
    """The lookup's own row median replaced np.nanmedian: equal to it bit for bit, odd and even valid counts,
    integer depth units and fractional ones, windows cut by the image border."""
    rng = np.random.default_rng(3)
    depth = rng.uniform(200, 3000, (60, 80)).astype(dtype)
    depth[rng.random(depth.shape) < 0.4] = 0
    points = np.concatenate([rng.uniform([-3, -3], [83, 63], (400, 2)), [[0, 0], [79.4, 59.6]]])
    z, ok = lookup_depth(depth, points, SCALE, 2, 1)
    uv = np.rint(points).astype(int)
    expected = np.full(len(points), np.nan)
    for i, (u, v) in enumerate(uv):
        if 0 <= u < 80 and 0 <= v < 60:
            window = depth[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3].astype(np.float64).ravel()
            window[window <= 0] = np.nan
            if np.isfinite(window).any():
                expected[i] = np.nanmedian(window) * SCALE
    counts = [int((depth[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3] > 0).sum()) for u, v in uv]
    assert ok.sum() > 300 and len({c % 2 for c in counts}) == 2
    np.testing.assert_array_equal(ok, np.isfinite(expected))
    np.testing.assert_array_equal(z.view(np.int64)[ok], expected.view(np.int64)[ok])


def test_lift_keypoints_and_attach_to_cloud():
    T = looking_down_camera(0.6, 15.0)
    depth = render_plane_depth(T, 0.0, SCALE)
    pts = np.array([[320, 240], [100, 400], [600, 50], [320, 240]], np.float64)
    visible = np.array([True, True, True, False])
    kp, ok = lift_keypoints(pts, visible, depth, K, SCALE, T, 2, 3)
    assert ok.tolist() == [True, True, True, False]
    assert np.abs(kp[ok, 2]).max() < 2e-3
    assert np.isnan(kp[3]).all()
    cloud = np.array([[0.0, 0.0, 0.0], kp[1] + [0.001, 0, 0], [5.0, 5.0, 5.0]])
    index, dist = attach_to_cloud(kp, ok, cloud, max_distance=0.01)
    assert index[1] == 1 and dist[1] == pytest.approx(0.001)
    assert index[3] == -1
    far = attach_to_cloud(kp, ok, cloud[2:], max_distance=0.01)[0]
    assert np.all(far == -1)



def test_keypoint_visibility_sees_the_surface_and_not_what_lies_behind_or_outside() -> None:
    T = looking_down_camera(0.6, 15.0)
    depth = render_plane_depth(T, 0.0, SCALE)
    on_table, _ = lift_keypoints(np.array([[320.0, 240.0], [100.0, 400.0]]), np.ones(2, bool), depth, K, SCALE, T, 2, 3)
    under_table = on_table[0] - [0.0, 0.0, 0.05]  # 5 cm under the table top: the table hides it
    above_table = on_table[1] + [0.0, 0.0, 0.05]  # floating in front of the table: nothing returns its depth
    out_of_view = np.array([5.0, 0.0, 0.0])
    points = np.stack([on_table[0], on_table[1], under_table, above_table, out_of_view, np.full(3, np.nan)])
    seen = keypoint_visibility(points, depth, K, SCALE, T, window_radius=2, tolerance_m=0.015)
    assert seen.tolist() == [True, True, False, False, False, False]
    # The tolerance is what separates a seen point from a hidden one.
    assert keypoint_visibility(under_table[None], depth, K, SCALE, T, window_radius=2, tolerance_m=0.1).all()
    # A hole in the depth image sees nothing.
    assert not keypoint_visibility(on_table[:1], np.zeros_like(depth), K, SCALE, T, 2, 0.015).any()


def test_drop_small_components_keeps_large_areas_and_thin_long_ones() -> None:
    mask = np.zeros((40, 60), np.uint8)
    mask[5:25, 5:25] = 1      # the bag: 400 px
    mask[30, 5:55] = 1        # a thin handle seen end to end: 50 px, one pixel wide
    mask[2, 50:52] = 1        # speckle: 2 px
    mask[36:38, 40:42] = 1    # speckle: 4 px, diagonal neighbour of nothing
    kept = drop_small_components(mask, 20)
    assert kept.dtype == np.uint8
    assert kept[5:25, 5:25].all() and kept[30, 5:55].all()
    assert kept.sum() == 400 + 50
    np.testing.assert_array_equal(drop_small_components(mask, 0), mask)


def _outliers_by_offsets(depth, valid, intrinsics, depth_scale, r, std_ratio):
    """The image outlier statistic computed directly: every window offset's distances with np.linalg.norm."""
    out = np.zeros(depth.shape, bool)
    ok = valid & (depth > 0)
    h, w = ok.shape
    z = depth.astype(np.float32) * np.float32(depth_scale)
    uu = (np.arange(w, dtype=np.float32) - intrinsics.cx) / intrinsics.fx
    vv = (np.arange(h, dtype=np.float32) - intrinsics.cy) / intrinsics.fy
    xyz = np.stack([z * uu[None, :], z * vv[:, None], z], axis=-1)
    pad_xyz, pad_ok = np.pad(xyz, ((r, r), (r, r), (0, 0))), np.pad(ok, r)
    dist_sum, count = np.zeros((h, w), np.float32), np.zeros((h, w), np.int32)
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            if dv or du:
                n_ok = pad_ok[r + dv:r + dv + h, r + du:r + du + w] & ok
                d = np.linalg.norm(pad_xyz[r + dv:r + dv + h, r + du:r + du + w] - xyz, axis=-1)
                dist_sum += np.where(n_ok, d, 0.0)
                count += n_ok
    has = ok & (count > 0)
    mean_d = np.where(has, dist_sum / np.maximum(count, 1), np.inf)
    limit = mean_d[has].mean() + std_ratio * mean_d[has].std()
    out[:] = has & (mean_d <= limit)
    return out


@pytest.fixture(scope="module")
def robot_scene():
    """A noisy head-camera depth frame of the robot world (uint16 mm), its intrinsics and camera_to_base."""
    import dexknot.sim  # noqa: F401  (selects MUJOCO_GL=egl before mujoco is imported)
    from dexknot.config import KnotParams, RobotParams, SynthParams
    from dexknot.sim.camera import HeadCamera, camera_to_base
    from dexknot.sim.catalog import load_catalog
    from dexknot.sim.depth_noise import apply_depth_noise, to_depth_units
    from dexknot.sim.robot_world import build_robot_world
    from tests.conftest import CATALOG

    synth = SynthParams(catalog=str(CATALOG))
    world = build_robot_world(load_catalog(CATALOG).bags["bag04"], "VC", synth, RobotParams(), KnotParams(),
                              np.random.default_rng(5))
    camera = HeadCamera(world.model, "head", synth.world.zfar)
    try:
        frame = camera.render(world.data, labels=False)
    finally:
        camera.close()
    noisy = apply_depth_noise(frame.depth, camera.intrinsics.fx, synth.depth_noise, np.random.default_rng(0))
    return to_depth_units(noisy, SCALE), camera.intrinsics, camera_to_base(world.data, "head")


def test_box_pixels_are_the_back_projected_transformed_and_cropped_points(robot_scene):
    depth, intrinsics, T = robot_scene
    params = CloudParams()
    points, pixels = box_pixels(depth, intrinsics, SCALE, T, params.workspace_min, params.workspace_max)
    cam, all_pixels = back_project(depth, intrinsics, SCALE)
    base = transform_points(T, cam)
    inside = crop_to_box(base, np.asarray(params.workspace_min), np.asarray(params.workspace_max))
    assert 1000 < len(pixels) < inside.size / 2  # the box cuts the table away
    np.testing.assert_array_equal(pixels, all_pixels[inside])
    np.testing.assert_allclose(points, base[inside], rtol=0, atol=1e-12)
    mask = np.zeros_like(depth)
    mask[200:300] = 1
    masked_points, masked_pixels = box_pixels(depth, intrinsics, SCALE, T, params.workspace_min,
                                              params.workspace_max, mask)
    np.testing.assert_array_equal(masked_pixels, pixels[(pixels // depth.shape[1] >= 200)
                                                        & (pixels // depth.shape[1] < 300)])


@pytest.mark.parametrize("radius", [1, 2])
def test_image_outliers_equal_the_per_offset_statistic_bitwise(robot_scene, radius):
    depth, intrinsics, T = robot_scene
    params = CloudParams()
    _, pixels = box_pixels(depth, intrinsics, SCALE, T, params.workspace_min, params.workspace_max)
    valid = np.zeros(depth.size, bool)
    valid[pixels] = True
    valid = valid.reshape(depth.shape)
    inliers = image_statistical_outliers(depth, valid, intrinsics, SCALE, radius, 2.0)
    expected = _outliers_by_offsets(depth, valid, intrinsics, SCALE, radius, 2.0)
    assert 0 < (valid & ~inliers).sum() < valid.sum() / 10
    np.testing.assert_array_equal(inliers, expected)
