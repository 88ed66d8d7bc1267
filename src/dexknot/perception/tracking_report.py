"""Tracking quality of the ``track`` stage against synthetic ground truth.

Per video (:func:`video_quality`): TAP-Vid metrics ("first" query mode, 256 x 256 scaling,
see :mod:`dexknot.perception.tracking_metrics`), 3-D keypoint error in millimetres (over
frames where the keypoint is valid and visible in the ground truth), mask IoU against the
ground-truth bag labels, and the mean 2-D error per frame (pixels of the original image,
over ground-truth-visible keypoints) for the error-over-time plot.

Aggregation (:func:`aggregate_quality`): means over videos (TAP-Vid averages per video),
per deformation state and overall. NaN values (an empty denominator) are left out of the
metrics, because DVC metrics and MLflow take finite numbers only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dexknot.io.atomic import atomic_write_figure
from dexknot.perception.tracking_metrics import average_over_videos, keypoint_error_mm, tapvid_metrics

BAG_LABELS = (1, 2, 3)  # ground-truth mask labels of the bag: body, left handle, right handle
SUMMARY_KEYS = ("delta_avg", "average_jaccard", "occlusion_accuracy", "delta_1", "delta_2", "delta_4", "delta_8",
                "delta_16", "kp3d_mean_mm", "kp3d_median_mm", "mask_iou")


def mask_iou(pred: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(T,) IoU of (T, H, W) predicted masks with the bag labels of (T, H, W) ground truth (NaN if both empty)."""
    p = np.asarray(pred) != 0
    g = np.isin(np.asarray(labels), BAG_LABELS)
    inter = (p & g).reshape(len(p), -1).sum(axis=1)
    union = (p | g).reshape(len(p), -1).sum(axis=1)
    return np.where(union > 0, inter / np.maximum(union, 1), np.nan)


def video_quality(arrays: Mapping[str, np.ndarray], truth: Mapping[str, np.ndarray],
                  image_size: tuple[int, int]) -> dict[str, Any]:
    """Quality of one tracked video (arrays as in the track store) against its ground truth.

    Args:
        truth: ``keypoints_2d`` (T, 10, 2) px, ``visible`` (T, 10) bool, optional
            ``keypoints_3d`` (T, 10, 3) m base frame and ``masks`` (T, H, W) labels.
        image_size: (height, width) in pixels.
    Returns:
        TAP-Vid keys, ``kp3d_*_mm``, ``mask_iou`` and ``error_px_per_frame`` (list of T floats,
        NaN where no keypoint is visible).
    """
    gt2d = np.asarray(truth["keypoints_2d"], dtype=np.float64)
    gt_vis = np.asarray(truth["visible"], dtype=bool)
    out: dict[str, Any] = dict(tapvid_metrics(gt2d, gt_vis, arrays["tracks_2d"], arrays["visible"], image_size))
    err = np.linalg.norm(np.asarray(arrays["tracks_2d"], dtype=np.float64) - gt2d, axis=2)
    count = gt_vis.sum(axis=1)
    per_frame = np.where(count > 0, np.where(gt_vis, err, 0.0).sum(axis=1) / np.maximum(count, 1), np.nan)
    out["error_px_per_frame"] = [float(x) for x in per_frame]
    if "keypoints_3d" in truth:
        kp = keypoint_error_mm(arrays["keypoints_3d"], truth["keypoints_3d"], arrays["keypoints_valid"], gt_vis)
        out.update({"kp3d_mean_mm": kp["mean_mm"], "kp3d_median_mm": kp["median_mm"], "kp3d_p90_mm": kp["p90_mm"],
                    "kp3d_n": kp["n"]})
    if "masks" in truth:
        out["mask_iou"] = float(np.nanmean(mask_iou(arrays["mask"], truth["masks"])))
    return out


def _finite(metrics: Mapping[str, float]) -> dict[str, float]:
    return {k: round(float(v), 4) for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)}


def aggregate_quality(videos: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """``{"overall": {...}, "<deformation>": {...}}`` means over the videos that have ``quality``."""
    scored = [v for v in videos if "quality" in v]
    if not scored:
        return {}

    def summary(group: Sequence[Mapping[str, Any]]) -> dict[str, float]:
        rows = [{k: float(v["quality"].get(k, float("nan"))) for k in SUMMARY_KEYS} for v in group]
        return {**_finite(average_over_videos(rows)), "n_videos": len(group)}

    out = {"overall": summary(scored)}
    for label in sorted({v["deformation"] for v in scored}):
        out[label] = summary([v for v in scored if v["deformation"] == label])
    return out


def error_over_time(videos: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Per deformation, the mean over its videos of the per-frame 2-D error (px); ragged lengths padded NaN."""
    curves: dict[str, np.ndarray] = {}
    for label in sorted({v["deformation"] for v in videos if "quality" in v}):
        rows = [np.asarray(v["quality"]["error_px_per_frame"], dtype=np.float64)
                for v in videos if "quality" in v and v["deformation"] == label]
        length = max(len(r) for r in rows)
        padded = np.full((len(rows), length), np.nan)
        for i, r in enumerate(rows):
            padded[i, : len(r)] = r
        with np.errstate(all="ignore"):
            curves[label] = np.nanmean(padded, axis=0) if np.isfinite(padded).any() else padded[0]
    return curves


def plot_error_over_time(videos: Sequence[Mapping[str, Any]], path: str | Path) -> Any:
    """Write a PNG of the 2-D keypoint error over time per deformation; returns the figure.

    Without ground truth in any video the PNG says so (the file is a declared DVC output).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    curves = error_over_time(videos)
    for label, curve in curves.items():
        ax.plot(np.arange(len(curve)), curve, marker=".", label=label)
    if curves:
        ax.set_xlabel("frame")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("mean 2-D keypoint error (px)")
        ax.set_ylim(bottom=0)
        ax.legend(title="deformation")
        ax.grid(alpha=0.3)
    else:
        ax.text(0.5, 0.5, "no ground truth in the ingested videos", ha="center", va="center")
        ax.set_axis_off()
    ax.set_title("Keypoint tracking error over time (ground-truth-visible points)")
    fig.tight_layout()
    atomic_write_figure(fig, path)
    return fig
