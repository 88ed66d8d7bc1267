"""The policy's keypoints x_t step by step, as the robot sees them (demos stage and robot runtime).

``track`` (the paper): on the first step identify the 10 keypoints with the trained encoder
(argmax feature similarity to the reference observation) on the identification cloud (built
from the bundle's training cloud record, :mod:`dexknot.perception.identification_cloud`), then
follow their pixels with the online point tracker and lift them to 3-D with depth.
``reidentify`` (the "w/o TAP" ablation): identify on every step's cloud.
The guard (``demos.guard``) checks every tracked keypoint each step: the tracker's
forward-backward and appearance checks, then in 3-D the identification box, the robot's own
arms and hands (the robot model at the step's joint state), the step length and the distance
to its neighbours on the handle (against the reference; handles bend, they do not stretch); a lost or
implausible keypoint is re-identified by the encoder on the current cloud (amortised: at most
every ``reidentify_every`` steps) and the tracker restarts it there. With the robot model, two
more checks use what the robot knows of itself: between steps every keypoint is carried by the
closed hands that hold it (:mod:`dexknot.perception.hand_motion`), and a keypoint whose sight
line from the camera to where it was carried passes through the arms or hands is hidden
(:meth:`~dexknot.perception.self_filter.RobotSelfFilter.hides`): whatever the tracker follows
there is the hand, so it is not valid and not re-identified until it comes out. A keypoint that
cannot be found at a step keeps its carried value and is marked invalid (confidence 0), so the
policy always gets finite input; every keypoint carries a confidence in [0, 1] (:class:`KeypointStep`).
With ``robot`` settings the identification cloud leaves out the robot's own arms and hands
(:class:`dexknot.perception.self_filter.RobotSelfFilter` at the step's joint state): the
encoder only ever saw bags.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import numpy as np

from dexknot.config import RobotParams
from dexknot.config.perception import CloudParams, KeypointGuardParams, KeypointParams, TrackerParams
from dexknot.core.camera import Intrinsics
from dexknot.core.errors import DexKnotError
from dexknot.core.keypoints import KEYPOINTS_PER_HANDLE, N_KEYPOINTS
from dexknot.correspondence.bundle import EncoderBundle
from dexknot.perception.backends import make_point_tracker
from dexknot.perception.geometry import box_pixels, drop_small_components, lift_keypoints, pixel_mask
from dexknot.perception.hand_motion import HandMotionPrior
from dexknot.perception.identification_cloud import check_cloud_settings, identification_cloud
# Imported with this module, not at the first episode start: mujoco imports PyOpenGL (MUJOCO_GL=egl), which keeps
# the traceback of an optional import that failed; its frames reach, through f_back, whatever ran the import:
# in the runtime, the first session's episode start, so that session outlived its connection.
from dexknot.perception.self_filter import RobotSelfFilter
from dexknot.robot.model import PosedArms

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
    the robot model of the self-filter with its margin (m; ``None`` or 0: no self-filter), the
    smallest connected pixel area kept in the identification cloud (0: all), the keypoint guard
    and the self-filter's pixel stride (:class:`~dexknot.perception.self_filter.RobotSelfFilter`)."""

    source: str
    identify_cloud: CloudParams
    tracker: TrackerParams
    keypoints: KeypointParams
    similarity_threshold: float
    robot: RobotParams | None = None
    self_filter_margin_m: float = 0.0
    min_component_px: int = 0
    guard: KeypointGuardParams = field(default_factory=KeypointGuardParams)
    self_filter_stride_px: int = 1


@dataclass
class KeypointStep:
    """One step of keypoints.

    Attributes:
        positions: (10, 3) float64 metres, base frame (where invalid: the last value, carried by the closed hands).
        valid: (10,) bool, found at this step (tracked and passing the guard, or identified reliably).
        reliable: (10,) bool similarity-above-threshold flags of the first identification (on that
            step and in ``reidentify`` mode; else None).
        confidence: (10,) float32 in [0, 1]: 1 for a tracked keypoint that passed the guard, the
            feature similarity (cosine, clipped at 0) for an identified one, 0 where invalid.
        reidentified: (10,) bool, re-identified by the encoder at this step after a loss (guard).
    """

    positions: np.ndarray
    valid: np.ndarray
    reliable: np.ndarray | None
    confidence: np.ndarray
    reidentified: np.ndarray


