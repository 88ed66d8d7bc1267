"""The knobs of the simulated world (params.yaml ``synth``, ``expert``, ``robot``, ``knot``).

The bag world and its manual-deformation videos (``synth``), the scripted expert's
demonstrations (``expert``), the dual-arm robot (``robot``) and the knot's success check
(``knot``), shared by every simulated stage. Composed into the params.yaml schema by
:mod:`dexknot.config`; imports nothing heavy (no MuJoCo).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dexknot.config.schema import param
from dexknot.core.labels import DEFORMATION_LABELS


@dataclass(frozen=True)
class SynthFamilyParams:
    """Ranges of one deformation family (see ``dexknot.sim.deformation``); ``[lo, hi]`` pairs, degrees."""

    section: str = param("rope", choices=("rope", "ribbon"), help="rope (circle section) or ribbon (box section)")
    tilt_deg: list[float] = param([0.0, 0.0], min=-90.0, max=90.0,
                                  help="arch rotation about the pin axis: 0 upright, 90 lying towards the camera")
    lean_deg: list[float] = param([0.0, 0.0], min=-70.0, max=70.0,
                                  help="sideways shear of the arch; + = inward (or towards +y side draw if lean_same_side)")
    twist_deg: list[float] = param([0.0, 0.0], min=-180.0, max=180.0,
                                   help="tilt change from the outer to the inner pin (non-planar, twisted handle)")
    bulge_rad: list[float] = param([0.2, 0.5], min=0.0, max=1.2, help="loop wider than the rim gap (0 = half ellipse)")
    pair_jitter_deg: float = param(5.0, min=0.0, max=45.0, help="independent jitter of each handle's angles")
    lean_same_side: bool = param(False, help="both handles lean to the same (random) side, as in IF")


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

    timestep: float = param(0.002, min=1e-4, max=0.01, help="physics step (s); 1-D flex needs the discrete integrator")
    n_segments: int = param(24, min=6, max=96, help="segments per handle (multiples of 6 put keypoints on vertices)")
    contact_margin: float = param(0.005, min=0.0, max=0.05, help="flex contact margin (m); 0 lets ropes pass through")
    rim_clearance: float = param(0.006, min=0.0, max=0.05, help="height of the handle pins above the rim (m)")
    settle_time: float = param(1.6, min=0.0, max=5.0,
                               help="simulated time before the first frame (s); VC arches standing up still fall for "
                                    "about 1.2 s after 0.4 s")
    poisson: float = param(0.3, min=0.0, max=0.49, help="Poisson ratio of the handle rods")
    bag_joint: str = param("fixed", choices=("fixed", "free"),
                           help="bag body fixed on the table (fast) or free with mass (about 4x slower)")
    abort_stretch: float = param(0.25, min=0.01, max=2.0, help="a handle stretched past this fraction ends a robot episode as unstable")
    max_velocity: float = param(50.0, min=0.01, help="any dof faster than this (m/s) marks the video unstable (contact chatter reaches ~8)")
    edge_timeconst: float = param(0.004, min=0.002, max=1.0,
                                  help="solref time constant of the edge-length equality (s); >= 2 timesteps")
    taut_slack: float = param(0.03, min=0.0, max=0.5,
                              help="hand targets stay this fraction short of pulling the grasped handle taut")
    grasp_timeconst: float = param(0.01, min=0.002, max=1.0, help="solref time constant of the hand grasp (s)")
    friction: float = param(0.8, min=0.0, max=5.0, help="sliding friction of handles and body")


@dataclass(frozen=True)
class SynthStartParams:
    """What makes a start state untied and physical (``dexknot.sim.knot_tug.untied_violation``).

    Checked on every settled start (manual videos, demonstrations, evaluation trials, the
    runtime's simulated client); a start that fails is redrawn from the same generator.
    """

    max_penetration: float = param(0.002, min=0.0, max=0.05,
                                   help="deepest allowed contact penetration between the two handles (m)")
    max_speed: float = param(0.1, min=0.0, max=50.0,
                             help="fastest allowed handle vertex after settling (m/s): a start still falling or "
                                  "springing apart is not at rest")
    max_resamples: int = param(50, min=0, max=10000,
                               help="redraws of a start that is not untied before the generator gives up")


@dataclass(frozen=True)
class SynthWorldParams:
    """Table, bag placement and head camera; world frame = robot base (x forward, z up)."""

    table_height: float = param(0.75, min=0.0, max=2.0, help="table top height (m)")
    table_center: list[float] = param([0.6, 0.0], help="table centre x, y (m)")
    table_half_size: list[float] = param([0.4, 0.6], min=0.05, help="table half extents x, y (m)")
    table_rgb: list[float] = param([0.55, 0.45, 0.35], min=0.0, max=1.0, help="table colour")
    bag_position: list[float] = param([0.6, 0.0], help="bag centre x, y on the table (m)")
    bag_position_jitter: float = param(0.03, min=0.0, max=0.3, help="uniform jitter of the bag position (m)")
    bag_yaw_jitter_deg: float = param(10.0, min=0.0, max=45.0, help="uniform jitter of the bag yaw (deg)")
    camera_position: list[float] = param([0.10, 0.0, 1.50], help="head camera position (m)")
    camera_lookat: list[float] = param([0.62, 0.0, 0.90], help="point the head camera looks at (m)")
    fx: float = param(615.0, min=10.0, help="focal length x (px), D435 colour at 640x480")
    fy: float = param(615.0, min=10.0, help="focal length y (px)")
    znear: float = param(0.05, min=0.001, max=1.0, help="near clip (m)")
    zfar: float = param(4.0, min=0.5, max=50.0, help="far clip (m); background beyond gives depth 0")
    visibility_tolerance: float = param(0.012, min=0.0, max=0.1,
                                        help="a keypoint is visible if rendered depth is within this of its depth (m)")


@dataclass(frozen=True)
class SynthDepthNoiseParams:
    """D435-like depth imperfections (stereo disparity model), applied to the written depth only."""

    enabled: bool = param(True, help="apply the imperfections (ground truth keeps clean depth)")
    baseline: float = param(0.05, min=0.001, max=1.0, help="stereo baseline (m), D435 = 50 mm")
    disparity_noise_px: float = param(0.08, min=0.0, max=2.0, help="std of disparity noise (px): depth noise grows as z^2")
    subpixel_step_px: float = param(0.125, min=0.0, max=1.0, help="disparity quantisation step (px); 0 = none")
    edge_threshold: float = param(0.03, min=0.001, max=1.0, help="depth jump (m) between neighbours marking an edge")
    edge_dropout: float = param(0.6, min=0.0, max=1.0, help="probability that an edge pixel has no return")
    edge_width_px: int = param(2, min=0, max=10, help="dilation of the edge band (px)")
    missing_rate: float = param(0.003, min=0.0, max=0.5, help="fraction of random isolated holes")
    min_range: float = param(0.28, min=0.0, max=2.0, help="closer than this gives no return (m)")
    max_range: float = param(6.0, min=0.5, max=50.0, help="farther than this gives no return (m)")


@dataclass(frozen=True)
class SynthHandParams:
    """The person's hands that drag the handles in a manual-deformation video."""

    render: bool = param(True, help="render the hands (they occlude, label 4 in the masks)")
    amplitude: float = param(0.035, min=0.0, max=0.2, help="amplitude of each hand's wandering motion (m)")
    min_frequency: float = param(0.15, min=0.01, max=5.0, help="lowest frequency of the motion (Hz)")
    max_frequency: float = param(0.6, min=0.01, max=5.0, help="highest frequency of the motion (Hz)")
    n_components: int = param(3, min=1, max=10, help="sinusoids per axis")
    ramp_time: float = param(0.5, min=0.0, max=10.0, help="motion fades in over this time (s)")
    grasp_fraction: list[float] = param([0.35, 0.65], min=0.0, max=1.0,
                                        help="grasped vertex drawn in this arc-length range of each handle")
    skin_rgb: list[float] = param([0.85, 0.66, 0.55], min=0.0, max=1.0, help="hand colour")


@dataclass(frozen=True)
class ExpertScriptParams:
    """The scripted knotting expert (``dexknot.sim.expert``); offsets in the bag frame (m), times as fractions of
    ``plan_steps``."""

    plan_steps: int = param(160, min=10, max=100000,
                            help="control steps the plan's phases (t_*) are fractions of; a longer episode holds the "
                                 "last pose (expert.steps is the episode length), a shorter one compresses the plan")

    right_grasp_fraction: float = param(0.7, min=0.05, max=0.95,
                                        help="right-handle vertex (arc fraction from its outer pin) the right hand threads")
    present_height: float = param(0.7, min=0.1, max=0.95,
                                  help="left apex lifted to this fraction of its slack height above the rim")
    eye_position: float = param(0.8, min=0.0, max=1.0,
                                help="threading point: this fraction of the way from the left inner pin to the "
                                     "centroid of the left handle's vertices")
    eye_depth: float = param(0.05, min=0.01, max=0.2,
                             help="the bight starts/ends this far in front of/behind the eye, along its normal (m)")
    approach: list[float] = param([-0.04, 0.0, 0.04], help="pre-grasp offset from a grasp target (m, bag frame)")
    hook_fraction: float = param(0.92, min=0.5, max=1.0,
                                 help="hook: the point of the left handle's inner part the right hand holds the bight "
                                      "behind (arc fraction from its outer pin; nearer the pin, the eye cannot slip "
                                      "off the bight when the left hand lets the apex go)")
    hook_offset: float = param(0.012, min=0.0, max=0.1, help="hook: pinch this far behind the hook point, along the eye normal (m)")
    hook_min_height: float = param(0.03, min=0.0, max=0.3,
                                   help="hook: the pinch stays at least this far above the left inner pin (m), so the "
                                        "held bight is not dragged under the pin (a passage a real bag does not allow)")
    left_grasp_fraction: float = param(0.2, min=0.05, max=0.5,
                                       help="right-handle vertex (arc fraction from its outer pin) the left hand pinches")
    pull_stretch_limit: float = param(0.1, min=0.0, max=1.0,
                                      help="the tightening pull pauses while a handle is stretched past this fraction")
    pull_left: list[float] = param([-0.02, -0.1, 0.0], help="tightening move of the left hand (m, bag frame; level: "
                                                            "lifting the right outer part undid threadings)")
    pull_right: list[float] = param([0.01, 0.0, -0.01], help="tightening move of the right hand (m, bag frame)")
    randomisation: float = param(0.006, min=0.0, max=0.05,
                                 help="uniform jitter of every waypoint (m), so demonstrations vary like human ones")
    timing_jitter: float = param(0.02, min=0.0, max=0.1, help="uniform jitter of every phase boundary (episode fraction)")
    t_grasp: float = param(0.2, min=0.05, max=0.9, help="both first grasps closed")
    t_present: float = param(0.32, min=0.05, max=0.9, help="left eye presented, bight in front of it")
    t_thread: float = param(0.48, min=0.05, max=0.9, help="bight pushed through the eye (slow: contact)")
    t_hook: float = param(0.6, min=0.05, max=0.95, help="right hand hooks the left inner part; left hand released")
    t_regrasp: float = param(0.76, min=0.05, max=0.95, help="left hand holds the right outer part")
    t_pull: float = param(0.95, min=0.05, max=1.0, help="tightening pull done")
    close_fraction: float = param(0.03, min=0.0, max=0.2, help="duration of a hand closing or opening (episode fraction)")
    plan: str = param("clasp", choices=("thread_hook", "clasp"),
                      help="thread_hook = thread the right bight through the left eye and hold it behind the left "
                           "inner leg (ties no knot that holds the tug); clasp = thread it through the left eye "
                           "leaned towards the right handle, carry it back over the left inner leg and rest it "
                           "beside the held left apex (docs/knot_check.md, 'Toward an expert that knots')")
    clasp_grasp_fraction: float = param(0.6, min=0.05, max=0.95,
                                        help="clasp: right-handle vertex (arc fraction from its outer pin) the right "
                                             "hand threads (0.7 left too little rope to reach back over the left leg)")
    clasp_lean: float = param(0.12, min=0.0, max=0.3,
                              help="clasp: the presented left apex is moved this far towards the right inner pin (m), "
                                   "so the right handle has the slack to wrap the left leg (upright: stretched past 10 %)")
    clasp_lower: float = param(0.05, min=0.0, max=0.2, help="clasp: the left apex is lowered this far after the "
                                                            "threading (m), so the wrap needs less rope")
    clasp_over_fraction: float = param(0.6, min=0.5, max=0.95,
                                       help="clasp: the left-handle point (arc fraction from its outer pin) the bight is "
                                            "carried over (beside the left pinch: over the fingers it was pushed through)")
    clasp_over_height: float = param(0.03, min=0.0, max=0.1, help="clasp: the bight passes this far above that point (m)")
    clasp_offset: float = param(0.03, min=0.0, max=0.1,
                                help="clasp: behind / in front of the left handle along the threading normal (m)")
    clasp_rest_level: float = param(0.45, min=0.0, max=1.0,
                                    help="clasp: once back in front the bight rests at this height above the inner "
                                         "pins' midpoint, in half handle lengths (0.45, as the constructed clasp lays "
                                         "it: 9 of 18 VC/HC probes held with no pull-back, against 8 at 1 cm above "
                                         "the over point, which left it at about 0.23; docs/knot_check.md)")
    clasp_pull_back: float = param(0.0, min=0.0, max=0.3,
                                   help="clasp: the left apex is then moved this far away from the right handle (m) "
                                        "before the release; 0.06 (with 3 cm up) pulled the bight back out of the "
                                        "left eye: 2 of 18 VC/HC probes held, 8 with none; 0.12-0.15 dragged the wrap "
                                        "under the left inner pin")
    clasp_pull_up: float = param(0.0, min=0.0, max=0.2,
                                 help="clasp: ... and this far up (m); 0.03 alone (no pull-back, probed with a first "
                                      "lift of both apexes) held 3 of 18 against 8 with neither")
    t_clasp_lower: float = param(0.55, min=0.05, max=0.95, help="clasp: left apex lowered")
    t_clasp_up: float = param(0.63, min=0.05, max=0.95, help="clasp: bight above the left leg, behind it")
    t_clasp_over: float = param(0.71, min=0.05, max=0.95, help="clasp: bight carried over to the front")
    t_clasp_down: float = param(0.79, min=0.05, max=0.95, help="clasp: bight resting in front")
    t_clasp_pull: float = param(0.9, min=0.05, max=1.0, help="clasp: left apex pulled back (clasp_pull_back, clasp_pull_up)")


@dataclass(frozen=True)
class ExpertParams:
    """Scripted demonstrations (stage ``expert``) in the world of ``synth``; written to ``out_dir``."""

    enabled: bool = param(True, help="run the expert; false when a lab brings its own demonstrations "
                                        "(demos.demos_dir): the stage then writes an empty folder")
    bag_set: str = param("demonstration", choices=("correspondence", "demonstration", "evaluation"),
                         help="catalog set of the demonstration bags")
    bags: list[str] = param([], help="bag ids; empty = every bag of bag_set")
    deformations: list[str] = param(["VC", "HC"], choices=DEFORMATION_LABELS, help="start states of kept episodes")
    episodes_per_bag_deformation: int = param(9, min=1, help="episodes kept per (bag, deformation)")
    keep: str = param("knot", choices=("knot", "completed", "stable"),
                      help="which expert episodes are kept: knot = the knot held under the tug (the paper's "
                           "protocol); completed = the plan ran to the end with stable physics and its plan's "
                           "stages reached; stable = ran to the end with stable physics")
    max_attempts_per_bag_deformation: int = param(27, min=1, help="expert attempts per (bag, deformation) at most")
    probe_deformations: list[str] = param(["DC", "TF", "IF"], choices=DEFORMATION_LABELS,
                                          help="extra states where the expert's success is only measured")
    probe_episodes: int = param(2, min=0, help="measured attempts per (bag, probe deformation)")
    steps: int = param(206, min=10, help="control steps per episode (the plan runs script.plan_steps of them, then "
                                         "holds); 206: the 95th percentile of the clasp's knot step, 158, x 1.3")
    length_margin: float = param(0.3, min=0.0, max=5.0,
                                 help="expert.json's suggested_steps = the 95th percentile of the step the expert's "
                                      "knots first held x (1 + this); the stage warns when steps is shorter")
    render: bool = param(True, help="render head RGB-D every step (off only for success measurements)")
    workers: int = param(0, min=0, help="parallel processes; 0 = all cores")
    ray_address: str = param("", help="where the independent episodes run: \"\" = workers local processes; "
                                      "local = a Ray cluster of workers CPUs for this run; auto / HOST:PORT / "
                                      "ray://HOST:10001 = a running Ray cluster (dexknot.core.parallel)")
    out_dir: str = param("data/raw/demos", help="where the kept episodes are written (replaced each run)")
    summary: str = param("data/raw/demos_summary.json", help="every attempt of every cell, with its verdict")
    metrics: str = param("reports/metrics/expert.json", help="expert success table (DVC metrics)")
    figure: str = param("reports/figures/expert_episode.gif", help="GIF of one expert episode")
    script: ExpertScriptParams = field(default_factory=ExpertScriptParams)


@dataclass(frozen=True)
class SynthParams:
    """The simulated bag world that writes the default recordings (``synth`` stage)."""

    enabled: bool = param(True, help="write the videos; false when a lab brings its own recordings "
                                        "(ingest.recordings_dir): the stage then writes an empty folder")
    catalog: str = param("configs/bags.yaml", help="bag catalog YAML (path relative to the repo root)")
    bag_set: str = param("correspondence", choices=("correspondence", "demonstration", "evaluation"),
                         help="catalog set the recorded bags come from")
    bags: list[str] = param([], help="bag ids to record; empty = every bag of bag_set")
    deformations: list[str] = param(list(DEFORMATION_LABELS), choices=DEFORMATION_LABELS,
                                    help="deformation states to record")
    videos_per_bag_deformation: int = param(1, min=1, help="videos per (bag, deformation)")
    frames_per_video: int = param(20, min=2, help="frames per manual-deformation video")
    fps: float = param(10.0, min=0.1, max=90.0,
                       help="frame rate of the manual-deformation videos (Hz), a person's pace; robot episodes "
                            "run at robot.control_rate")
    width: int = param(640, min=64, max=4096, help="image width (px)")
    height: int = param(480, min=48, max=4096, help="image height (px)")
    markers: bool = param(True, help="draw visible markers at the 10 keypoints (correspondence videos)")
    marker_radius_scale: float = param(1.6, min=1.0, max=5.0, help="marker radius / handle half-thickness")
    handle_bands: int = param(12, min=0, max=96, help="printed colour bands along each handle (texture to track)")
    annotation_noise_px: float = param(0.0, min=0.0, max=50.0,
                                       help="std of Gaussian noise on first-frame annotations (px)")
    max_handle_stretch: float = param(0.05, min=0.0, max=1.0,
                                      help="relative handle-length change that marks a video unstable")
    max_retries: int = param(20, min=0, help="regenerations with a new sub-seed before an unstable (or not untied) "
                                             "video fails; TF starts are refused about 2 in 3 draws")
    workers: int = param(0, min=0, help="parallel processes; 0 = all cores")
    out_dir: str = param("data/raw", help="where recordings/ and synth_summary.json are written")
    figures_dir: str = param("reports/figures", help="contact sheet and preview GIF")
    metrics: str = param("reports/metrics/synth.json", help="DVC metrics file of the stage")
    physics: SynthPhysicsParams = field(default_factory=SynthPhysicsParams)
    start: SynthStartParams = field(default_factory=SynthStartParams)
    world: SynthWorldParams = field(default_factory=SynthWorldParams)
    depth_noise: SynthDepthNoiseParams = field(default_factory=SynthDepthNoiseParams)
    hand: SynthHandParams = field(default_factory=SynthHandParams)
    deformation: SynthDeformationParams = field(default_factory=SynthDeformationParams)


@dataclass(frozen=True)
class RobotParams:
    """The simulated dual-arm robot: two RM75-6F arms with 6-actuator hand stand-ins (``dexknot.robot.model``)."""

    mount_position: list[float] = param([0.05, 0.2, 1.0],
                                        help="left arm base position (m, world); the right arm mirrors y")
    mount_rpy_deg: list[float] = param([0.0, 90.0, 0.0],
                                       help="left arm base roll, pitch, yaw (deg, extrinsic xyz); right mirrors")
    home_posture: list[float] = param([0.989, -2.255, 1.895, 1.866, 2.719, -1.857, 1.083],
                                      help="right arm j1..j7 at rest (rad), pinch above the bag; the left arm mirrors it")
    arm_kp: float = param(600.0, min=1.0, help="arm position-actuator stiffness (N m / rad)")
    arm_damping: float = param(40.0, min=0.0, help="arm joint damping (N m s / rad)")
    arm_armature: float = param(0.1, min=0.0, help="arm joint armature (kg m^2), stabilises stiff servos")
    hand_kp: float = param(2.0, min=0.01, help="finger position-actuator stiffness (N m / rad)")
    hand_damping: float = param(0.05, min=0.0, help="finger joint damping (N m s / rad)")
    hand_armature: float = param(0.002, min=0.0, help="finger joint armature (kg m^2)")
    finger_contact_timeconst: float = param(0.02, min=0.002, max=1.0,
                                            help="solref time constant of finger contacts (s); softer pushes ropes gently")
    distal_coupling: float = param(0.8, min=0.0, max=2.0, help="distal joint angle = this x proximal (coupling)")
    control_rate: float = param(10.0, min=1.0, max=100.0,
                                help="control and head-camera rate (Hz): simulated episodes, evaluation, the runtime")
    link_radius: float = param(0.035, min=0.005, max=0.2, help="arm link capsule radius (m), visual only")
    grasp_radius: float = param(0.03, min=0.001, max=0.2,
                                help="a closing pinch grasps the nearest handle vertex within this of the pinch point (m)")
    grasp_close: float = param(0.6, min=0.0, max=1.0,
                               help="pinch closure (fraction of the index/thumb-flex range) that activates a grasp")
    grasp_open: float = param(0.3, min=0.0, max=1.0, help="pinch closure below which a grasp is released")
    grasp_timeconst: float = param(0.005, min=0.002, max=1.0, help="solref time constant of the grasp weld (s)")
    grasp_torquescale: float = param(0.0, min=0.0, max=1.0,
                                     help="weld torque scale; 0 = position only (handle vertices cannot rotate)")
    ik_damping: float = param(0.02, min=1e-6, max=10.0, help="damped-least-squares damping of the IK (m)")
    ik_max_iterations: int = param(60, min=1, max=10000, help="IK iterations per solve")
    ik_tolerance: float = param(0.0005, min=1e-7, max=0.1, help="IK stops when the position error is below this (m)")
    ik_rotation_tolerance: float = param(0.01, min=1e-6, max=1.0,
                                         help="IK stops when also the orientation error is below this (rad)")
    ik_rotation_weight: float = param(0.05, min=0.0, max=10.0,
                                      help="weight of the orientation error (m per rad) against position")
    ik_posture_gain: float = param(0.1, min=0.0, max=1.0,
                                   help="null-space pull of the IK towards the home posture per iteration")
    ik_max_step: float = param(0.3, min=0.001, max=3.0, help="largest joint change per IK iteration (rad)")
    ik_restart_error: float = param(0.01, min=0.0, max=1.0,
                                    help="an IK ending this far off (m) is solved again for the position alone (the "
                                         "closer solve is kept): the orientation term can jam joints at their limits")
    rgb: list[float] = param([0.7, 0.72, 0.75], min=0.0, max=1.0, help="arm colour")
    hand_rgb: list[float] = param([0.25, 0.25, 0.28], min=0.0, max=1.0, help="hand colour")


@dataclass(frozen=True)
class KnotParams:
    """Success of a knot (``dexknot.sim.knot_check``, ``dexknot.sim.knot_tug``), shared by the expert, the
    evaluation, the runtime's simulated client and the validation suite.

    Success = the knot holds: on a copy of the state, both hands are released and taken out of
    contact, each handle's ``tug_fraction`` vertex is pulled away from the other handle by
    ``tug_force`` for ``tug_seconds``; the handles are interlocked if they are then still within
    ``tug_contact_distance`` of each other away from their pins. The staged S1-S3 are diagnostics.
    """

    hold_steps: int = param(3, min=1, max=100, help="control steps a diagnostic stage (S1-S3) must hold to count")
    link_threshold: float = param(0.5, min=0.0, max=1.0,
                                  help="|Lk| of the rim-closed handle loops above this is a linked (not untied) "
                                       "state; a change by more than this in an episode is a rope passing through")
    rim_closure_depth: float = param(0.05, min=0.0, max=1.0, help="handle loops close this far below the pins (m)")
    passage_tolerance: float = param(0.002, min=0.0, max=0.01,
                                     help="two handle centrelines whose segments become coplanar within this "
                                          "distance (m) between physics substeps crossed: a rope passed through a "
                                          "rope (ropes in contact stay a diameter, 9-10 mm, apart; a 2 ms substep "
                                          "moves a vertex well under 1 mm)")
    inner_fraction: float = param(0.5, min=0.0, max=1.0,
                                  help="vertices at this rest fraction from the outer pin or more are the inner part")
    hook_tolerance: float = param(0.03, min=0.0, max=0.2,
                                  help="S2: the left inner part within this of the right pinch that holds a rope "
                                       "(m); = robot.grasp_radius, the reach of a pinch")
    separation: float = param(0.15, min=0.0, max=2.0,
                              help="the hands at least this far apart (m) claim a tightened knot: the tug is tried")
    max_stretch: float = param(0.15, min=0.0, max=1.0,
                               help="no handle stretched by more than this fraction, in the episode's claim and "
                                    "after the tug (a torn handle holds nothing)")
    crossing_substeps: int = param(8, min=1, max=1000,
                                   help="S1: sub-moves per control step when counting eye crossings "
                                        "(resolution of the solid-angle jump test)")
    tug_force: float = param(0.5, min=0.0, max=20.0,
                             help="tug: force on each handle (N); measured: 0.2 N left 2 of 6 linked TF starts "
                                  "in contact, 0.5 N separates every free pair by > 10 cm")
    tug_seconds: float = param(1.0, min=0.05, max=10.0, help="tug: duration of the pull (s, simulated)")
    tug_elevation_deg: float = param(45.0, min=0.0, max=90.0,
                                     help="tug: pull direction above the horizontal, outward along the bag's y axis")
    tug_fraction: float = param(0.5, min=0.05, max=0.95,
                                help="tug: the pulled vertex, as a fraction of the handle from its outer pin")
    tug_pin_exclusion: float = param(0.125, min=0.0, max=0.45,
                                     help="tug: this fraction of each handle next to each pin is ignored when "
                                          "measuring contact (the two inner pins sit a rim gap apart)")
    tug_contact_distance: float = param(0.05, min=0.0, max=0.5,
                                        help="tug: handles closer than this (m) after the pull are interlocked; "
                                             "measured: knots 1.7-2.0 cm, free handles 11-17 cm")
    tug_confirm_force: float = param(0.2, min=0.0, max=20.0,
                                     help="a tug that held is repeated from the same state with this force (N) ...")
    tug_confirm_seconds: float = param(3.0, min=0.05, max=20.0,
                                       help="... for this long (s): a knot holds under both, a snag does not (measured: "
                                            "2 of 429 negatives jammed at 0.5 N x 1 s, 3.2 and 4.8 cm apart, and "
                                            "came 12-17 cm apart at 0.2 N x 3 s)")
    tug_every: int = param(10, min=1, max=1000,
                       help="while the staged check claims a tightened knot, try the tug every this many steps")
    tug_from: str = param("S1", choices=("S1", "S3"),
                          help="the stage from which the episode claims a knot to tug: S1 = threaded (and no "
                               "handle over-stretched), for a plan that holds its own handles (the expert's "
                               "clasp never hooks, so S2/S3 never come); S3 = the hooks of thread_hook, with the "
                               "hands separation apart")

