"""TAP-Vid metrics and 3-D keypoint error on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from dexknot.perception.tracking_metrics import average_over_videos, keypoint_error_mm, tapvid_metrics

SIZE = (480, 640)


def _gt(t: int = 8, n: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    tracks = rng.uniform([0, 0], [640, 480], (t, n, 2))
    visible = np.ones((t, n), bool)
    return tracks, visible


def test_perfect_tracks_score_100():
    tracks, visible = _gt()
    visible[3:5, 1] = False
    m = tapvid_metrics(tracks, visible, tracks, visible, SIZE)
    assert m["average_jaccard"] == 100.0 and m["delta_avg"] == 100.0 and m["occlusion_accuracy"] == 100.0


def test_all_occluded_prediction_gives_oa_equal_to_occlusion_share_and_zero_jaccard():
    tracks, visible = _gt(t=11, n=3)
    visible[4:8, 0] = False  # 4 of the 30 evaluated frames (frames 1..10) occluded
    visible[1:3, 2] = False  # 2 more
    pred_vis = np.zeros_like(visible)
    m = tapvid_metrics(tracks, visible, tracks, pred_vis, SIZE)
    evaluated = visible[1:]
    assert m["n_eval_frames"] == 30
    assert m["occlusion_accuracy"] == pytest.approx(100 * (~evaluated).mean())
    assert m["average_jaccard"] == 0.0
    assert m["delta_avg"] == 100.0  # positions are still right where the point is visible


def test_thresholds_are_applied_after_scaling_to_256():
    t, n = 3, 1
    gt = np.full((t, n, 2), 100.0)
    pred = gt.copy()
    # 640 px wide -> 256: an x error of 7.5 px is 3 px at 256: within 4, 8, 16 only
    pred[1:, 0, 0] += 7.5
    vis = np.ones((t, n), bool)
    m = tapvid_metrics(gt, vis, pred, vis, SIZE)
    assert [m[f"delta_{x}"] for x in (1, 2, 4, 8, 16)] == [0.0, 0.0, 100.0, 100.0, 100.0]
    assert m["delta_avg"] == pytest.approx(60.0)
    assert m["average_jaccard"] == pytest.approx(60.0)  # TP 2 / (2 + FP 2) = 0 for 1, 2


def test_first_query_mode_skips_frames_up_to_first_visibility():
    gt = np.zeros((6, 1, 2))
    vis = np.array([[False], [False], [True], [True], [True], [True]])
    pred = gt.copy()
    pred[:3] += 100.0  # wrong only at and before the query frame (2): not evaluated
    m = tapvid_metrics(gt, vis, pred, np.ones_like(vis), SIZE)
    assert m["n_eval_frames"] == 3
    assert m["delta_avg"] == 100.0 and m["average_jaccard"] == 100.0
    assert m["occlusion_accuracy"] == 100.0


def test_jaccard_counts_false_positives_on_occluded_frames():
    gt, vis = _gt(t=5, n=1)
    vis[2:4, 0] = False  # evaluated frames 1..4: visible at 1 and 4
    m = tapvid_metrics(gt, vis, gt, np.ones_like(vis), SIZE)  # predicts visible everywhere
    # TP = 2, gt positives = 2, FP = 2 -> Jaccard 50 at every threshold; OA = 2 of 4
    assert m["average_jaccard"] == pytest.approx(50.0)
    assert m["occlusion_accuracy"] == pytest.approx(50.0)


def test_never_visible_points_are_left_out_and_nan_predictions_are_misses():
    gt, vis = _gt(t=4, n=2)
    vis[:, 1] = False
    pred = gt.copy()
    pred[2, 0] = np.nan
    m = tapvid_metrics(gt, vis, pred, vis, SIZE)
    assert m["n_points"] == 1 and m["n_eval_frames"] == 3
    assert m["delta_avg"] == pytest.approx(200 / 3)


def test_shape_errors_name_the_argument():
    gt, vis = _gt()
    with pytest.raises(ValueError, match="pred_tracks"):
        tapvid_metrics(gt, vis, gt[:2], vis, SIZE)
    with pytest.raises(ValueError, match="gt_visible"):
        tapvid_metrics(gt, vis[:, :1], gt, vis, SIZE)


def test_average_over_videos_ignores_nan():
    avg = average_over_videos([{"a": 10.0, "b": float("nan")}, {"a": 30.0, "b": 4.0}])
    assert avg == {"a": 20.0, "b": 4.0}


def test_keypoint_error_in_mm():
    gt = np.zeros((2, 3, 3))
    pred = gt.copy()
    pred[..., 0] = [[0.001, 0.002, 0.5], [0.003, 0.004, 0.5]]
    valid = np.ones((2, 3), bool)
    visible = np.array([[True, True, False], [True, True, False]])
    e = keypoint_error_mm(pred, gt, valid, visible)
    assert e["n"] == 4
    assert e["mean_mm"] == pytest.approx(2.5) and e["median_mm"] == pytest.approx(2.5)
    assert e["per_keypoint_mean_mm"][:2] == pytest.approx([2.0, 3.0]) and np.isnan(e["per_keypoint_mean_mm"][2])
    none = keypoint_error_mm(pred, gt, np.zeros((2, 3), bool))
    assert none["n"] == 0 and np.isnan(none["mean_mm"])
