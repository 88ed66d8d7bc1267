"""Point-tracking quality: TAP-Vid metrics and 3-D keypoint error.

TAP-Vid (Doersch et al. 2022), following the definitions of the reference implementation
(google-deepmind/tapnet ``compute_tapvid_metrics``), for one video, "first" query mode:
- each point's query frame is the first frame where it is visible in the ground truth;
  only frames strictly after it are evaluated; points never visible are left out;
- coordinates are scaled to a 256 x 256 image before thresholding;
- delta^x: among evaluated frames where the point is visible (ground truth), the share
  predicted within x pixels (strictly less than x), for x in ``thresholds``;
  delta_avg is their mean;
- Occlusion Accuracy: share of evaluated frames whose predicted visibility equals the
  ground truth;
- Jaccard at x: TP / (TP + FN + FP) where TP = visible, predicted visible and within x;
  FN = visible and not TP; FP = predicted visible and (occluded or not within x);
  Average Jaccard is the mean over ``thresholds``.
All values are percentages (0..100); a quantity with an empty denominator is NaN.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

TAPVID_THRESHOLDS = (1, 2, 4, 8, 16)
TAPVID_SIZE = (256, 256)


def _check(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")


def _ratio(num: float, den: float) -> float:
    return 100.0 * num / den if den > 0 else float("nan")


def tapvid_metrics(
    gt_tracks: np.ndarray,
    gt_visible: np.ndarray,
    pred_tracks: np.ndarray,
    pred_visible: np.ndarray,
    image_size: tuple[int, int],
    thresholds: Sequence[float] = TAPVID_THRESHOLDS,
    eval_size: tuple[int, int] = TAPVID_SIZE,
) -> dict[str, float]:
    """TAP-Vid metrics of one video in "first" query mode (see the module docstring).

    Args:
        gt_tracks, pred_tracks: (T, N, 2) pixel coordinates (u, v) in the original image.
        gt_visible, pred_visible: (T, N) bool.
        image_size: (height, width) of the original image, pixels.
        thresholds: the x of delta^x, pixels at ``eval_size``.
        eval_size: (height, width) the coordinates are rescaled to (TAP-Vid: 256 x 256).

    Returns:
        {"delta_1", ..., "delta_avg", "occlusion_accuracy", "jaccard_1", ...,
        "average_jaccard", "n_points", "n_eval_frames"}: percentages, plus counts.
    """
    gt_tracks = np.asarray(gt_tracks, dtype=np.float64)
    if gt_tracks.ndim != 3 or gt_tracks.shape[2] != 2:
        raise ValueError(f"gt_tracks: expected (T, N, 2), got {gt_tracks.shape}")
    t, n, _ = gt_tracks.shape
    pred_tracks = np.asarray(pred_tracks, dtype=np.float64)
    gt_vis = np.asarray(gt_visible, dtype=bool)
    pred_vis = np.asarray(pred_visible, dtype=bool)
    _check("pred_tracks", pred_tracks, (t, n, 2))
    _check("gt_visible", gt_vis, (t, n))
    _check("pred_visible", pred_vis, (t, n))
    h, w = image_size
    scale = np.array([eval_size[1] / w, eval_size[0] / h])

    ever = gt_vis.any(axis=0)
    first = np.argmax(gt_vis, axis=0)
    evaluate = (np.arange(t)[:, None] > first[None, :]) & ever[None, :]
    # Predictions may be NaN for untracked points: they are never "within" a threshold.
    dist = np.linalg.norm((pred_tracks - gt_tracks) * scale, axis=2)
    dist = np.where(np.isfinite(dist), dist, np.inf)

    out: dict[str, float] = {}
    out["occlusion_accuracy"] = _ratio(np.sum((pred_vis == gt_vis) & evaluate), np.sum(evaluate))
    visible_eval = gt_vis & evaluate
    deltas, jaccards = [], []
    for x in thresholds:
        within = dist < x
        correct = within & visible_eval
        delta = _ratio(np.sum(correct), np.sum(visible_eval))
        tp = np.sum(correct & pred_vis)
        fp = np.sum(pred_vis & (~gt_vis | ~within) & evaluate)
        jac = _ratio(tp, np.sum(visible_eval) + fp)
        key = f"{x:g}"
        out[f"delta_{key}"] = delta
        out[f"jaccard_{key}"] = jac
        deltas.append(delta)
        jaccards.append(jac)
    out["delta_avg"] = float(np.mean(deltas))
    out["average_jaccard"] = float(np.mean(jaccards))
    out["n_points"] = float(np.sum(ever))
    out["n_eval_frames"] = float(np.sum(evaluate))
    return out


def average_over_videos(per_video: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Mean of each metric over videos (TAP-Vid averages per video), ignoring NaNs."""
    if not per_video:
        return {}
    keys = per_video[0].keys()
    out = {}
    for k in keys:
        vals = np.array([m[k] for m in per_video], dtype=np.float64)
        out[k] = float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else float("nan")
    return out


def keypoint_error_mm(
    pred: np.ndarray, gt: np.ndarray, pred_valid: np.ndarray, gt_visible: np.ndarray | None = None
) -> dict[str, object]:
    """3-D keypoint error in millimetres over frames where both are defined.

    Args:
        pred, gt: (T, N, 3) metres (same frame, e.g. base frame).
        pred_valid: (T, N) bool, where the prediction exists.
        gt_visible: optional (T, N) bool; when given only visible ground truth counts.

    Returns:
        {"mean_mm", "median_mm", "p90_mm", "n": count, "per_keypoint_mean_mm": list of N
        (NaN where a keypoint never counts)}.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[2] != 3:
        raise ValueError(f"gt: expected (T, N, 3), got {gt.shape}")
    _check("pred", pred, gt.shape)
    ok = np.asarray(pred_valid, dtype=bool)
    _check("pred_valid", ok, gt.shape[:2])
    if gt_visible is not None:
        vis = np.asarray(gt_visible, dtype=bool)
        _check("gt_visible", vis, gt.shape[:2])
        ok = ok & vis
    ok = ok & np.all(np.isfinite(pred), axis=2) & np.all(np.isfinite(gt), axis=2)
    err = np.linalg.norm(pred - gt, axis=2) * 1000.0
    sel = err[ok]
    per_kp = [float(np.mean(err[ok[:, i], i])) if np.any(ok[:, i]) else float("nan") for i in range(gt.shape[1])]
    nan = float("nan")
    return {
        "mean_mm": float(np.mean(sel)) if sel.size else nan,
        "median_mm": float(np.median(sel)) if sel.size else nan,
        "p90_mm": float(np.percentile(sel, 90)) if sel.size else nan,
        "n": int(sel.size),
        "per_keypoint_mean_mm": per_kp,
    }
