"""Keypoints x_t from the head camera, step by step, as the controller needs them.

The same code serves demonstration preprocessing (``demos`` stage), evaluation in
simulation and the robot runtime:

- ``track`` (the paper): at the first step, identify the 10 keypoints on the bag cloud with
  the correspondence encoder (argmax feature similarity to the reference observation);
  then follow their pixels with the online point tracker and lift them to 3-D with depth;
- ``reidentify`` (the "w/o TAP" ablation): identify on every step's cloud.

A keypoint that cannot be lifted at a step (occluded, no depth, empty cloud) keeps its
last value and is reported invalid, so the policy always gets finite input. The cloud is
the depth inside a workspace box (``identify_cloud``) that starts just above the table:
at the first step the hands are away and only the bag remains (no segmentation prompt
is needed, and a demonstration has no annotation to give one).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dexknot.perception.backends import make_point_tracker
from dexknot.perception.geometry import PinholeIntrinsics, build_cloud, lift_keypoints
from dexknot.perception.params import CloudParams, KeypointParams, TrackerParams
from dexknot.policy.keypoint_identification import ReferenceObservation, identify_keypoints

N_KEYPOINTS = 10
ONLINE_SOURCES = ("track", "reidentify")


class IdentificationError(RuntimeError):
    """The first step gives no cloud to identify the keypoints on."""


class OnlineKeypoints:
    """Online keypoint provider for one episode; call :meth:`step` once per control step, in order.

    Args:
        source: "track" or "reidentify".
        encoder: the trained PointNet++ encoder (eval mode); reference: O_ref.
        intrinsics, depth_scale, camera_to_base: the head camera (pixels; metres per depth
            unit; (4, 4) OpenCV camera to base frame).
        identify_cloud: cloud knobs for identification (n_pc points, workspace box).
        tracker: point tracker knobs (``track.tracker``); keypoints: lifting knobs (``track.keypoints``).
        similarity_threshold: identified keypoints below it are listed in :attr:`warnings`.
        rng_for_step: generator for the with-replacement fill of a small cloud at a step
            (makes the output reproducible).
    """

    def __init__(self, source: str, encoder, reference: ReferenceObservation, intrinsics: PinholeIntrinsics,
                 depth_scale: float, camera_to_base: np.ndarray, identify_cloud: CloudParams,
                 tracker: TrackerParams, keypoints: KeypointParams, similarity_threshold: float,
                 rng_for_step: Callable[[int], np.random.Generator]):
        if source not in ONLINE_SOURCES:
            raise ValueError(f"keypoint source: expected one of {ONLINE_SOURCES}, got {source!r}")
        self.source, self.encoder, self.reference = source, encoder, reference
        self.intrinsics, self.depth_scale = intrinsics, depth_scale
        self.camera_to_base = np.asarray(camera_to_base, np.float64)
        self.identify_cloud, self.keypoint_params = identify_cloud, keypoints
        self.similarity_threshold, self.rng_for_step = similarity_threshold, rng_for_step
        self.tracker = make_point_tracker(tracker, depth_scale) if source == "track" else None
        self.warnings: list[str] = []
        self._last = np.full((N_KEYPOINTS, 3), np.nan)
        self._step = 0

    def _identify(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(10, 3) positions (NaN without a valid cloud), (10,) reliable, (10, 2) pixels."""
        cloud = build_cloud(depth, None, self.intrinsics, self.depth_scale, self.camera_to_base, self.identify_cloud,
                            self.rng_for_step(self._step))
        if not cloud.valid:
            return np.full((N_KEYPOINTS, 3), np.nan), np.zeros(N_KEYPOINTS, bool), np.full((N_KEYPOINTS, 2), np.nan)
        color = None
        if self.encoder.config.use_color:
            color = np.asarray(rgb).reshape(-1, 3)[cloud.pixel_index].astype(np.float32) / 255.0
        found = identify_keypoints(self.encoder, self.reference, cloud.points, self.similarity_threshold, color)
        pixel = cloud.pixel_index[found.point_index]
        width = np.asarray(depth).shape[1]
        pixels = np.stack([pixel % width, pixel // width], axis=1).astype(np.float32)
        return found.positions.astype(np.float64), found.reliable, pixels

    def step(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(10, 3) float64 base-frame keypoints (last value held where invalid) and (10,) bool valid.

        Args:
            rgb: (H, W, 3) uint8 head colour; depth: (H, W) uint16 depth units, aligned.
        Raises:
            IdentificationError: the first step's cloud is too small to identify on.
        """
        if self.source == "reidentify" or self._step == 0:
            positions, reliable, pixels = self._identify(rgb, depth)
            valid = np.isfinite(positions).all(axis=1)
            if self._step == 0:
                if not valid.all():
                    raise IdentificationError(
                        f"first step: the identification cloud has fewer than min_points="
                        f"{self.identify_cloud.min_points} points in the workspace box "
                        f"{self.identify_cloud.workspace_min}..{self.identify_cloud.workspace_max}; "
                        "check the box against the camera_to_base transform")
                weak = np.flatnonzero(~reliable).tolist()
                if weak:
                    self.warnings.append(f"keypoints {weak} identified with similarity below "
                                         f"{self.similarity_threshold}")
                if self.tracker is not None:
                    self.tracker.init(rgb, pixels, depth, None)
        else:
            pixels, visible = self.tracker.step(rgb, depth, None)
            kp = self.keypoint_params
            positions, valid = lift_keypoints(pixels, visible, depth, self.intrinsics, self.depth_scale,
                                              self.camera_to_base, kp.depth_window_radius, kp.depth_min_valid)
        self._last = np.where(valid[:, None], positions, self._last)
        self._step += 1
        return self._last.copy(), valid