class OnlineKeypoints:
    """Keypoints of one episode from RGB-D frames with the encoder bundle ``bundle``
    (:func:`dexknot.correspondence.bundle.load_bundle`: encoder, reference, training cloud record).

    Raises:
        IdentificationCloudError: ``settings.identify_cloud`` differs from the cloud the encoder was
            trained on (its point count, FPS or outlier settings; the box may differ).
    """

    def __init__(self, bundle: EncoderBundle, camera: Camera, settings: KeypointSettings) -> None:
        if settings.source not in ONLINE_SOURCES:
            raise ValueError(f"keypoint source must be one of {ONLINE_SOURCES}, got {settings.source!r}")
        check_cloud_settings(settings.identify_cloud, bundle.training_cloud, "demos.identify_cloud")
        self.bundle, self.camera, self.settings = bundle, camera, settings
        self.encoder, self.reference = bundle.encoder, bundle.reference
        # Neighbouring keypoints on one handle (i, i + 1) and their distance in the reference (m).
        pairs = [(i, i + 1) for i in range(N_KEYPOINTS - 1) if (i + 1) % KEYPOINTS_PER_HANDLE]
        self.neighbours = np.array(pairs, np.int64)
        ref_points = np.asarray(bundle.reference.cloud)[np.asarray(bundle.reference.keypoint_idx)]
        self.neighbour_distance = np.linalg.norm(ref_points[self.neighbours[:, 0]] - ref_points[self.neighbours[:, 1]],
                                                 axis=1)
        self.tracker = make_point_tracker(settings.tracker, camera.depth_scale) if settings.source == "track" else None
        self.self_filter = None
        if settings.robot is not None and settings.self_filter_margin_m > 0:
            self.self_filter = RobotSelfFilter(settings.robot, settings.self_filter_margin_m,
                                               settings.self_filter_stride_px)
        self.hand_motion = None
        guard = settings.guard
        if (settings.robot is not None and settings.source == "track" and guard.enabled
                and guard.hand_motion_sigma_m > 0):
            arms = self.self_filter.arms if self.self_filter is not None else PosedArms(settings.robot)
            self.hand_motion = HandMotionPrior(arms, settings.robot.grasp_close, guard.hand_motion_sigma_m)
        self.last = np.full((N_KEYPOINTS, 3), np.nan)
        self.started = False
        self.since_valid = np.zeros(N_KEYPOINTS, np.int64)  # steps since each keypoint was last valid
        self.since_reidentify = 0
        self.n_reidentifications = 0
        self.tracker_pixels = np.zeros((N_KEYPOINTS, 2), np.float32)  # the tracker's latest (10, 2) pixels
        self.hidden = np.zeros(N_KEYPOINTS, bool)  # (10,) behind the robot at this step (guard.occlusion_step_m)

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
                 state: np.ndarray | None = None, near: np.ndarray | None = None,
                 radius_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(10, 3) positions, (10,) reliable, (10, 2) pixels and (10,) similarity identified on this
        frame's cloud (NaN positions and pixels, similarity -1 without a cloud).

        ``near`` (10, 3) base-frame metres (NaN rows: anywhere) with ``radius_m`` > 0: keypoint i is
        searched among the cloud points within ``radius_m`` of ``near[i]`` (local re-identification)."""
        from dexknot.correspondence.identification import identify_keypoints

        cam, box = self.camera, self.settings.identify_cloud
        cloud = identification_cloud(self.bundle.training_cloud, depth, self.identification_mask(depth, state),
                                     cam.intrinsics, cam.depth_scale, cam.camera_to_base, rng,
                                     box.workspace_min, box.workspace_max)
        if not cloud.valid:
            return (np.full((N_KEYPOINTS, 3), np.nan), np.zeros(N_KEYPOINTS, bool), np.full((N_KEYPOINTS, 2), np.nan),
                    np.full(N_KEYPOINTS, -1.0, np.float32))
        color = None
        if self.encoder.config.use_color:
            color = rgb.reshape(-1, 3)[cloud.pixel_index].astype(np.float32) / 255.0
        candidates = None
        if near is not None and radius_m > 0:
            distance = np.linalg.norm(cloud.points[None] - np.nan_to_num(near, nan=np.inf)[:, None], axis=-1)
            candidates = distance <= radius_m
        found = identify_keypoints(self.encoder, self.reference, cloud.points, self.settings.similarity_threshold,
                                   color, candidates)
        pixel = cloud.pixel_index[found.point_index]
        width = depth.shape[1]
        pixels = np.stack([pixel % width, pixel // width], axis=1).astype(np.float32)
        return found.positions.astype(np.float64), found.reliable, pixels, found.similarity

    def plausible(self, positions: np.ndarray, valid: np.ndarray, state: np.ndarray | None,
                  check_step: bool = True) -> np.ndarray:
        """(10,) bool: the guard's 3-D checks of tracked keypoints (10, 3) base-frame metres.

        A keypoint is implausible when it is not ``valid``, lies outside the identification box
        (the handles are on the table, inside it), on the robot's own arms or hands (the robot
        model at ``state``: the tracker followed a hand that covered the handle), or moved more
        than ``guard.max_step_m`` per step since it was last valid (a jump to another surface).
        """
        box = self.settings.identify_cloud
        finite = valid & np.isfinite(positions).all(axis=1)
        safe = np.where(finite[:, None], positions, 0.0)
        low, high = np.asarray(box.workspace_min), np.asarray(box.workspace_max)
        inside = (safe >= low).all(axis=1) & (safe <= high).all(axis=1)
        ok = finite & inside
        if self.self_filter is not None and state is not None:
            ok &= ~self.self_filter.on_robot(safe, state)
        if check_step:
            known = np.isfinite(self.last).all(axis=1)
            step = np.linalg.norm(safe - np.where(known[:, None], self.last, safe), axis=1)
            ok &= ~known | (step <= self.settings.guard.max_step_m * (self.since_valid + 1))
        return ok

    def stretched(self, positions: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Handle consistency of (10, 3) keypoints, ``valid`` (10,) bool: per keypoint, how many of its
        valid neighbours on the same handle lie farther than (1 + ``guard.neighbour_stretch``) times
        their reference distance, and how many valid neighbours it has; both (10,) int."""
        a, b = self.neighbours[:, 0], self.neighbours[:, 1]
        both = valid[a] & valid[b]
        distance = np.linalg.norm(np.nan_to_num(positions[a] - positions[b]), axis=1)
        far = both & (distance > (1 + self.settings.guard.neighbour_stretch) * self.neighbour_distance)
        n_far = np.bincount(a[far], minlength=N_KEYPOINTS) + np.bincount(b[far], minlength=N_KEYPOINTS)
        n_valid = np.bincount(a[both], minlength=N_KEYPOINTS) + np.bincount(b[both], minlength=N_KEYPOINTS)
        return n_far, n_valid

    def _first_step(self, rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator,
                    state: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        positions, reliable, pixels, similarity = self.identify(rgb, depth, rng, state)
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
                self.tracker_pixels = pixels
            self.started = True
        confidence = np.where(valid, np.clip(similarity, 0.0, 1.0), 0.0).astype(np.float32)
        return positions, valid, reliable, confidence

    def _reidentify(self, rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator, state: np.ndarray | None,
                    positions: np.ndarray, valid: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """Re-identify the invalid keypoints on this frame's cloud (in place); (10,) bool of those taken.

        Only reliable identifications (similarity >= the threshold) that pass the guard's 3-D checks
        are taken, and the tracker restarts them there; the others stay lost (held, invalid)."""
        found, reliable, pixels, similarity = self.identify(rgb, depth, rng, state, self.last,
                                                            self.settings.guard.local_radius_m)
        self.n_reidentifications += 1
        self.since_reidentify = 0
        lost = ~valid
        # No step limit for a re-identification: the keypoint may have moved while it was hidden.
        take = lost & ~self.hidden & reliable & self.plausible(found, np.isfinite(found).all(axis=1), state,
                                                               check_step=False)
        # A re-identified keypoint must sit on its handle next to the keypoints found valid (tracked).
        for i in np.flatnonzero(take):
            trial = valid.copy()
            trial[i] = True
            n_far, _ = self.stretched(np.where(np.arange(N_KEYPOINTS)[:, None] == i, found, positions), trial)
            take[i] = n_far[i] == 0
        if take.any():
            positions[take], valid[take] = found[take], True
            confidence[take] = np.clip(similarity[take], 0.0, 1.0)
            index = np.flatnonzero(take)
            if hasattr(self.tracker, "reseed"):
                self.tracker.reseed(rgb, index, pixels[take], depth)
            else:
                # Back-ends without per-point restarts start again on the current pixels of all points.
                current = self.tracker_pixels.copy()
                current[index] = pixels[take]
                self.tracker.init(rgb, current, depth, None)
        return take

    def step(self, rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator,
             state: np.ndarray | None = None) -> KeypointStep:
        """Keypoints of the next frame ((H, W, 3) uint8 RGB, (H, W) depth units); ``rng`` fills small clouds;
        ``state`` (26,) rad is the frame's joint state (needed with the robot self-filter).

        ``track``: the tracked keypoints are lifted to 3-D; with ``guard.enabled`` each is checked
        (the tracker's forward-backward and appearance checks, then :meth:`plausible`), a rejected
        one is marked lost in the tracker, and lost keypoints are re-identified by the encoder on
        the current cloud at most every ``guard.reidentify_every`` steps (not held stale).

        Raises:
            KeypointPerceptionError: the first frame has no valid identification cloud.
        """
        reliable = None
        reidentified = np.zeros(N_KEYPOINTS, bool)
        if self.hand_motion is not None:
            if state is None:
                raise ValueError("OnlineKeypoints: the hand motion prior needs the joint state (26,) of the frame")
            # From here on "last" is where the hands carried each keypoint: the step check, the held value of a
            # lost keypoint and the centre of its re-identification.
            self.last = self.hand_motion.predict(self.last, state)
        guard = self.settings.guard
        self.hidden = np.zeros(N_KEYPOINTS, bool)
        if self.started and self.tracker is not None and guard.enabled and guard.occlusion_step_m > 0 \
                and self.self_filter is not None and state is not None:
            # Where the keypoint should be is behind the robot: what the tracker follows there is the hand.
            self.hidden = self.self_filter.hides(self.last, state, self.camera.camera_to_base[:3, 3],
                                                 guard.occlusion_step_m, guard.occlusion_skip_m)
        if self.settings.source == "reidentify" or not self.started:
            positions, valid, reliable, confidence = self._first_step(rgb, depth, rng, state)
        else:
            pixels, visible = self.tracker.step(rgb, depth, None)
            self.tracker_pixels = pixels
            kp, cam = self.settings.keypoints, self.camera
            positions, valid = lift_keypoints(pixels, visible, depth, cam.intrinsics, cam.depth_scale,
                                              cam.camera_to_base, kp.depth_window_radius, kp.depth_min_valid)
            if guard.enabled:
                checked = self.plausible(positions, valid, state) & ~self.hidden
                # A tracked keypoint off its handle: far from every valid neighbour (two needed to tell
                # which of a stretched pair is wrong).
                n_far, n_valid = self.stretched(positions, checked)
                checked &= ~((n_valid >= 2) & (n_far == n_valid))
                rejected = valid & ~checked
                if rejected.any() and hasattr(self.tracker, "mark_lost"):
                    self.tracker.mark_lost(np.flatnonzero(rejected))
                valid = checked
            confidence = valid.astype(np.float32)
            self.since_reidentify += 1
            if guard.enabled and not valid.all() and self.since_reidentify >= guard.reidentify_every:
                reidentified = self._reidentify(rgb, depth, rng, state, positions, valid, confidence)
        self.since_valid = np.where(valid, 0, self.since_valid + 1)
        self.last = np.where(valid[:, None], positions, self.last)
        return KeypointStep(self.last.copy(), valid, reliable, confidence, reidentified)
