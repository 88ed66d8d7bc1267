"""LK tracker on synthetic textured videos with known motion, drift, occlusion and recovery."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from tests.perception.perception_synth import DEPTH_SCALE, textured_image, warp

from dexknot.perception.point_tracking import LKTrackerParams, LucasKanadeTracker, PointTracker, track_video

H, W = 480, 640


def _points(seed: int, n: int = 10) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([150, 150], [490, 330], (n, 2)).astype(np.float32)


def test_lk_is_a_point_tracker(lk_params):
    assert isinstance(LucasKanadeTracker(lk_params, DEPTH_SCALE), PointTracker)


def test_known_shift_is_tracked_subpixel(lk_params):
    img = textured_image(H, W, 0)
    pts = _points(1)
    step = np.array([1.3, 0.7])
    frames = [warp(img, np.array([[1, 0, step[0] * t], [0, 1, step[1] * t]])) for t in range(30)]
    tracks, visible = track_video(LucasKanadeTracker(lk_params, DEPTH_SCALE), frames, pts)
    gt = pts[None] + step[None, None] * np.arange(30)[:, None, None]
    assert tracks.shape == (30, 10, 2) and visible.shape == (30, 10) and visible.dtype == bool
    err = np.linalg.norm(tracks - gt, axis=2)
    assert err.max() < 0.3, err.max()
    assert visible.all()


def test_known_affine_motion_is_tracked(lk_params):
    img = textured_image(H, W, 0)
    pts = _points(2)
    frames, gts = [], []
    for t in range(40):  # 0.5 deg/frame rotation, 0.2 %/frame zoom, drifting centre
        m = cv2.getRotationMatrix2D((320, 240), 0.5 * t, 1 + 0.002 * t)
        m[:, 2] += [1.3 * t, 0.7 * t]
        frames.append(warp(img, m))
        gts.append(pts @ m[:, :2].T + m[:, 2])
    tracks, visible = track_video(LucasKanadeTracker(lk_params, DEPTH_SCALE), frames, pts)
    err = np.linalg.norm(tracks - np.array(gts), axis=2)
    assert err.max() < 2.0, err.max()
    assert np.median(err) < 0.6
    assert visible.all()


def _sliding_object(t: int, bg: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """A textured band moving right 1 px/frame over a static textured background."""
    o = warp(obj, np.array([[1, 0, float(t)], [0, 1, 0]]))
    xs = np.arange(W)[None, :]
    inside = np.repeat((xs >= 200 + t) & (xs < 360 + t), H, 0)
    inside[:150] = False
    inside[330:] = False
    return np.where(inside[..., None], o, bg)


def test_reanchoring_removes_drift_that_forward_backward_misses(lk_params):
    # Near the object's edge the LK window sees mostly the static background, so the flow
    # is consistently wrong (forward-backward passes) and the point slides off the object.
    # A 21 px window reaches the background from these points (the default 15 px does not).
    lk_params = dataclasses.replace(lk_params, win_size=21)
    bg, obj = textured_image(H, W, 1), textured_image(H, W, 2)
    frames = [_sliding_object(t, bg, obj) for t in range(40)]
    pts = np.array([[206, 260], [206, 200], [207, 300]], np.float32)
    gt = pts[None] + np.array([1.0, 0.0])[None, None] * np.arange(40)[:, None, None]
    anchored, _ = track_video(LucasKanadeTracker(lk_params, DEPTH_SCALE), frames, pts)
    plain, _ = track_video(LucasKanadeTracker(dataclasses.replace(lk_params, reanchor_ncc=2.0), DEPTH_SCALE), frames, pts)
    err_anchored = np.linalg.norm(anchored - gt, axis=2)
    err_plain = np.linalg.norm(plain - gt, axis=2)
    assert err_plain[-1].min() > 5.0, "the scenario must make plain LK drift"
    assert err_anchored.max() < 1.0, err_anchored.max()


def test_replaced_patch_is_flagged_and_point_recovers(lk_params):
    img = textured_image(H, W, 3)
    other = textured_image(H, W, 4)
    pts = _points(5)
    step = np.array([1.0, 0.5])
    target = 3
    frames, gts = [], []
    for t in range(40):
        f = warp(img, np.array([[1, 0, step[0] * t], [0, 1, step[1] * t]]))
        gt = pts + step * t
        if 10 <= t < 20:  # a foreign 41 x 41 patch (a hand) covers point 3
            u, v = np.rint(gt[target]).astype(int)
            f = f.copy()
            f[v - 20 : v + 21, u - 20 : u + 21] = other[v - 20 : v + 21, u - 20 : u + 21]
        frames.append(f)
        gts.append(gt)
    tracks, visible = track_video(LucasKanadeTracker(lk_params, DEPTH_SCALE), frames, pts)
    others = np.arange(10) != target
    assert visible[:10].all()
    assert not visible[11:20, target].any(), visible[:, target]
    assert visible[:, others].mean() > 0.97
    # recovered once the patch is gone, at the right place
    assert visible[22:, target].all(), visible[:, target]
    err = np.linalg.norm(tracks - np.array(gts), axis=2)
    assert err[22:, target].max() < 0.5
    assert err[:, others].max() < 1.0


def test_depth_jump_flags_occlusion(lk_params):
    img = textured_image(H, W, 6)
    pts = _points(7)
    frames = [img] * 6
    depths = []
    for t in range(6):
        d = np.full((H, W), 800, np.uint16)
        if t >= 3:  # something 10 cm closer, with the same texture, in front of point 0
            u, v = np.rint(pts[0]).astype(int)
            d[v - 15 : v + 16, u - 15 : u + 16] = 700
        depths.append(d)
    _, visible = track_video(LucasKanadeTracker(lk_params, DEPTH_SCALE), frames, pts, depths=depths)
    assert visible[:3].all()
    assert not visible[3:, 0].any()
    assert visible[:, 1:].all()


def test_leaving_the_mask_flags_occlusion(lk_params):
    img = textured_image(H, W, 8)
    pts = _points(9)
    masks = []
    for t in range(5):
        m = np.ones((H, W), np.uint8)
        if t >= 2:
            u, v = np.rint(pts[4]).astype(int)
            m[v - 10 : v + 11, u - 10 : u + 11] = 0
        masks.append(m)
    _, visible = track_video(LucasKanadeTracker(lk_params, DEPTH_SCALE), [img] * 5, pts, masks=masks)
    assert visible[:2].all()
    assert not visible[2:, 4].any()
    assert np.delete(visible, 4, axis=1).all()


def test_errors_name_the_problem(lk_params):
    tracker = LucasKanadeTracker(lk_params, DEPTH_SCALE)
    with pytest.raises(RuntimeError, match="before init"):
        tracker.step(textured_image(H, W, 0))
    with pytest.raises(ValueError, match="win_size"):
        dataclasses.replace(lk_params, win_size=4)
    with pytest.raises(ValueError, match="masks"):
        track_video(tracker, [textured_image(H, W, 0)] * 3, _points(0), masks=[None])
    tracker.init(textured_image(H, W, 0), _points(0))
    with pytest.raises(ValueError, match="frame"):
        tracker.step(np.zeros((10, 10, 3), np.uint8))


def test_tracker_is_deterministic(lk_params):
    img = textured_image(H, W, 0)
    frames = [warp(img, np.array([[1, 0, 0.9 * t], [0, 1, -0.4 * t]])) for t in range(10)]
    a = track_video(LucasKanadeTracker(lk_params, DEPTH_SCALE), frames, _points(3))
    b = track_video(LucasKanadeTracker(lk_params, DEPTH_SCALE), frames, _points(3))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_params_type_is_frozen(lk_params):
    assert isinstance(lk_params, LKTrackerParams)
    with pytest.raises(dataclasses.FrozenInstanceError):
        lk_params.win_size = 5  # type: ignore[misc]
