"""The one identification cloud: the cloud the encoder is given, built from the bundle's record of
the cloud it was trained on (:class:`dexknot.correspondence.bundle.TrainingCloud`).

Every user of the encoder (demos, evaluation and runtime through
:class:`dexknot.perception.online_keypoints.OnlineKeypoints`, annotation proposals) calls
:func:`identification_cloud` or, for a cloud already built with the record's source settings,
:func:`to_training_cloud`: the source cloud (``track.cloud`` of training: n_pc points by FPS
after the crop and outlier removal), then ``n_points`` of them drawn uniformly without
replacement (:func:`dexknot.correspondence.track_pairs.subsample_index`, training's own draw).
The encoder centres and scales the cloud itself. A robot scene has no bag mask: its own
workspace box (``demos.identify_cloud``, above the table) is intersected with the record's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from dexknot.config.perception import CloudParams
from dexknot.core.camera import Intrinsics
from dexknot.core.errors import DexKnotError
from dexknot.correspondence.bundle import TrainingCloud
from dexknot.correspondence.track_pairs import subsample_index
from dexknot.perception.geometry import Cloud, build_cloud

# The settings a user's own cloud block may not change: they define the training distribution.
DISTRIBUTION_FIELDS = ("n_points", "max_points_before_filter", "outlier_method", "outlier_neighbors",
                       "outlier_window_radius", "outlier_std_ratio", "fps_bucket_height", "min_points")


class IdentificationCloudError(DexKnotError, ValueError):
    """A user's cloud settings differ from the cloud the encoder was trained on."""


def check_cloud_settings(cloud: CloudParams, record: TrainingCloud, where: str) -> None:
    """Raise :class:`IdentificationCloudError` naming every field of ``cloud`` (the user's settings,
    e.g. ``demos.identify_cloud``) that differs from the record's source cloud (the box may differ)."""
    differing = [f"{name}={getattr(cloud, name)!r} (trained: {getattr(record.source, name)!r})"
                 for name in DISTRIBUTION_FIELDS if getattr(cloud, name) != getattr(record.source, name)]
    if differing:
        raise IdentificationCloudError(f"{where}: {', '.join(differing)}; the encoder bundle was trained on other "
                                       "clouds (its config.json training_cloud.source = track.cloud of training): "
                                       "set these as in track.cloud or retrain the encoder")


def source_params(record: TrainingCloud, scene_min: Sequence[float] | None = None,
                  scene_max: Sequence[float] | None = None) -> CloudParams:
    """The record's source cloud settings with the crop box intersected with the scene box (base frame, m)."""
    low = np.asarray(record.source.workspace_min, float)
    high = np.asarray(record.source.workspace_max, float)
    if scene_min is not None:
        low = np.maximum(low, np.asarray(scene_min, float))
    if scene_max is not None:
        high = np.minimum(high, np.asarray(scene_max, float))
    if (high < low).any():
        raise IdentificationCloudError(f"the scene box {list(scene_min or [])}..{list(scene_max or [])} does not "
                                       f"overlap the training cloud's box {record.source.workspace_min}.."
                                       f"{record.source.workspace_max} (demos.identify_cloud vs track.cloud)")
    return dataclasses.replace(record.source, workspace_min=low.tolist(), workspace_max=high.tolist())


def to_training_cloud(cloud: Cloud, record: TrainingCloud, rng: np.random.Generator) -> Cloud:
    """``record.n_points`` points of a source cloud (``record.source.n_points`` points), drawn as training does.

    Returns a :class:`Cloud` whose ``points`` (n_points, 3) and ``pixel_index`` (n_points,) are
    the kept rows, in their source order.
    """
    if len(cloud.points) != record.source.n_points:
        raise IdentificationCloudError(f"identification cloud: {len(cloud.points)} points, but the training clouds "
                                       f"were built with {record.source.n_points} (training_cloud.source.n_points)")
    index = subsample_index(len(cloud.points), record.n_points, rng)
    return Cloud(cloud.points[index], cloud.pixel_index[index], cloud.valid, cloud.resampled,
                 min(cloud.n_unique, len(index)), cloud.counts)


def identification_cloud(record: TrainingCloud, depth: np.ndarray, mask: np.ndarray | None,
                         intrinsics: Intrinsics, depth_scale: float, camera_to_base: np.ndarray,
                         rng: np.random.Generator, scene_min: Sequence[float] | None = None,
                         scene_max: Sequence[float] | None = None) -> Cloud:
    """The encoder's input cloud of one depth frame, exactly as the encoder was trained.

    Args:
        record: the bundle's training cloud record.
        depth: (H, W) depth units; mask: (H, W) non-zero = candidate pixels (bag, or off the robot), or None.
        intrinsics, depth_scale, camera_to_base: the camera (px; m per unit; (4, 4) camera-to-base).
        rng: the small-cloud fill and the uniform subsample draw.
        scene_min, scene_max: the user's workspace box (base frame, m), intersected with the record's.
    Returns:
        a :class:`Cloud` of ``record.n_points`` base-frame points (metres) with their pixels.
    """
    params = source_params(record, scene_min, scene_max)
    cloud = build_cloud(depth, mask, intrinsics, depth_scale, camera_to_base, params, rng)
    return to_training_cloud(cloud, record, rng)
