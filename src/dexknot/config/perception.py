"""The knobs of the perception library (params.yaml ``track`` and ``cloud``), one definition each.

These frozen dataclasses are composed into the params.yaml schema by
:mod:`dexknot.config` (:class:`TrackParams` with ``track.segmentation``, ``track.tracker``,
``track.cloud``, ``track.keypoints``; :class:`CloudParams` also for ``cloud`` and the
``demos`` clouds) and are what the perception classes take. Defaults, ranges and help
texts are declared with :func:`dexknot.config.schema.param`; ``__post_init__`` adds the checks
that involve several fields (or that hold for code that builds the dataclass directly).

This module imports nothing heavy (no OpenCV, no open3d), so loading params stays fast.
Per-recording values (``depth_scale``, intrinsics, ``camera_to_base``) are not knobs:
they come from each recording's metadata and are passed to the constructors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dexknot.config.schema import param

FIRST_FRAME_BACKENDS = ("classical", "sam", "sam2")
PROPAGATION_BACKENDS = ("classical", "cutie")
TRACKER_BACKENDS = ("lk", "tapir", "cotracker3")
OUTLIER_METHODS = ("image", "open3d")


def _fail_on(section: str, checks: dict[str, bool], hint: str) -> None:
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise ValueError(f"{section}: invalid value for {', '.join(bad)} ({hint})")


@dataclass(frozen=True)
class LKTrackerParams:
    """Knobs of :class:`dexknot.perception.point_tracking.LucasKanadeTracker` (``track.tracker.lk``)."""

    colour: bool = param(True, help="flow and appearance patches on the RGB channels (false = grey image)")
    win_size: int = param(15, min=5, max=101, help="LK integration window side (px, odd)")
    max_level: int = param(3, min=0, max=8, help="pyramid levels above the base image (0 = no pyramid)")
    max_iterations: int = param(30, min=1, max=1000, help="LK iterations per level")
    epsilon: float = param(0.01, min=1e-6, max=1.0, help="LK convergence threshold (px)")
    fb_threshold_px: float = param(1.0, min=0.01, max=50.0,
                                   help="largest forward-backward round-trip error accepted (px)")
    patch_radius: int = param(7, min=2, max=50, help="appearance patch is (2r+1)^2 px")
    reanchor_radius: int = param(3, min=1, max=50,
                                 help="search radius for the first-frame patch around the LK estimate (px)")
    reanchor_ncc: float = param(0.8, min=-1.0, max=2.0,
                                help="NCC at which the point snaps to the first-frame match (> 1 disables)")
    visible_ncc: float = param(0.4, min=-1.0, max=1.0,
                               help="least NCC of an un-anchored point to stay visible")
    confident_ncc: float = param(0.6, min=-1.0, max=1.0,
                                 help="least NCC of an un-anchored point for its patch to become the last confident appearance")
    recovery_radius: int = param(24, min=1, max=200,
                                 help="search radius for an occluded point around its prediction (px)")
    recovery_ncc: float = param(0.7, min=-1.0, max=1.0, help="NCC at which an occluded point becomes visible")
    depth_jump_m: float = param(0.03, min=1e-4, max=1.0,
                                help="largest depth change per frame since last visible (m): larger = occluded")
    depth_window_radius: int = param(2, min=0, max=10, help="robust depth lookup window radius (px)")
    depth_min_valid: int = param(3, min=1, max=441, help="least valid depth pixels in the lookup window")
    mask_margin_px: int = param(3, min=0, max=50, help="a point this close to the mask counts as on it (px)")

    def __post_init__(self) -> None:
        _fail_on("track.tracker.lk", {
            "win_size": self.win_size >= 5 and self.win_size % 2 == 1,
            "max_level": self.max_level >= 0,
            "max_iterations": self.max_iterations >= 1,
            "epsilon": self.epsilon > 0,
            "fb_threshold_px": self.fb_threshold_px > 0,
            "patch_radius": self.patch_radius >= 2,
            "reanchor_radius": self.reanchor_radius >= 1,
            "visible_ncc": -1.0 <= self.visible_ncc <= 1.0,
            "confident_ncc": -1.0 <= self.confident_ncc <= 1.0,
            "recovery_radius": self.recovery_radius >= self.reanchor_radius,
            "recovery_ncc": -1.0 <= self.recovery_ncc <= 1.0,
            "depth_jump_m": self.depth_jump_m > 0,
            "depth_window_radius": self.depth_window_radius >= 0,
            "depth_min_valid": 1 <= self.depth_min_valid <= (2 * self.depth_window_radius + 1) ** 2,
            "mask_margin_px": self.mask_margin_px >= 0,
        }, "win_size odd >= 5, recovery_radius >= reanchor_radius, depth_min_valid <= (2r+1)^2")


@dataclass(frozen=True)
class TapirParams:
    """TAPIR / BootsTAPIR online back-end (``track.tracker.tapir``)."""

    checkpoint: str = param("", help="causal TAPIR/BootsTAPIR .pt file (empty = not available)")
    resolution: list[int] = param([256, 256], min=8, max=2048, help="model input (height, width), multiples of 8")
    visibility_threshold: float = param(0.5, min=0.0, max=1.0, help="visible when (1-occ)(1-dist) > this")
    query_chunk_size: int = param(64, min=1, max=4096, help="points per cost-volume chunk")

    def __post_init__(self) -> None:
        _fail_on("track.tracker.tapir", {
            "resolution": len(self.resolution) == 2 and all(r % 8 == 0 for r in self.resolution),
        }, "resolution is [height, width], multiples of 8")


@dataclass(frozen=True)
class CoTrackerParams:
    """CoTracker3 online back-end (``track.tracker.cotracker``)."""

    checkpoint: str = param("", help="CoTracker3 online checkpoint (empty = not available)")
    window_len: int = param(16, min=2, max=256, help="the checkpoint's window length (16 for v3)")


@dataclass(frozen=True)
class TrackerParams:
    """Point tracking of the annotated keypoints (``track.tracker``)."""

    backend: str = param("lk", choices=TRACKER_BACKENDS,
                         help="lk (classical, offline default), tapir or cotracker3 (need a checkpoint)")
    device: str = param("cpu", help="torch device of the learned back-ends")
    lk: LKTrackerParams = field(default_factory=LKTrackerParams)
    tapir: TapirParams = field(default_factory=TapirParams)
    cotracker: CoTrackerParams = field(default_factory=CoTrackerParams)


@dataclass(frozen=True)
class ClassicalSegmenterParams:
    """Knobs of :class:`dexknot.perception.segmentation.ClassicalSegmenter` (``track.segmentation.classical``)."""

    max_depth_m: float = param(2.0, min=0.1, max=20.0, help="returns farther than this are background (m)")
    plane_distance_m: float = param(0.005, min=1e-4, max=0.1, help="RANSAC inlier distance of the table plane (m)")
    plane_ransac_iterations: int = param(200, min=1, max=100000, help="RANSAC iterations of the table plane")
    plane_sample_points: int = param(5000, min=3, max=1000000, help="depth points sampled for the plane fit")
    plane_refit_every: int = param(10, min=0, max=100000, help="refit the plane every N propagated frames (0 = never)")
    min_height_m: float = param(0.01, min=0.0, max=0.5, help="a bag pixel is at least this far above the table (m)")
    colour_bins: list[int] = param([8, 16, 16], min=2, max=256, help="Lab histogram bins per channel (L, a, b)")
    colour_smoothing_bins: float = param(1.0, min=0.0, max=20.0,
                                         help="Gaussian sigma (bins) smoothing the colour histograms (0 = none)")
    colour_prior: float = param(1e-4, min=1e-12, max=1.0,
                                help="pseudo-probability per histogram bin; unseen colours score 0.5")
    grabcut_iterations: int = param(3, min=1, max=50, help="GrabCut iterations on the first frame")
    seed_radius_px: int = param(6, min=1, max=100, help="colour-seed disc radius around prompt keypoints (px)")
    colour_threshold: float = param(0.5, min=0.0, max=1.0, help="least p(bag | colour) of a bag pixel")
    morph_radius_px: int = param(0, min=0, max=50,
                                 help="opening/closing element radius (px; 0 = none: an opening erases handles thinner than 2r+1 px)")
    box_min_inside_fraction: float = param(0.6, min=1e-6, max=1.0,
                                           help="a component is kept if this share of it lies in the prompt box")
    propagate_margin_px: int = param(15, min=1, max=500,
                                     help="a propagated component must come this close to the previous mask (px)")
    min_area_px: int = param(200, min=1, max=10000000,
                             help="a smaller propagated mask means the bag is lost (px)")
    seed: int = param(0, min=0, max=2**31 - 1, help="seed of the RANSAC sampler and GrabCut")

    def __post_init__(self) -> None:
        _fail_on("track.segmentation.classical", {
            "max_depth_m": self.max_depth_m > 0,
            "plane_distance_m": self.plane_distance_m > 0,
            "plane_ransac_iterations": self.plane_ransac_iterations >= 1,
            "plane_sample_points": self.plane_sample_points >= 3,
            "plane_refit_every": self.plane_refit_every >= 0,
            "min_height_m": self.min_height_m >= 0,
            "colour_bins": len(self.colour_bins) == 3 and all(2 <= b <= 256 for b in self.colour_bins),
            "colour_smoothing_bins": self.colour_smoothing_bins >= 0,
            "colour_prior": self.colour_prior > 0,
            "grabcut_iterations": self.grabcut_iterations >= 1,
            "seed_radius_px": self.seed_radius_px >= 1,
            "colour_threshold": 0.0 <= self.colour_threshold <= 1.0,
            "morph_radius_px": self.morph_radius_px >= 0,
            "box_min_inside_fraction": 0.0 < self.box_min_inside_fraction <= 1.0,
            "propagate_margin_px": self.propagate_margin_px >= 1,
            "min_area_px": self.min_area_px >= 1,
        }, "colour_bins is three values in 2..256; see ClassicalSegmenterParams")


@dataclass(frozen=True)
class SegmentationParams:
    """Bag segmentation: first-frame and propagation back-ends (``track.segmentation``)."""

    first_frame: str = param("classical", choices=FIRST_FRAME_BACKENDS,
                             help="first-frame back-end: classical, sam or sam2 (need a checkpoint)")
    propagation: str = param("classical", choices=PROPAGATION_BACKENDS,
                             help="propagation back-end: classical or cutie (needs a checkpoint)")
    device: str = param("cpu", help="torch device of the learned back-ends")
    sam_checkpoint: str = param("", help="SAM checkpoint file (empty = not available)")
    sam_model_type: str = param("vit_b", choices=("vit_h", "vit_l", "vit_b"), help="SAM registry key of the checkpoint")
    sam2_checkpoint: str = param("", help="SAM 2 checkpoint file (empty = not available)")
    sam2_config: str = param("configs/sam2.1/sam2.1_hiera_s.yaml", help="SAM 2 model config of the checkpoint")
    cutie_checkpoint: str = param("", help="Cutie weights file (empty = not available)")
    cutie_max_internal_size: int = param(480, min=-1, max=4096,
                                         help="Cutie's internal processing size (shorter side px; -1 = native)")
    classical: ClassicalSegmenterParams = field(default_factory=ClassicalSegmenterParams)


@dataclass(frozen=True)
class CloudParams:
    """Bag point clouds of exactly ``n_points``; see ``geometry.build_cloud``.

    params.yaml ``cloud`` holds them once; ``track.cloud``, ``demos.identify_cloud`` and
    ``demos.policy_cloud`` hold only what differs (:data:`dexknot.config.CLOUD_USES`). The
    default workspace box is the simulated world's table top (z = 0.75 m, centre x = 0.6 m)
    with the bag on it, in the base frame (x forward, z up).
    """

    n_points: int = param(4096, min=1, max=1000000, help="points per cloud, n_pc (paper: 4096)")
    workspace_min: list[float] = param([0.15, -0.6, 0.755],
                                       help="base-frame box lower corner x, y, z (m); z 5 mm above the table top, "
                                            "so that a cloud without a bag mask (robot scenes) loses the table")
    workspace_max: list[float] = param([1.05, 0.6, 1.5],
                                       help="base-frame box upper corner x, y, z (m); above the tallest bag handles")
    max_points_before_filter: int = param(8192, min=1, max=10000000,
                                          help="point budget of farthest point sampling (>= n_points)")
    outlier_method: str = param("image", choices=OUTLIER_METHODS,
                                help="statistical outlier removal on the image grid (fast) or with open3d")
    outlier_neighbors: int = param(16, min=1, max=1000, help="k of the open3d method")
    outlier_window_radius: int = param(1, min=1, max=10, help="window radius of the image method (px)")
    outlier_std_ratio: float = param(2.0, min=0.01, max=100.0, help="outlier threshold (std devs)")
    fps_bucket_height: int = param(7, min=1, max=16, help="KD-tree height of farthest point sampling")
    min_points: int = param(512, min=1, max=1000000, help="least distinct points of a valid cloud")

    def __post_init__(self) -> None:
        # One class serves cloud, track.cloud, demos.identify_cloud and demos.policy_cloud: name the values.
        _fail_on(f"cloud settings (n_points={self.n_points}, min_points={self.min_points}, "
                 f"max_points_before_filter={self.max_points_before_filter}, in cloud, track.cloud or "
                 f"demos.*_cloud)", {
            "workspace_min": len(self.workspace_min) == 3,
            "workspace_max": len(self.workspace_max) == 3
            and all(hi >= lo for lo, hi in zip(self.workspace_min, self.workspace_max)),
            "max_points_before_filter": self.max_points_before_filter >= self.n_points,
            "min_points": 1 <= self.min_points <= self.n_points,
        }, "workspace corners are [x, y, z] with min <= max; max_points_before_filter >= n_points >= min_points")


@dataclass(frozen=True)
class KeypointParams:
    """3-D keypoints from tracks and depth, and their cloud labels (``track.keypoints``)."""

    depth_window_radius: int = param(2, min=0, max=10, help="robust depth lookup window radius (px)")
    depth_min_valid: int = param(3, min=1, max=441, help="least valid depth pixels in the window")
    max_attach_distance_m: float = param(0.015, min=0.0, max=1.0,
                                         help="a keypoint farther than this from every cloud point gets label -1 (m)")

    def __post_init__(self) -> None:
        _fail_on("track.keypoints", {
            "depth_min_valid": 1 <= self.depth_min_valid <= (2 * self.depth_window_radius + 1) ** 2,
        }, "depth_min_valid must be at most (2 * depth_window_radius + 1)^2")


@dataclass(frozen=True)
class KeypointGuardParams:
    """The misidentification and occlusion guard of online keypoints (``demos.guard``; demos,
    evaluation and runtime): every tracked keypoint is checked each step, a lost or implausible
    one is re-identified by the encoder (:class:`dexknot.perception.online_keypoints.OnlineKeypoints`)."""

    enabled: bool = param(True, help="check tracked keypoints every step and re-identify lost ones (along the "
                                     "demonstrations stale entries 58 -> 18 %, mean error 15.2 -> 10.0 cm; "
                                     "docs/results.md); false: the paper's identify-then-track, a lost keypoint "
                                     "holds its last value")
    max_step_m: float = param(0.02, min=0.0, max=1.0,
                              help="a tracked keypoint farther than this per step since it was last valid from "
                                   "where the closed hands carried it is implausible (m; 2 instead of 5 cm, with "
                                   "local_radius_m 5 instead of 10 cm and hand_motion_sigma_m 8 instead of 6 cm: "
                                   "9.2 -> 8.7 cm mean error along the demonstrations, docs/results.md)")
    neighbour_stretch: float = param(0.5, min=0.0, max=100.0,
                                     help="a keypoint farther from a valid neighbour on its handle than (1 + this) "
                                          "times their distance in the reference is implausible (handles bend but "
                                          "do not stretch); tracked: when it fails every valid neighbour (>= 2), "
                                          "re-identified: when it fails any")
    local_radius_m: float = param(0.05, min=0.0, max=10.0,
                                  help="a lost keypoint is re-identified among the cloud points this close to where "
                                       "the hands carried it since it was last valid (m; none there: the whole "
                                       "cloud); 0 = the whole cloud")
    reidentify_every: int = param(3, min=1, max=10000,
                                  help="least steps between two re-identifications while a keypoint is lost "
                                       "(amortises the encoder's cost over the control steps)")
    occlusion_step_m: float = param(0.01, min=0.0, max=1.0,
                                    help="a keypoint whose sight line from the camera passes through the robot "
                                         "model (sampled every this many m) is hidden: not valid, carried by the "
                                         "hands, not re-identified, and the tracker drops what it followed there "
                                         "(needs the robot self-filter); 0 = off")
    occlusion_skip_m: float = param(0.02, min=0.0, max=1.0,
                                    help="the last stretch of the sight line before the keypoint that is not tested "
                                         "(m): a hand holding a handle touches it without hiding it")
    hand_motion_sigma_m: float = param(0.08, min=0.0, max=10.0,
                                       help="reach of a closed hand's motion along the handle it holds (m): between "
                                            "steps each keypoint moves with the closed pinches by a Gaussian weight "
                                            "of its distance to them, so a lost keypoint is carried, not held, and "
                                            "the step check starts from there (needs the robot model; "
                                            "dexknot.perception.hand_motion); 0 = off, hold the last value")


def _track_cloud() -> CloudParams:
    # The videos' bag mask already cuts the table away, so the box reaches 1 cm below the table
    # top (0.75 m) and keeps the bag's lowest points; robot scenes have no mask (``cloud``).
    shared = CloudParams()
    return CloudParams(workspace_min=[*shared.workspace_min[:2], 0.74])


@dataclass(frozen=True)
class TrackParams:
    """Segmentation, keypoint tracking, clouds and 3-D keypoints of every video (``track`` stage).

    Reads the ingested store at ``ingest.out_dir``.
    """

    segmentation: SegmentationParams = field(default_factory=SegmentationParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    cloud: CloudParams = field(default_factory=_track_cloud)
    keypoints: KeypointParams = field(default_factory=KeypointParams)
    min_valid_keypoints: int = param(6, min=0, max=10,
                                     help="a frame is valid with a valid cloud and at least this many labelled keypoints")
    cloud_colour: bool = param(False, help="also store the RGB colour of every cloud point (cloud_rgb)")
    max_unusable_video_share: float = param(0.2, min=0.0, max=1.0,
                                            help="the stage fails when more than this share of videos is unusable")
    workers: int = param(0, min=0, help="parallel processes; 0 = all cores")
    compression_level: int = param(3, min=1, max=22, help="zstd level of the track store")
    out_dir: str = param("data/tracks", help="track store: videos/<id>.zarr and index.json")
    report: str = param("reports/track.json", help="per-video report (frame counts, warnings)")
    metrics: str = param("reports/metrics/tracking.json", help="DVC metrics: stage stats and tracking quality")
    figures_dir: str = param("reports/figures", help="tracking_error.png (2-D error over time per deformation)")

