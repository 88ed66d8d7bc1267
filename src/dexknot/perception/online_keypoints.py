"""The policy's keypoints x_t step by step, as the robot sees them (demos stage and robot runtime).

``track`` (the paper): on the first step identify the 10 keypoints with the trained encoder
(argmax feature similarity to the reference observation) on the identification cloud, then
follow their pixels with the online point tracker and lift them to 3-D with depth.
``reidentify`` (the "w/o TAP" ablation): identify on every step's cloud.
A keypoint that cannot be found at a step (occluded, no depth) keeps its last value and is
marked invalid, so the policy always gets finite input.
With ``robot`` settings the identification cloud leaves out the robot's own arms and hands
(:class:`dexknot.perception.self_filter.RobotSelfFilter` at the step's joint state): the
encoder only ever saw bags.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dexknot.config import RobotParams
from dexknot.config.perception import CloudParams, KeypointParams, TrackerParams
from dexknot.core.camera import Intrinsics
from dexknot.core.errors import DexKnotError
from dexknot.core.keypoints import N_KEYPOINTS
from dexknot.perception.backends import make_point_tracker
from dexknot.perception.geometry import box_pixels, build_cloud, drop_small_components, lift_keypoints, pixel_mask

ONLINE_SOURCES = ("track", "reidentify")


class KeypointPerceptionError(DexKnotError, RuntimeError):
    """The first step's identification cloud is too small to identify the keypoints."""


@dataclass(frozen=True)
class Camera:
    """Head camera of one episode: pinhole intrinsics (px), depth units (m per unit), (4, 4) camera-to-base."""

    intrinsics: Intrinsics
    depth_scale: float
    camera_to_base: np.ndarray


@dataclass(frozen=True)
class KeypointSettings:
    """How keypoints are found: source, identification cloud, tracker, lifting, similarity threshold,
    the robot model of the self-filter with its margin (m; ``None`` or 0: no self-filter), and the
    smallest connected pixel area kept in the identification cloud (0: all)."""

    source: str
    identify_cloud: CloudParams
    tracker: TrackerParams
    keypoints: KeypointParams
    similarity_threshold: float
    robot: RobotParams | None = None
    self_filter_margin_m: float = 0.0
    min_component_px: int = 0


@dataclass
class KeypointStep:
    """One step: (10, 3) float64 metres base frame (last value held where invalid), (10,) bool valid,
    and on identification steps the (10,) bool reliable flags (similarity above the threshold)."""

    positions: np.ndarray
    valid: np.ndarray
    reliable: np.ndarray | None


class OnlineKeypoints:
    """Keypoints of one episode from RGB-D frames; ``encoder``/``reference`` as in
    :func:`dexknot.correspondence.identification.identify_keypoints`."""

    def __init__(self, encoder: Any, reference: Any, camera: Camera, settings: KeypointSettings) -> None:
        if settings.source not in ONLINE_SOURCES:
            raise ValueError(f"keypoint source must be one of {ONLINE_SOURCES}, got {settings.source!r}")
        self.encoder, self.reference, self.camera, self.settings = encoder, reference, camera, settings
        self.tracker = make_point_tracker(settings.tracker, camera.depth_scale) if settings.source == "track" else None
        self.self_filter = None
        if settings.robot is not None and settings.self_filter_margin_m > 0:
            from dexknot.perception.self_filter import RobotSelfFilter

            self.self_filter = RobotSelfFilter(settings.robot, settings.self_filter_margin_m)
        self.last = np.full((N_KEYPOINTS, 3), np.nan)
        self.started = False

    def identification_mask(self, depth: np.ndarray, state: np.ndarray | None) -> np.ndarray | None:
        """(H, W) uint8 mask of the workspace-box pixels off the robot, in components of at least
        ``min_component_px``; None when neither filter is on (the box alone crops the cloud)."""
        settings, cam = self.settings, self.camera
        if self.self_filter is None and settings.min_component_px <= 1:
            return None
        box = settings.identify_cloud
        box_min, box_max = np.asarray(box.workspace_min), np.asarray(box.workspace_max)
        if self.self_filter is not None:
            if state is None:
                raise ValueError("OnlineKeypoints: the robot self-filter needs the joint state (26,) of the frame")
            mask = self.self_filter.background_mask(depth, cam.intrinsics, cam.depth_scale, cam.camera_to_base,
                                                    state, box_min, box_max)
        else:
            _, pixel_index = box_pixels(depth, cam.intrinsics, cam.depth_scale, cam.camera_to_base, box_min, box_max)
            mask = pixel_mask(pixel_index, depth.shape)
        return drop_small_components(mask, settings.min_component_px)

    def identify(self, rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator,
                 state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(10, 3) positions, (10,) reliable, (10, 2) pixels identified on this frame's cloud (NaN without a cloud)."""
        from dexknot.correspondence.identification import identify_keypoints

        cam = self.camera
        cloud = build_cloud(depth, self.identification_mask(depth, state), cam.intrinsics, cam.depth_scale,
                            cam.camera_to_base, self.settings.identify_cloud, rng)
        if not cloud.valid:
            return np.full((N_KEYPOINTS, 3), np.nan), np.zeros(N_KEYPOINTS, bool), np.full((N_KEYPOINTS, 2), np.nan)
        color = None
        if self.encoder.config.use_color:
            color = rgb.reshape(-1, 3)[cloud.pixel_index].astype(np.float32) / 255.0
        found = identify_keypoints(self.encoder, self.reference, cloud.points, self.settings.similarity_threshold,
                                   color)
        pixel = cloud.pixel_index[found.point_index]
        width = depth.shape[1]
        pixels = np.stack([pixel % width, pixel // width], axis=1).astype(np.float32)
        return found.positions.astype(np.float64), found.reliable, pixels

    def step(self, rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator,
             state: np.ndarray | None = None) -> KeypointStep:
        """Keypoints of the next frame ((H, W, 3) uint8 RGB, (H, W) depth units); ``rng`` fills small clouds;
        ``state`` (26,) rad is the frame's joint state (needed with the robot self-filter).

        Raises:
            KeypointPerceptionError: the first frame has no valid identification cloud.
        """
        reliable = None
        if self.settings.source == "reidentify" or not self.started:
            positions, reliable, pixels = self.identify(rgb, depth, rng, state)
            valid = np.isfinite(positions).all(axis=1)
            if not self.started:
                if not valid.all():
                    cloud = self.settings.identify_cloud
                    raise KeypointPerceptionError(
                        f"first frame: the identification cloud has fewer than min_points={cloud.min_points} "
                        f"points inside the workspace box {cloud.workspace_min}..{cloud.workspace_max} (base frame)"
                        f"{' off the robot' if self.self_filter is not None else ''}; "
                        "check the camera_to_base transform and the box")
                if self.tracker is not None:
                    self.tracker.init(rgb, pixels, depth, None)
                self.started = True
        else:
            pixels, visible = self.tracker.step(rgb, depth, None)
            kp, cam = self.settings.keypoints, self.camera
            positions, valid = lift_keypoints(pixels, visible, depth, cam.intrinsics, cam.depth_scale,
                                              cam.camera_to_base, kp.depth_window_radius, kp.depth_min_valid)
        self.last = np.where(valid[:, None], positions, self.last)
        return KeypointStep(self.last.copy(), valid, reliable)
