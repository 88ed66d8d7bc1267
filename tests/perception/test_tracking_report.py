"""Tracking quality of tracked videos against ground truth: per video, per deformation, over time."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from dexknot.perception.tracking_report import (
    aggregate_quality,
    error_over_time,
    mask_iou,
    plot_error_over_time,
    video_quality,
)

T, H, W = 6, 48, 64


def _truth(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    masks = np.zeros((T, H, W), np.uint8)
    masks[:, 10:30, 10:40] = 1  # bag body
    masks[:, 5:10, 20:22] = 2  # a handle
    masks[:, 30:40, 0:10] = 4  # the hand: not bag
    return {"keypoints_2d": rng.uniform([0, 0], [W, H], (T, 10, 2)).astype(np.float32),
            "visible": np.ones((T, 10), bool),
            "keypoints_3d": rng.normal(0.5, 0.1, (T, 10, 3)).astype(np.float32),
            "masks": masks}


def _perfect(truth: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {"tracks_2d": truth["keypoints_2d"].copy(), "visible": truth["visible"].copy(),
            "keypoints_3d": truth["keypoints_3d"].copy(), "keypoints_valid": truth["visible"].copy(),
            "mask": np.isin(truth["masks"], (1, 2, 3)).astype(np.uint8)}


def test_perfect_tracking_scores_full_marks() -> None:
    truth = _truth()
    q = video_quality(_perfect(truth), truth, (H, W))
    assert q["average_jaccard"] == q["delta_avg"] == q["occlusion_accuracy"] == 100.0
    assert q["kp3d_mean_mm"] == 0.0 and q["kp3d_n"] == T * 10
    assert q["mask_iou"] == 1.0
    assert q["error_px_per_frame"] == [0.0] * T


def test_keypoint_error_is_in_millimetres_over_valid_visible_points() -> None:
    truth = _truth()
    pred = _perfect(truth)
    pred["keypoints_3d"] = pred["keypoints_3d"] + np.array([0.003, 0.0, 0.004], np.float32)  # 5 mm off
    pred["keypoints_valid"][:, 0] = False  # not lifted: left out
    pred["keypoints_3d"][:, 0] = np.nan
    truth["visible"][2, 1] = False  # occluded in the ground truth: left out
    q = video_quality(pred, truth, (H, W))
    assert q["kp3d_mean_mm"] == pytest.approx(5.0, abs=1e-3) and q["kp3d_n"] == T * 9 - 1


def test_per_frame_error_averages_visible_points_only() -> None:
    truth = _truth()
    pred = _perfect(truth)
    pred["tracks_2d"][3] += np.array([3.0, 4.0], np.float32)  # 5 px off in frame 3
    pred["tracks_2d"][4, 0] += 100.0  # far off, but occluded in the ground truth
    truth["visible"][4, 0] = False
    truth["visible"][5] = False
    q = video_quality(pred, truth, (H, W))
    err = q["error_px_per_frame"]
    assert err[3] == pytest.approx(5.0, abs=1e-4) and err[4] == pytest.approx(0.0, abs=1e-4)
    assert math.isnan(err[5])


def test_mask_iou_counts_bag_labels_only() -> None:
    labels = np.zeros((1, 4, 4), np.uint8)
    labels[0, :2, :2] = 1
    labels[0, 2:, 2:] = 4  # hand
    pred = np.zeros((1, 4, 4), np.uint8)
    pred[0, :2, :] = 1
    assert mask_iou(pred, labels)[0] == pytest.approx(0.5)
    assert math.isnan(mask_iou(np.zeros((1, 4, 4)), np.zeros((1, 4, 4)))[0])


def _videos() -> list[dict]:
    truth = _truth()
    good = video_quality(_perfect(truth), truth, (H, W))
    shifted = _perfect(truth)
    shifted["tracks_2d"][1:] += np.array([0.0, 40.0], np.float32)  # 40 px off (> 16 px at 256 scale) after frame 0
    bad = video_quality(shifted, truth, (H, W))
    return [{"video_id": "a", "deformation": "VC", "quality": good},
            {"video_id": "b", "deformation": "VC", "quality": bad},
            {"video_id": "c", "deformation": "TF", "quality": good},
            {"video_id": "d", "deformation": "IF"}]  # no ground truth


def test_aggregate_averages_per_deformation_and_overall() -> None:
    agg = aggregate_quality(_videos())
    assert set(agg) == {"overall", "VC", "TF"}
    assert agg["VC"]["n_videos"] == 2 and agg["overall"]["n_videos"] == 3
    assert agg["VC"]["delta_avg"] == pytest.approx(50.0) and agg["TF"]["delta_avg"] == 100.0
    assert agg["overall"]["average_jaccard"] == pytest.approx(200.0 / 3, abs=1e-3)
    json.dumps(agg, allow_nan=False)  # finite numbers only (DVC metrics, MLflow)
    assert aggregate_quality([{"video_id": "x", "deformation": "VC"}]) == {}


def test_error_over_time_and_its_plot(tmp_path: Path) -> None:
    curves = error_over_time(_videos())
    assert set(curves) == {"VC", "TF"}
    assert curves["VC"][0] == 0.0 and curves["VC"][1] == pytest.approx(20.0, abs=1e-4)
    path = tmp_path / "figures" / "tracking_error.png"
    plot_error_over_time(_videos(), path)
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 200
    plot_error_over_time([{"video_id": "x", "deformation": "VC"}], tmp_path / "empty.png")
    assert (tmp_path / "empty.png").stat().st_size > 1000
