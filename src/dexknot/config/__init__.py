"""Typed schema of ``params.yaml``, the single source of truth for every knob.

The file is merged onto OmegaConf structured configs built from the frozen
dataclasses below, so an unknown key or a wrong type is refused by OmegaConf.
Ranges and choices live in each field's ``metadata`` (``min``, ``max``,
``choices``) and are checked by :func:`validate`. Every failure is raised as
:class:`ParamsError` naming the file, the dotted key, the value and what is
allowed. The ``cloud`` block is written once: each of :data:`CLOUD_USES` takes
from it every key it does not set itself.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dexknot.config.encoder import EncoderParams
from dexknot.config.deploy import DeployParams
from dexknot.config.perception import CloudParams, KeypointParams, SegmentationParams, TrackerParams
from dexknot.config.policy import KEYPOINT_SOURCES, METHODS, DemosParams, PolicyParams
from dexknot.config.schema import ParamsError, param, validate
from dexknot.core.labels import DEFORMATION_LABELS

__all__ = ["CLOUD_USES", "DEFORMATION_LABELS", "Params", "ParamsError", "load_params", "param", "to_container",
           "to_yaml", "validate"]

# The clouds built from params.yaml ``cloud``: each use holds only the keys that differ from it.
CLOUD_USES = ("track.cloud", "demos.identify_cloud", "demos.policy_cloud")



_spec = param


@dataclass(frozen=True)
class SynthFamilyParams:
    """Ranges of one deformation family (see ``dexknot.sim.deformation``); ``[lo, hi]`` pairs, degrees."""

    section: str = _spec("rope", choices=("rope", "ribbon"), help="rope (circle section) or ribbon (box section)")
    tilt_deg: list[float] = _spec([0.0, 0.0], min=-90.0, max=90.0,
                                  help="arch rotation about the pin axis: 0 upright, 90 lying towards the camera")
    lean_deg: list[float] = _spec([0.0, 0.0], min=-70.0, max=70.0,
                                  help="sideways shear of the arch; + = inward (or towards +y side draw if lean_same_side)")
    twist_deg: list[float] = _spec([0.0, 0.0], min=-180.0, max=180.0,
                                   help="tilt change from the outer to the inner pin (non-planar, twisted handle)")
    bulge_rad: list[float] = _spec([0.2, 0.5], min=0.0, max=1.2, help="loop wider than the rim gap (0 = half ellipse)")
    pair_jitter_deg: float = _spec(5.0, min=0.0, max=45.0, help="independent jitter of each handle's angles")
    lean_same_side: bool = _spec(False, help="both handles lean to the same (random) side, as in IF")


@dataclass(frozen=True)
class SynthDeformationParams:
    """The five deformation families."""

    VC: SynthFamilyParams = field(default_factory=lambda: SynthFamilyParams(
        section="rope", tilt_deg=[-10.0, 10.0], lean_deg=[-8.0, 8.0], twist_deg=[-10.0, 10.0]))
    HC: SynthFamilyParams = field(default_factory=lambda: SynthFamilyParams(
        section="rope", tilt_deg=[65.0, 80.0], lean_deg=[-8.0, 8.0], twist_deg=[-10.0, 10.0]))
    DC: SynthFamilyParams = field(default_factory=lambda: SynthFamilyParams(
        section="rope", tilt_deg=[35.0, 50.0], lean_deg=[-8.0, 8.0], twist_deg=[-10.0, 10.0]))
    TF: SynthFamilyParams = field(default_factory=lambda: SynthFamilyParams(
        section="ribbon", tilt_deg=[-60.0, -40.0], lean_deg=[5.0, 15.0], twist_deg=[50.0, 90.0]))
    IF: SynthFamilyParams = field(default_factory=lambda: SynthFamilyParams(
        section="ribbon", tilt_deg=[-55.0, -35.0], lean_deg=[30.0, 50.0], twist_deg=[-10.0, 10.0],
        lean_same_side=True))


@dataclass(frozen=True)
class SynthPhysicsParams:
    """MuJoCo settings of the bag world."""

    timestep: float = _spec(0.002, min=1e-4, max=0.01, help="physics step (s); 1-D flex needs the discrete integrator")
    n_segments: int = _spec(24, min=6, max=96, help="segments per handle (multiples of 6 put keypoints on vertices)")
    contact_margin: float = _spec(0.005, min=0.0, max=0.05, help="flex contact margin (m); 0 lets ropes pass through")
    rim_clearance: float = _spec(0.006, min=0.0, max=0.05, help="height of the handle pins above the rim (m)")
    settle_time: float = _spec(1.6, min=0.0, max=5.0,
                               help="simulated time before the first frame (s); VC arches standing up still fall for "
                                    "about 1.2 s after 0.4 s")
    poisson: float = _spec(0.3, min=0.0, max=0.49, help="Poisson ratio of the handle rods")
    bag_joint: str = _spec("fixed", choices=("fixed", "free"),
                           help="bag body fixed on the table (fast) or free with mass (about 4x slower)")
    abort_stretch: float = _spec(0.25, min=0.01, max=2.0, help="a handle stretched past this fraction ends a robot episode as unstable")
    max_velocity: float = _spec(50.0, min=0.01, help="any dof faster than this (m/s) marks the video unstable (contact chatter reaches ~8)")
    edge_timeconst: float = _spec(0.004, min=0.002, max=1.0,
                                  help="solref time constant of the edge-length equality (s); >= 2 timesteps")
    taut_slack: float = _spec(0.03, min=0.0, max=0.5,
                              help="hand targets stay this fraction short of pulling the grasped handle taut")
    grasp_timeconst: float = _spec(0.01, min=0.002, max=1.0, help="solref time constant of the hand grasp (s)")
    friction: float = _spec(0.8, min=0.0, max=5.0, help="sliding friction of handles and body")


@dataclass(frozen=True)
class SynthStartParams:
    """What makes a start state untied and physical (``dexknot.sim.knot_tug.untied_violation``).

    Checked on every settled start (manual videos, demonstrations, evaluation trials, the
    runtime's simulated client); a start that fails is redrawn from the same generator.
    """

    max_penetration: float = _spec(0.002, min=0.0, max=0.05,
                                   help="deepest allowed contact penetration between the two handles (m)")
    max_speed: float = _spec(0.1, min=0.0, max=50.0,
                             help="fastest allowed handle vertex after settling (m/s): a start still falling or "
                                  "springing apart is not at rest")
    max_resamples: int = _spec(50, min=0, max=10000,
                               help="redraws of a start that is not untied before the generator gives up")


@dataclass(frozen=True)
class SynthWorldParams:
    """Table, bag placement and head camera; world frame = robot base (x forward, z up)."""

    table_height: float = _spec(0.75, min=0.0, max=2.0, help="table top height (m)")
    table_center: list[float] = _spec([0.6, 0.0], help="table centre x, y (m)")
    table_half_size: list[float] = _spec([0.4, 0.6], min=0.05, help="table half extents x, y (m)")
    table_rgb: list[float] = _spec([0.55, 0.45, 0.35], min=0.0, max=1.0, help="table colour")
    bag_position: list[float] = _spec([0.6, 0.0], help="bag centre x, y on the table (m)")
    bag_position_jitter: float = _spec(0.03, min=0.0, max=0.3, help="uniform jitter of the bag position (m)")
    bag_yaw_jitter_deg: float = _spec(10.0, min=0.0, max=45.0, help="uniform jitter of the bag yaw (deg)")
    camera_position: list[float] = _spec([0.10, 0.0, 1.50], help="head camera position (m)")
    camera_lookat: list[float] = _spec([0.62, 0.0, 0.90], help="point the head camera looks at (m)")
    fx: float = _spec(615.0, min=10.0, help="focal length x (px), D435 colour at 640x480")
    fy: float = _spec(615.0, min=10.0, help="focal length y (px)")
    znear: float = _spec(0.05, min=0.001, max=1.0, help="near clip (m)")
    zfar: float = _spec(4.0, min=0.5, max=50.0, help="far clip (m); background beyond gives depth 0")
    visibility_tolerance: float = _spec(0.012, min=0.0, max=0.1,
                                        help="a keypoint is visible if rendered depth is within this of its depth (m)")


@dataclass(frozen=True)
class SynthDepthNoiseParams:
    """D435-like depth imperfections (stereo disparity model), applied to the written depth only."""

    enabled: bool = _spec(True, help="apply the imperfections (ground truth keeps clean depth)")
    baseline: float = _spec(0.05, min=0.001, max=1.0, help="stereo baseline (m), D435 = 50 mm")
    disparity_noise_px: float = _spec(0.08, min=0.0, max=2.0, help="std of disparity noise (px): depth noise grows as z^2")
    subpixel_step_px: float = _spec(0.125, min=0.0, max=1.0, help="disparity quantisation step (px); 0 = none")
    edge_threshold: float = _spec(0.03, min=0.001, max=1.0, help="depth jump (m) between neighbours marking an edge")
    edge_dropout: float = _spec(0.6, min=0.0, max=1.0, help="probability that an edge pixel has no return")
    edge_width_px: int = _spec(2, min=0, max=10, help="dilation of the edge band (px)")
    missing_rate: float = _spec(0.003, min=0.0, max=0.5, help="fraction of random isolated holes")
    min_range: float = _spec(0.28, min=0.0, max=2.0, help="closer than this gives no return (m)")
    max_range: float = _spec(6.0, min=0.5, max=50.0, help="farther than this gives no return (m)")


@dataclass(frozen=True)
class SynthHandParams:
    """The person's hands that drag the handles in a manual-deformation video."""

    render: bool = _spec(True, help="render the hands (they occlude, label 4 in the masks)")
    amplitude: float = _spec(0.035, min=0.0, max=0.2, help="amplitude of each hand's wandering motion (m)")
    min_frequency: float = _spec(0.15, min=0.01, max=5.0, help="lowest frequency of the motion (Hz)")
    max_frequency: float = _spec(0.6, min=0.01, max=5.0, help="highest frequency of the motion (Hz)")
    n_components: int = _spec(3, min=1, max=10, help="sinusoids per axis")
    ramp_time: float = _spec(0.5, min=0.0, max=10.0, help="motion fades in over this time (s)")
    grasp_fraction: list[float] = _spec([0.35, 0.65], min=0.0, max=1.0,
                                        help="grasped vertex drawn in this arc-length range of each handle")
    skin_rgb: list[float] = _spec([0.85, 0.66, 0.55], min=0.0, max=1.0, help="hand colour")


@dataclass(frozen=True)
class ExpertScriptParams:
    """The scripted knotting expert (``dexknot.sim.expert``); offsets in the bag frame (m), times as episode fractions."""

    right_grasp_fraction: float = _spec(0.7, min=0.05, max=0.95,
                                        help="right-handle vertex (arc fraction from its outer pin) the right hand threads")
    present_height: float = _spec(0.7, min=0.1, max=0.95,
                                  help="left apex lifted to this fraction of its slack height above the rim")
    eye_position: float = _spec(0.8, min=0.0, max=1.0,
                                help="threading point: this fraction of the way from the left inner pin to the "
                                     "centroid of the left handle's vertices")
    eye_depth: float = _spec(0.05, min=0.01, max=0.2,
                             help="the bight starts/ends this far in front of/behind the eye, along its normal (m)")
    approach: list[float] = _spec([-0.04, 0.0, 0.04], help="pre-grasp offset from a grasp target (m, bag frame)")
    hook_fraction: float = _spec(0.92, min=0.5, max=1.0,
                                 help="hook: the point of the left handle's inner part the right hand holds the bight "
                                      "behind (arc fraction from its outer pin; nearer the pin, the eye cannot slip "
                                      "off the bight when the left hand lets the apex go)")
    hook_offset: float = _spec(0.012, min=0.0, max=0.1, help="hook: pinch this far behind the hook point, along the eye normal (m)")
    hook_min_height: float = _spec(0.03, min=0.0, max=0.3,
                                   help="hook: the pinch stays at least this far above the left inner pin (m), so the "
                                        "held bight is not dragged under the pin (a passage a real bag does not allow)")
    left_grasp_fraction: float = _spec(0.2, min=0.05, max=0.5,
                                       help="right-handle vertex (arc fraction from its outer pin) the left hand pinches")
    pull_stretch_limit: float = _spec(0.1, min=0.0, max=1.0,
                                      help="the tightening pull pauses while a handle is stretched past this fraction")
    pull_left: list[float] = _spec([-0.02, -0.1, 0.0], help="tightening move of the left hand (m, bag frame; level: "
                                                            "lifting the right outer part undid threadings)")
    pull_right: list[float] = _spec([0.01, 0.0, -0.01], help="tightening move of the right hand (m, bag frame)")
    randomisation: float = _spec(0.006, min=0.0, max=0.05,
                                 help="uniform jitter of every waypoint (m), so demonstrations vary like human ones")
    timing_jitter: float = _spec(0.02, min=0.0, max=0.1, help="uniform jitter of every phase boundary (episode fraction)")
    t_grasp: float = _spec(0.2, min=0.05, max=0.9, help="both first grasps closed")
    t_present: float = _spec(0.32, min=0.05, max=0.9, help="left eye presented, bight in front of it")
    t_thread: float = _spec(0.48, min=0.05, max=0.9, help="bight pushed through the eye (slow: contact)")
    t_hook: float = _spec(0.6, min=0.05, max=0.95, help="right hand hooks the left inner part; left hand released")
    t_regrasp: float = _spec(0.76, min=0.05, max=0.95, help="left hand holds the right outer part")
    t_pull: float = _spec(0.95, min=0.05, max=1.0, help="tightening pull done")
    close_fraction: float = _spec(0.03, min=0.0, max=0.2, help="duration of a hand closing or opening (episode fraction)")


@dataclass(frozen=True)
class ExpertParams:
    """Scripted demonstrations (stage ``expert``) in the world of ``synth``; written to ``out_dir``."""

    enabled: bool = _spec(True, help="run the expert; false when a lab brings its own demonstrations "
                                        "(demos.demos_dir): the stage then writes an empty folder")
    bag_set: str = _spec("demonstration", choices=("correspondence", "demonstration", "evaluation"),
                         help="catalog set of the demonstration bags")
    bags: list[str] = _spec([], help="bag ids; empty = every bag of bag_set")
    deformations: list[str] = _spec(["VC", "HC"], choices=DEFORMATION_LABELS, help="start states of kept episodes")
    episodes_per_bag_deformation: int = _spec(9, min=1, help="episodes kept per (bag, deformation)")
    keep: str = _spec("stable", choices=("knot", "completed", "stable"),
                      help="which expert episodes are kept: knot = the knot held under the tug (the paper's "
                           "protocol); completed = the plan ran to the end with stable physics and S1-S3 "
                           "reached; stable = ran to the end with stable physics (the scripted expert does "
                           "not yet tie a knot that holds: docs/knot_check.md)")
    max_attempts_per_bag_deformation: int = _spec(27, min=1, help="expert attempts per (bag, deformation) at most")
    probe_deformations: list[str] = _spec(["DC", "TF", "IF"], choices=DEFORMATION_LABELS,
                                          help="extra states where the expert's success is only measured")
    probe_episodes: int = _spec(2, min=0, help="measured attempts per (bag, probe deformation)")
    steps: int = _spec(160, min=10, help="control steps per episode")
    render: bool = _spec(True, help="render head RGB-D every step (off only for success measurements)")
    workers: int = _spec(0, min=0, help="parallel processes; 0 = all cores")
    out_dir: str = _spec("data/raw/demos", help="where the kept episodes are written (replaced each run)")
    summary: str = _spec("data/raw/demos_summary.json", help="every attempt of every cell, with its verdict")
    metrics: str = _spec("reports/metrics/expert.json", help="expert success table (DVC metrics)")
    figure: str = _spec("reports/figures/expert_episode.gif", help="GIF of one expert episode")
    script: ExpertScriptParams = field(default_factory=ExpertScriptParams)


@dataclass(frozen=True)
class SynthParams:
    """The simulated bag world that writes the default recordings (``synth`` stage)."""

    enabled: bool = _spec(True, help="write the videos; false when a lab brings its own recordings "
                                        "(ingest.recordings_dir): the stage then writes an empty folder")
    catalog: str = _spec("configs/bags.yaml", help="bag catalog YAML (path relative to the repo root)")
    bag_set: str = _spec("correspondence", choices=("correspondence", "demonstration", "evaluation"),
                         help="catalog set the recorded bags come from")
    bags: list[str] = _spec([], help="bag ids to record; empty = every bag of bag_set")
    deformations: list[str] = _spec(list(DEFORMATION_LABELS), choices=DEFORMATION_LABELS,
                                    help="deformation states to record")
    videos_per_bag_deformation: int = _spec(1, min=1, help="videos per (bag, deformation)")
    frames_per_video: int = _spec(20, min=2, help="frames per manual-deformation video")
    fps: float = _spec(10.0, min=0.1, max=90.0,
                       help="frame rate of the manual-deformation videos (Hz), a person's pace; robot episodes "
                            "run at robot.control_rate")
    width: int = _spec(640, min=64, max=4096, help="image width (px)")
    height: int = _spec(480, min=48, max=4096, help="image height (px)")
    markers: bool = _spec(True, help="draw visible markers at the 10 keypoints (correspondence videos)")
    marker_radius_scale: float = _spec(1.6, min=1.0, max=5.0, help="marker radius / handle half-thickness")
    handle_bands: int = _spec(12, min=0, max=96, help="printed colour bands along each handle (texture to track)")
    annotation_noise_px: float = _spec(0.0, min=0.0, max=50.0,
                                       help="std of Gaussian noise on first-frame annotations (px)")
    max_handle_stretch: float = _spec(0.05, min=0.0, max=1.0,
                                      help="relative handle-length change that marks a video unstable")
    max_retries: int = _spec(20, min=0, help="regenerations with a new sub-seed before an unstable (or not untied) "
                                             "video fails; TF starts are refused about 2 in 3 draws")
    workers: int = _spec(0, min=0, help="parallel processes; 0 = all cores")
    out_dir: str = _spec("data/raw", help="where recordings/ and synth_summary.json are written")
    figures_dir: str = _spec("reports/figures", help="contact sheet and preview GIF")
    metrics: str = _spec("reports/metrics/synth.json", help="DVC metrics file of the stage")
    physics: SynthPhysicsParams = field(default_factory=SynthPhysicsParams)
    start: SynthStartParams = field(default_factory=SynthStartParams)
    world: SynthWorldParams = field(default_factory=SynthWorldParams)
    depth_noise: SynthDepthNoiseParams = field(default_factory=SynthDepthNoiseParams)
    hand: SynthHandParams = field(default_factory=SynthHandParams)
    deformation: SynthDeformationParams = field(default_factory=SynthDeformationParams)


@dataclass(frozen=True)
class RobotParams:
    """The simulated dual-arm robot: two RM75-6F arms with 6-actuator hand stand-ins (``dexknot.robot.model``)."""

    mount_position: list[float] = _spec([0.05, 0.2, 1.0],
                                        help="left arm base position (m, world); the right arm mirrors y")
    mount_rpy_deg: list[float] = _spec([0.0, 90.0, 0.0],
                                       help="left arm base roll, pitch, yaw (deg, extrinsic xyz); right mirrors")
    home_posture: list[float] = _spec([0.989, -2.255, 1.895, 1.866, 2.719, -1.857, 1.083],
                                      help="right arm j1..j7 at rest (rad), pinch above the bag; the left arm mirrors it")
    arm_kp: float = _spec(600.0, min=1.0, help="arm position-actuator stiffness (N m / rad)")
    arm_damping: float = _spec(40.0, min=0.0, help="arm joint damping (N m s / rad)")
    arm_armature: float = _spec(0.1, min=0.0, help="arm joint armature (kg m^2), stabilises stiff servos")
    hand_kp: float = _spec(2.0, min=0.01, help="finger position-actuator stiffness (N m / rad)")
    hand_damping: float = _spec(0.05, min=0.0, help="finger joint damping (N m s / rad)")
    hand_armature: float = _spec(0.002, min=0.0, help="finger joint armature (kg m^2)")
    finger_contact_timeconst: float = _spec(0.02, min=0.002, max=1.0,
                                            help="solref time constant of finger contacts (s); softer pushes ropes gently")
    distal_coupling: float = _spec(0.8, min=0.0, max=2.0, help="distal joint angle = this x proximal (coupling)")
    control_rate: float = _spec(10.0, min=1.0, max=100.0,
                                help="control and head-camera rate (Hz): simulated episodes, evaluation, the runtime")
    link_radius: float = _spec(0.035, min=0.005, max=0.2, help="arm link capsule radius (m), visual only")
    grasp_radius: float = _spec(0.03, min=0.001, max=0.2,
                                help="a closing pinch grasps the nearest handle vertex within this of the pinch point (m)")
    grasp_close: float = _spec(0.6, min=0.0, max=1.0,
                               help="pinch closure (fraction of the index/thumb-flex range) that activates a grasp")
    grasp_open: float = _spec(0.3, min=0.0, max=1.0, help="pinch closure below which a grasp is released")
    grasp_timeconst: float = _spec(0.005, min=0.002, max=1.0, help="solref time constant of the grasp weld (s)")
    grasp_torquescale: float = _spec(0.0, min=0.0, max=1.0,
                                     help="weld torque scale; 0 = position only (handle vertices cannot rotate)")
    ik_damping: float = _spec(0.02, min=1e-6, max=10.0, help="damped-least-squares damping of the IK (m)")
    ik_max_iterations: int = _spec(60, min=1, max=10000, help="IK iterations per solve")
    ik_tolerance: float = _spec(0.0005, min=1e-7, max=0.1, help="IK stops when the position error is below this (m)")
    ik_rotation_tolerance: float = _spec(0.01, min=1e-6, max=1.0,
                                         help="IK stops when also the orientation error is below this (rad)")
    ik_rotation_weight: float = _spec(0.05, min=0.0, max=10.0,
                                      help="weight of the orientation error (m per rad) against position")
    ik_posture_gain: float = _spec(0.1, min=0.0, max=1.0,
                                   help="null-space pull of the IK towards the home posture per iteration")
    ik_max_step: float = _spec(0.3, min=0.001, max=3.0, help="largest joint change per IK iteration (rad)")
    ik_restart_error: float = _spec(0.01, min=0.0, max=1.0,
                                    help="an IK ending this far off (m) is solved again for the position alone (the "
                                         "closer solve is kept): the orientation term can jam joints at their limits")
    rgb: list[float] = _spec([0.7, 0.72, 0.75], min=0.0, max=1.0, help="arm colour")
    hand_rgb: list[float] = _spec([0.25, 0.25, 0.28], min=0.0, max=1.0, help="hand colour")


@dataclass(frozen=True)
class KnotParams:
    """Success of a knot (``dexknot.sim.knot_check``, ``dexknot.sim.knot_tug``), shared by the expert, the
    evaluation, the runtime's simulated client and the validation suite.

    Success = the knot holds: on a copy of the state, both hands are released and taken out of
    contact, each handle's ``tug_fraction`` vertex is pulled away from the other handle by
    ``tug_force`` for ``tug_seconds``; the handles are interlocked if they are then still within
    ``tug_contact_distance`` of each other away from their pins. The staged S1-S3 are diagnostics.
    """

    hold_steps: int = _spec(3, min=1, max=100, help="control steps a diagnostic stage (S1-S3) must hold to count")
    link_threshold: float = _spec(0.5, min=0.0, max=1.0,
                                  help="|Lk| of the rim-closed handle loops above this is a linked (not untied) "
                                       "state; a change by more than this in an episode is a rope passing through")
    rim_closure_depth: float = _spec(0.05, min=0.0, max=1.0, help="handle loops close this far below the pins (m)")
    inner_fraction: float = _spec(0.5, min=0.0, max=1.0,
                                  help="vertices at this rest fraction from the outer pin or more are the inner part")
    hook_tolerance: float = _spec(0.03, min=0.0, max=0.2,
                                  help="S2: the left inner part within this of the right pinch that holds a rope "
                                       "(m); = robot.grasp_radius, the reach of a pinch")
    separation: float = _spec(0.15, min=0.0, max=2.0,
                              help="the hands at least this far apart (m) claim a tightened knot: the tug is tried")
    max_stretch: float = _spec(0.15, min=0.0, max=1.0,
                               help="no handle stretched by more than this fraction, in the episode's claim and "
                                    "after the tug (a torn handle holds nothing)")
    crossing_substeps: int = _spec(8, min=1, max=1000,
                                   help="S1: sub-moves per control step when counting eye crossings "
                                        "(resolution of the solid-angle jump test)")
    tug_force: float = _spec(0.5, min=0.0, max=20.0,
                             help="tug: force on each handle (N); measured: 0.2 N left 2 of 6 linked TF starts "
                                  "in contact, 0.5 N separates every free pair by > 10 cm")
    tug_seconds: float = _spec(1.0, min=0.05, max=10.0, help="tug: duration of the pull (s, simulated)")
    tug_elevation_deg: float = _spec(45.0, min=0.0, max=90.0,
                                     help="tug: pull direction above the horizontal, outward along the bag's y axis")
    tug_fraction: float = _spec(0.5, min=0.05, max=0.95,
                                help="tug: the pulled vertex, as a fraction of the handle from its outer pin")
    tug_pin_exclusion: float = _spec(0.125, min=0.0, max=0.45,
                                     help="tug: this fraction of each handle next to each pin is ignored when "
                                          "measuring contact (the two inner pins sit a rim gap apart)")
    tug_contact_distance: float = _spec(0.05, min=0.0, max=0.5,
                                        help="tug: handles closer than this (m) after the pull are interlocked; "
                                             "measured: knots 1.7-2.0 cm, free handles 11-17 cm")
    tug_confirm_force: float = _spec(0.2, min=0.0, max=20.0,
                                     help="a tug that held is repeated from the same state with this force (N) ...")
    tug_confirm_seconds: float = _spec(3.0, min=0.05, max=20.0,
                                       help="... for this long (s): a knot holds under both, a snag does not (measured: "
                                            "2 of 429 negatives jammed at 0.5 N x 1 s, 3.2 and 4.8 cm apart, and "
                                            "came 12-17 cm apart at 0.2 N x 3 s)")
    tug_every: int = _spec(5, min=1, max=1000,
                       help="while the staged check claims a tightened knot, try the tug every this many steps")


@dataclass(frozen=True)
class CheckKnotsParams:
    """The knot check's labelled validation suite (``check_knots`` stage, ``dexknot.evaluation.knot_validation``)."""

    families: list[str] = _spec(["still", "random", "threaded_released", "threaded_pulled_back",
                                 "hooks_without_threading", "own_handle_holds", "expert"],
                                choices=("still", "random", "threaded_released", "threaded_pulled_back",
                                         "hooks_without_threading", "own_handle_holds", "expert"),
                                help="case families: the negatives, and expert (the positives)")
    bag_set: str = _spec("demonstration", help="catalog set whose bags the cases take in turn")
    deformations: list[str] = _spec(list(DEFORMATION_LABELS), choices=DEFORMATION_LABELS,
                                    help="states of the negative cases")
    negatives_per_deformation: int = _spec(14, min=0, help="cases per scripted negative family and state")
    random_per_deformation: int = _spec(10, min=0, help="random-action cases per state")
    random_hold_steps: int = _spec(5, min=1, help="control steps each random joint target is held")
    steps: int = _spec(100, min=10, help="control steps of a negative case")
    positive_deformations: list[str] = _spec(["VC", "HC"], choices=DEFORMATION_LABELS,
                                             help="states of the expert cases (the demonstrated ones)")
    positives_per_deformation: int = _spec(15, min=0, help="expert cases per state")
    sheet_cases: int = _spec(12, min=0, help="cases pictured on the contact sheet besides one per family")
    workers: int = _spec(0, min=0, help="parallel processes; 0 = one per core")
    report: str = _spec("reports/knot_check.json", help="every case with its verdict and diagnostics")
    metrics: str = _spec("reports/metrics/knot_check.json", help="DVC metrics: confusion matrices per family")
    figure: str = _spec("reports/figures/knot_check.png", help="contact sheet of verdicts")


@dataclass(frozen=True)
class IngestParams:
    """Validation of raw recordings and the canonical chunked store (``ingest`` stage)."""

    recordings_dir: str = _spec("data/raw/recordings",
                                help="folder of recordings: recording folders, RealSense .bag/.db3 files")
    out_dir: str = _spec("data/ingested", help="canonical store: videos/<id>.zarr and index.json")
    on_error: str = _spec("fail", choices=("fail", "skip"),
                          help="bad recording: fail the stage, or skip it with the reason in the report")
    workers: int = _spec(0, min=0, help="parallel processes; 0 = all cores")
    frames_per_chunk: int = _spec(1, min=1, help="frames per zarr chunk (1 = random frame access)")
    compression_level: int = _spec(3, min=1, max=22, help="zstd level of the store")
    max_rotation_error: float = _spec(1e-3, min=0.0, max=0.1,
                                      help="tolerance on camera_to_base rotation orthonormality")
    report: str = _spec("reports/ingest.json", help="per-recording report (ingested, skipped with reason)")
    metrics: str = _spec("reports/metrics/ingest.json", help="DVC metrics file of the stage")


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
    min_valid_keypoints: int = _spec(6, min=0, max=10,
                                     help="a frame is valid with a valid cloud and at least this many labelled keypoints")
    cloud_colour: bool = _spec(False, help="also store the RGB colour of every cloud point (cloud_rgb)")
    max_unusable_video_share: float = _spec(0.2, min=0.0, max=1.0,
                                            help="the stage fails when more than this share of videos is unusable")
    workers: int = _spec(0, min=0, help="parallel processes; 0 = all cores")
    compression_level: int = _spec(3, min=1, max=22, help="zstd level of the track store")
    out_dir: str = _spec("data/tracks", help="track store: videos/<id>.zarr and index.json")
    report: str = _spec("reports/track.json", help="per-video report (frame counts, warnings)")
    metrics: str = _spec("reports/metrics/tracking.json", help="DVC metrics: stage stats and tracking quality")
    figures_dir: str = _spec("reports/figures", help="tracking_error.png (2-D error over time per deformation)")


@dataclass(frozen=True)
class PairsParams:
    """Frame pairs for the correspondence encoder (``pairs`` stage); reads the store at ``track.out_dir``."""

    p_m: float = _spec(0.001, min=1e-12, max=1.0, help="keep probability of each pair of valid frames (paper: 0.001)")
    exclude_deformations: list[str] = _spec([], choices=DEFORMATION_LABELS,
                                            help="videos of these deformations are left out (ablation w/o TF/IF)")
    min_valid_keypoints: int = _spec(6, min=0, max=10,
                                     help="a track-valid frame also needs this many labelled keypoints")
    out_dir: str = _spec("data/pairs", help="pairs.npz (see dexknot.correspondence.pairs_stage)")
    metrics: str = _spec("reports/metrics/pairs.json", help="DVC metrics: pair count and mix")


@dataclass(frozen=True)
class AnnotateParams:
    """First-frame annotation of real recordings (``dexknot annotate``); clouds use ``track.*``,
    low-similarity proposals ``encoder.similarity_threshold``."""

    encoder: str = _spec("", help="encoder folder (encoder.safetensors + reference.npz) for proposals; "
                                  "empty = no proposals (the --encoder flag overrides)")
    move_threshold_px: float = _spec(5.0, min=0.0, max=1000.0,
                                     help="a proposal moved farther than this (px) counts as moved, else accepted")
    device: str = _spec("cpu", help="torch device of the encoder")
    metrics: str = _spec("reports/metrics/annotate.json",
                         help="proposal accuracy on recordings with ground truth (--measure)")


EVALUATION_METHODS = (*METHODS, "oracle", "random")


@dataclass(frozen=True)
class EvaluateParams:
    """Closed-loop evaluation in the simulated world (``evaluate`` stage), the paper's protocol.

    Each trial starts from a fresh seeded start state of a (bag, deformation) cell; the
    same cells and seeds are used for every method (paired comparison). Paper scale:
    ``bags_per_set: 0`` (all 3 seen and 3 unseen bags) and ``trials: 3``. A trained policy runs
    what the robot runs: its own DDIM steps (``policy.network.num_inference_steps``) and the
    runtime's safety filter (``deploy.safety.max_joint_step``).
    """

    methods: list[str] = _spec(["dexknot", "dp3", "dp", "oracle", "random"], choices=EVALUATION_METHODS,
                               help="policies to evaluate (trained ones read policy_dir/<method>; oracle = "
                                    "the scripted expert, random = uniform random joint targets)")
    catalog: str = _spec("configs/bags.yaml", help="bag catalog the seen and unseen bags are read from")
    seen_set: str = _spec("demonstration", help="catalog set of the seen bags (the demonstration bags)")
    unseen_set: str = _spec("evaluation", help="catalog set of the unseen (novel) bags")
    bags_per_set: int = _spec(1, min=0, help="first bags of each set evaluated; 0 = every bag (paper)")
    deformations: list[str] = _spec(["VC", "TF", "IF"], choices=DEFORMATION_LABELS,
                                    help="start states evaluated; paper: all five")
    trials: int = _spec(1, min=1, help="trials per (bag, state); paper: 3")
    steps: int = _spec(160, min=1, help="control steps per trial (robot.control_rate)")
    keypoint_source: str = _spec("track", choices=KEYPOINT_SOURCES,
                                 help="DexKnot keypoints at run time: track (paper), reidentify (w/o TAP) or "
                                      "ground_truth (the simulator's true keypoints: a diagnosis of perception, "
                                      "never a result)")
    policy_dir: str = _spec("models/policy", help="trained policies, one folder per method")
    temporal_ensemble: bool = _spec(False, help="average overlapping chunks (ACT) instead of executing the latest")
    workers: int = _spec(0, min=0, help="parallel trial processes; 0 = one per core")
    rollout_size: list[int] = _spec([120, 160], min=16, max=1024, help="rollout GIF frame size [height, width] px")
    rollout_stride: int = _spec(4, min=1, help="rollout GIFs keep every n-th control step")
    report: str = _spec("reports/eval.json", help="per-trial results")
    tables_dir: str = _spec("reports/tables", help="seen.md, unseen.md (and ablation.md from the CLI)")
    plots_dir: str = _spec("reports/plots", help="data files of the DVC plots")
    figures_dir: str = _spec("reports/figures", help="static PNG plots and rollout GIF")
    metrics: str = _spec("reports/metrics/eval.json", help="success tables (DVC metrics)")


@dataclass(frozen=True)
class RobotClientParams:
    """The robot client example: one simulated episode driven through a running ``dexknot serve``.

    No stage reads them; ``dexknot robot-client --sim`` does (its flags override them). The
    start state and the policy's seed are the ``evaluate`` trial ``trial`` of (``bag_id``,
    ``deformation``), so the run repeats that in-process trial. It connects to the runtime's
    ``deploy.server.port`` and keeps ``robot.control_rate`` (``--port``, ``--rate``, ``--fast`` override).
    """

    host: str = _spec("127.0.0.1", help="the runtime's address (dexknot serve); separate from "
                                        "deploy.server.host, the bind address, which may be 0.0.0.0")
    steps: int = _spec(160, min=1, help="control steps of the episode (it ends earlier at success or instability); "
                                        "separate from evaluate.steps so that a quick check can run fewer")
    bag_id: str = _spec("bag04", help="catalog bag of the episode (evaluate.catalog)")
    deformation: str = _spec("VC", choices=DEFORMATION_LABELS, help="start-state deformation of the episode")
    trial: int = _spec(0, min=0, help="evaluation trial index: the start state and the policy's seed")
    result: str = _spec("reports/robot_client.json", help="the episode's JSON result")


@dataclass(frozen=True)
class TrackingParams:
    """MLflow tracking (shared by every stage)."""

    experiment: str = _spec("dexknot", help="MLflow experiment name")


@dataclass(frozen=True)
class Params:
    """Root of ``params.yaml``."""

    seed: int = _spec(0, min=0, max=2**32 - 1, help="root seed; each stage derives its own from it")
    trained_methods: list[str] = _spec(list(METHODS), choices=METHODS,
                                       help="policies the pipeline trains, one train_policy@<method> stage "
                                            "each (the ablation experiments train dexknot only)")
    tracking: TrackingParams = field(default_factory=TrackingParams)
    synth: SynthParams = field(default_factory=SynthParams)
    expert: ExpertParams = field(default_factory=ExpertParams)
    robot: RobotParams = field(default_factory=RobotParams)
    knot: KnotParams = field(default_factory=KnotParams)
    check_knots: CheckKnotsParams = field(default_factory=CheckKnotsParams)
    cloud: CloudParams = field(default_factory=CloudParams)
    ingest: IngestParams = field(default_factory=IngestParams)
    track: TrackParams = field(default_factory=TrackParams)
    pairs: PairsParams = field(default_factory=PairsParams)
    encoder: EncoderParams = field(default_factory=EncoderParams)
    demos: DemosParams = field(default_factory=DemosParams)
    policy: PolicyParams = field(default_factory=PolicyParams)
    annotate: AnnotateParams = field(default_factory=AnnotateParams)
    evaluate: EvaluateParams = field(default_factory=EvaluateParams)
    deploy: DeployParams = field(default_factory=DeployParams)
    robot_client: RobotClientParams = field(default_factory=RobotClientParams)

    def __post_init__(self) -> None:
        # A method evaluated or deployed but not trained would read a stale folder (or none).
        trained = set(self.trained_methods)
        untrained = [m for m in self.evaluate.methods if m in METHODS and m not in trained]
        if untrained:
            raise ValueError(f"evaluate.methods: {untrained} are not trained; add them to trained_methods "
                             f"({self.trained_methods}) or drop them from evaluate.methods")
        if self.deploy.method not in trained:
            raise ValueError(f"deploy.method: {self.deploy.method!r} is not trained; expected one of "
                             f"trained_methods {self.trained_methods}")


def load_params(path: str | Path = "params.yaml", overrides: list[str] | None = None) -> Params:
    """Load, type-check and range-check a params file.

    Args:
        path: the YAML file.
        overrides: dotlist overrides such as ``["ingest.workers=2"]`` (as ``dvc exp run -S``).
    Raises:
        ParamsError: naming the file, the key, the value and what was expected.
    """
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: params file not found")
    schema = OmegaConf.structured(Params)
    try:
        given = OmegaConf.merge(OmegaConf.load(path), OmegaConf.from_dotlist(overrides or []))
        merged = OmegaConf.merge(schema, _with_clouds(given, OmegaConf.merge(schema, given)))
        params = OmegaConf.to_object(merged)
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or "?"
        raise ParamsError(f"{path}: {key}: {exc.msg if hasattr(exc, 'msg') else exc}".splitlines()[0]) from exc
    except ValueError as exc:  # a dataclass __post_init__ check across several fields
        raise ParamsError(f"{path}: {exc}".splitlines()[0]) from exc
    except Exception as exc:  # YAML syntax errors come from the yaml parser
        raise ParamsError(f"{path}: cannot parse: {exc}") from exc
    try:
        validate(params)
    except ParamsError as exc:
        raise ParamsError(f"{path}: {exc}") from exc
    return params


def _with_clouds(given: DictConfig, merged: DictConfig) -> DictConfig:
    """``given`` (the file and overrides) with each of :data:`CLOUD_USES` filled from ``cloud``.

    A key a use sets itself wins; a key whose code default differs for that use (``_track_cloud``,
    ``_policy_cloud``) keeps it; every other key is the ``cloud`` block's (``merged``: the validated
    merge of ``given`` onto the schema).
    """
    defaults = Params()
    shared = OmegaConf.to_container(merged.cloud)
    filled = copy.deepcopy(given)
    for use in CLOUD_USES:
        own = OmegaConf.select(given, use)
        own_keys = set(own.keys()) if isinstance(own, DictConfig) else set()
        section, name = use.split(".")
        use_default = getattr(getattr(defaults, section), name)
        for key, value in shared.items():
            if key not in own_keys and getattr(use_default, key) == getattr(defaults.cloud, key):
                OmegaConf.update(filled, f"{use}.{key}", value, merge=False)
    return filled


def to_container(params: Any) -> dict:
    """The params as plain nested dicts (for logging and printing)."""
    return dataclasses.asdict(params)


def to_yaml(params: Any) -> str:
    """The resolved params as YAML text."""
    return OmegaConf.to_yaml(OmegaConf.create(to_container(params)))
