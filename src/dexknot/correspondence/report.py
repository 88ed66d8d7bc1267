"""Correspondence report: keypoint identification on held-out frames, learned vs geometric.

For every evaluated frame, the 10 reference keypoints are identified in the frame's cloud
by the learned encoder (argmax of feature similarity with the reference features) and by
the geometric baseline (centroid + principal-axes alignment, then nearest point). The error
of keypoint i is the 3-D distance (cm) between the identified point and the frame's lifted
keypoint i (the track store's ``keypoints_3d``); unlabelled keypoints are not scored.

Figures: the feature field (first 3 PCA components of the features as RGB) on one cloud
per deformation, and the identified vs true keypoints on the same clouds.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dexknot.correspondence.identification import (
    ReferenceObservation,
    encode_cloud,
    identify_keypoints,
    identify_keypoints_geometric,
)
from dexknot.correspondence.pointnet2 import PointNet2Encoder
from dexknot.correspondence.track_pairs import TrackFrame
from dexknot.io.atomic import atomic_write_bytes

log = logging.getLogger(__name__)

METHODS = ("learned", "geometric")
CM_PER_M = 100.0


@dataclass(frozen=True)
class FrameResult:
    """Identification on one frame: errors (K,) cm per method, NaN where the keypoint is unlabelled."""

    video_id: str
    deformation: str
    frame: int
    errors_cm: dict[str, np.ndarray]
    positions: dict[str, np.ndarray]
    reliable: np.ndarray


def evaluate_frames(encoder: PointNet2Encoder, reference: ReferenceObservation, frames: Sequence[TrackFrame],
                    similarity_threshold: float, progress: bool = False) -> list[FrameResult]:
    """Identify the reference keypoints in every frame with both methods."""
    from tqdm import tqdm

    results = []
    for frame in tqdm(frames, desc="identify", unit="frame", disable=not progress):
        learned = identify_keypoints(encoder, reference, frame.cloud, similarity_threshold, frame.color)
        geometric = identify_keypoints_geometric(reference.cloud, reference.keypoint_idx, frame.cloud)
        errors, positions = {}, {}
        for name, found in (("learned", learned), ("geometric", geometric)):
            err = np.linalg.norm(found.positions - frame.keypoints_3d, axis=1) * CM_PER_M
            errors[name] = np.where(frame.valid, err, np.nan).astype(np.float64)
            positions[name] = found.positions
        results.append(FrameResult(frame.video_id, frame.deformation, frame.frame, errors, positions,
                                   learned.reliable))
    return results


def summarise(errors_cm: np.ndarray, thresholds_cm: Sequence[float]) -> dict[str, float]:
    """Mean error (cm), median, and the share within each threshold, over the finite entries."""
    finite = errors_cm[np.isfinite(errors_cm)]
    if finite.size == 0:
        return {"n_keypoints": 0}
    out = {"mean_error_cm": round(float(finite.mean()), 3), "median_error_cm": round(float(np.median(finite)), 3),
           "n_keypoints": int(finite.size)}
    for t in thresholds_cm:
        out[f"within_{t:g}cm"] = round(float((finite <= t).mean()), 4)
    return out


def aggregate(results: Sequence[FrameResult], thresholds_cm: Sequence[float]) -> dict[str, Any]:
    """{deformation: {"n_frames", "learned": summary, "geometric": summary}, ..., "all": ...}.

    The deformations appear in sorted order, then "all"; the learned encoder's share of
    reliable keypoints (similarity above the threshold) is given per deformation.
    """
    groups: dict[str, list[FrameResult]] = {}
    for r in results:
        groups.setdefault(r.deformation, []).append(r)
    out: dict[str, Any] = {}
    for name, members in [*sorted(groups.items()), ("all", list(results))]:
        if not members:
            continue
        entry: dict[str, Any] = {"n_frames": len(members)}
        for method in METHODS:
            entry[method] = summarise(np.concatenate([m.errors_cm[method] for m in members]), thresholds_cm)
        entry["learned_reliable_share"] = round(float(np.mean(np.concatenate([m.reliable for m in members]))), 4)
        out[name] = entry
    return out


def _pca_colours(features: np.ndarray) -> np.ndarray:
    """First 3 principal components of (N, d) features, each min-max scaled to [0, 1] -> (N, 3) RGB."""
    centred = features - features.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    proj = centred @ vt[:3].T
    if proj.shape[1] < 3:
        proj = np.pad(proj, ((0, 0), (0, 3 - proj.shape[1])))
    span = proj.max(axis=0) - proj.min(axis=0)
    return (proj - proj.min(axis=0)) / np.where(span > 0, span, 1.0)


def _figure_bytes(figure: Any) -> bytes:
    import io

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, metadata={"Software": None})
    return buffer.getvalue()


def _side_view(axis: Any, cloud: np.ndarray) -> tuple[int, int]:
    """The two coordinates spanning the cloud best (largest extents), for a 2-D scatter."""
    extent = cloud.max(axis=0) - cloud.min(axis=0)
    first, second = sorted(np.argsort(extent)[::-1][:2].tolist())
    labels = "xyz"
    axis.set_xlabel(f"{labels[first]} (m)")
    axis.set_ylabel(f"{labels[second]} (m)")
    axis.set_aspect("equal")
    return first, second


def plot_report_figures(encoder: PointNet2Encoder, examples: Mapping[str, tuple[TrackFrame, FrameResult]],
                        figures_dir: str | Path) -> list[Path]:
    """Write ``encoder_feature_field.png`` and ``encoder_identification.png`` (one panel per deformation).

    Args:
        examples: {deformation: (frame, its FrameResult)}.
    Returns:
        the two paths.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    names = sorted(examples)
    figures_dir = Path(figures_dir)
    paths = []
    n = max(1, len(names))
    field_fig, field_axes = plt.subplots(1, n, figsize=(3.6 * n, 3.6), squeeze=False)
    ident_fig, ident_axes = plt.subplots(1, n, figsize=(3.6 * n, 3.6), squeeze=False)
    for column, name in enumerate(names):
        frame, result = examples[name]
        colours = _pca_colours(encode_cloud(encoder, frame.cloud, frame.color))
        for axes in (field_axes, ident_axes):
            axes[0, column].set_title(f"{name}: {frame.video_id} t={frame.frame}", fontsize=8)
        a, b = _side_view(field_axes[0, column], frame.cloud)
        field_axes[0, column].scatter(frame.cloud[:, a], frame.cloud[:, b], c=colours, s=1.5, linewidths=0)
        a, b = _side_view(ident_axes[0, column], frame.cloud)
        axis = ident_axes[0, column]
        axis.scatter(frame.cloud[:, a], frame.cloud[:, b], c="0.8", s=1.0, linewidths=0)
        valid = frame.valid
        axis.scatter(frame.keypoints_3d[valid, a], frame.keypoints_3d[valid, b], facecolors="none", edgecolors="k",
                     s=40, label="true")
        axis.scatter(result.positions["learned"][:, a], result.positions["learned"][:, b], c="tab:red", marker="x",
                     s=30, label="learned")
        axis.scatter(result.positions["geometric"][:, a], result.positions["geometric"][:, b], c="tab:blue",
                     marker="+", s=30, label="geometric")
        for i in np.flatnonzero(valid):
            axis.plot([frame.keypoints_3d[i, a], result.positions["learned"][i, a]],
                      [frame.keypoints_3d[i, b], result.positions["learned"][i, b]], c="tab:red", lw=0.6)
    if names:
        ident_axes[0, 0].legend(fontsize=7, loc="best")
    field_fig.suptitle("feature field: first 3 PCA components as RGB", fontsize=9)
    ident_fig.suptitle("identified vs true keypoints (o true, x learned, + geometric)", fontsize=9)
    for figure, file in ((field_fig, "encoder_feature_field.png"), (ident_fig, "encoder_identification.png")):
        figure.tight_layout()
        path = figures_dir / file
        atomic_write_bytes(path, _figure_bytes(figure))
        plt.close(figure)
        paths.append(path)
    return paths
