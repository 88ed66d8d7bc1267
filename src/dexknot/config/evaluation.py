"""The knobs of the evaluations (params.yaml ``check_knots``, ``evaluate``, ``robot_client``).

The knot check's labelled validation suite, the closed-loop evaluation of the policies in the
simulated world and the robot client example that repeats one evaluation trial through the
runtime. Composed into the params.yaml schema by :mod:`dexknot.config`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dexknot.config.policy import KEYPOINT_SOURCES, METHODS
from dexknot.config.schema import param
from dexknot.core.labels import DEFORMATION_LABELS

# The knot check's labelled case families (dexknot.evaluation.knot_validation): negatives, then the positives.
KNOT_NEGATIVE_FAMILIES = ("still", "random", "threaded_released", "threaded_pulled_back", "hooks_without_threading",
                          "own_handle_holds", "constructed_unwrapped")
KNOT_POSITIVE_FAMILIES = ("expert", "constructed")
# Families tied by the ideal hands of dexknot.evaluation.constructed_knot (the knot and its control).
KNOT_CONSTRUCTED_FAMILIES = ("constructed", "constructed_unwrapped")
KNOT_CASE_FAMILIES = KNOT_NEGATIVE_FAMILIES + KNOT_POSITIVE_FAMILIES


@dataclass(frozen=True)
class ConstructedKnotParams:
    """Knots tied by ideal hands for the suite's ``constructed`` family (:mod:`dexknot.evaluation.constructed_knot`).

    One finger per handle drives a vertex near its apex by a spring-damper force along a path of
    waypoints in the bag frame (origin: the midpoint of the inner pins); lengths marked "of the
    half handle" are fractions of half the handles' mean rest length, so one path fits every bag.
    """

    finger_fractions: list[float] = param([0.4, 0.6], min=0.0, max=1.0,
                                          help="arc fractions of the vertices a handle's fingers drive (either "
                                               "side of the apex, where the tug pulls)")
    bar_length: float = param(0.06, min=0.0, help="distance (m) the first and last finger hold apart: the top of "
                                                  "the eye held open as a bar, which the other rope cannot slip over")
    construction: str = param("clasp", choices=("twist", "clasp", "wrap"),
                              help="the knot: clasp (the expert's clasp path: each bight ends through the other's "
                                   "eye), twist (the apexes circle each other) or wrap (the right apex circles the "
                                   "left inner leg)")
    wrap_lean: float = param(0.05, help="wrap: how far (m) the left apex leans past its inner pin towards the "
                                         "right handle")
    wrap_at: float = param(0.5, min=0.0, max=1.0, help="wrap: where on the left inner leg (fraction from its pin to "
                                                       "the apex) the right bight turns about it")
    wrap_radius: float = param(0.03, min=0.0, help="wrap: radius (m) of the right apex's turn about the left inner leg")
    clasp_left_finger: float = param(0.46, min=0.0, max=1.0, help="clasp: arc fraction of the left handle's finger "
                                                                 "(the vertex the expert's left pinch welds)")
    clasp_right_finger: float = param(0.58, min=0.0, max=1.0, help="clasp: arc fraction of the right handle's finger "
                                                                  "(the expert's right pinch)")
    kp: float = param(40.0, min=0.0, help="finger stiffness (N/m)")
    kd: float = param(0.2, min=0.0, help="finger damping (N s/m)")
    max_force: float = param(1.5, min=0.0, help="largest finger force (N)")
    lift_height: float = param(0.6, min=0.0, max=1.0, help="height of the apexes above the inner pins during the "
                                                           "twist, of the half handle")
    twist_radius: float = param(0.04, min=0.0, help="radius (m) of the circle the two apexes travel about the "
                                                    "bag's vertical axis")
    twist_deg: float = param(360.0, min=-720.0, max=720.0,
                             help="twist / wrap: how far the apexes circle (deg, positive = anticlockwise seen from "
                                  "above; 360 = each handle wraps the other once)")
    twist_waypoints: int = param(8, min=1, help="waypoints along the twist (chords of the circle)")
    pull_apart: float = param(0.5, min=0.0, help="final distance of each apex from the bag's mid-plane, of the "
                                                 "half handle (the pull that tightens the twist)")
    pull_height: float = param(0.5, min=0.0, help="final height of the apexes above the inner pins, of the half "
                                                  "handle")
    t_lift: float = param(0.15, min=0.0, max=1.0, help="end of the lift, fraction of the steps before the release")
    t_twist: float = param(0.6, min=0.0, max=1.0, help="end of the twist, fraction of the steps before the release")
    t_pull: float = param(0.9, min=0.0, max=1.0, help="end of the pull, fraction of the steps before the release")
    release_steps: int = param(20, min=0, help="last control steps with every finger force zero (the knot settles "
                                               "on its own before the end-of-episode tug)")

    def __post_init__(self):
        if not self.t_lift <= self.t_twist <= self.t_pull:
            raise ValueError("check_knots.constructed: t_lift <= t_twist <= t_pull is required")


@dataclass(frozen=True)
class LabelPullsParams:
    """The pulls that verify a positive case's label (``dexknot.evaluation.knot_validation.verify_knot``).

    Pull ``i`` is ``force_n[i]`` on each handle for ``seconds[i]``, ``elevation_deg[i]`` up from the
    outward direction, at ``fraction[i]`` of the handle's arc, on a copy of the case's last state.
    Each differs from the check's own tug (``knot.tug_*``) in one thing: the direction, the force, the
    duration or where it pulls, so the label does not repeat the check it grades. Measured
    (docs/knot_check.md, "The positives' labels"): the cases that family vouches for held 0-1 or
    4-7 of these 7 pulls, nothing between.
    """

    force_n: list[float] = param([0.5, 0.5, 1.0, 0.3, 0.5, 0.5, 0.5], min=0.0, help="force (N) on each handle")
    seconds: list[float] = param([1.0, 1.0, 1.0, 3.0, 3.0, 1.0, 1.0], min=0.0, help="duration of each pull (s)")
    elevation_deg: list[float] = param([30.0, 60.0, 45.0, 45.0, 45.0, 45.0, 45.0], min=-90.0, max=90.0,
                                       help="elevation of each pull above the outward direction (deg)")
    fraction: list[float] = param([0.5, 0.5, 0.5, 0.5, 0.5, 0.4, 0.6], min=0.0, max=1.0,
                                  help="arc fraction of the vertex each pull takes (0.5 = the apex)")
    quorum: float = param(0.5, min=0.0, max=1.0, help="a vouched positive is a knot when more than this fraction of "
                                                      "the pulls hold (0.5: a majority)")

    def __post_init__(self):
        lengths = {len(self.force_n), len(self.seconds), len(self.elevation_deg), len(self.fraction)}
        if len(lengths) != 1:
            raise ValueError("check_knots.label_pulls: force_n, seconds, elevation_deg and fraction must have one "
                             f"entry per pull (got lengths {len(self.force_n)}, {len(self.seconds)}, "
                             f"{len(self.elevation_deg)}, {len(self.fraction)})")


@dataclass(frozen=True)
class CheckKnotsParams:
    """The knot check's labelled validation suite (``check_knots`` stage, ``dexknot.evaluation.knot_validation``)."""

    families: list[str] = param(list(KNOT_CASE_FAMILIES), choices=KNOT_CASE_FAMILIES,
                                help="case families: the negatives (constructed_unwrapped: the constructed "
                                     "clasp's bight taken back out of the eye), and the positives expert and "
                                     "constructed")
    bag_set: str = param("demonstration", help="catalog set whose bags the cases take in turn")
    deformations: list[str] = param(list(DEFORMATION_LABELS), choices=DEFORMATION_LABELS,
                                    help="states of the negative cases")
    negatives_per_deformation: int = param(14, min=0, help="cases per scripted negative family and state")
    random_per_deformation: int = param(10, min=0, help="random-action cases per state")
    random_hold_steps: int = param(5, min=1, help="control steps each random joint target is held")
    steps: int = param(100, min=10, help="control steps of a negative case")
    positive_deformations: list[str] = param(["VC", "HC"], choices=DEFORMATION_LABELS,
                                             help="states of the expert cases (the demonstrated ones)")
    positives_per_deformation: int = param(15, min=0, help="expert cases per state")
    constructed_deformations: list[str] = param(list(DEFORMATION_LABELS), choices=DEFORMATION_LABELS,
                                                help="states of the constructed and constructed_unwrapped cases")
    constructed_per_deformation: int = param(6, min=0, help="constructed (and constructed_unwrapped) cases per state")
    constructed: ConstructedKnotParams = field(default_factory=ConstructedKnotParams)
    label_pulls: LabelPullsParams = field(default_factory=LabelPullsParams)
    sheet_cases: int = param(12, min=0, help="cases pictured on the contact sheet besides one per family")
    workers: int = param(0, min=0, help="parallel processes; 0 = one per core")
    ray_address: str = param("", help="where the independent episodes run: \"\" = workers local processes; "
                                      "local = a Ray cluster of workers CPUs for this run; auto / HOST:PORT / "
                                      "ray://HOST:10001 = a running Ray cluster (dexknot.core.parallel)")
    report: str = param("reports/knot_check.json", help="every case with its verdict and diagnostics")
    metrics: str = param("reports/metrics/knot_check.json", help="DVC metrics: confusion matrices per family")
    figure: str = param("reports/figures/knot_check.png", help="contact sheet of verdicts")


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

    methods: list[str] = param(["dexknot", "dp3", "dp", "oracle", "random"], choices=EVALUATION_METHODS,
                               help="policies to evaluate (trained ones read policy_dir/<method>; oracle = "
                                    "the scripted expert, random = uniform random joint targets)")
    catalog: str = param("configs/bags.yaml", help="bag catalog the seen and unseen bags are read from (= "
                                                 "synth.catalog; separate so that new bags are evaluated without "
                                                 "re-recording the videos)")
    seen_set: str = param("demonstration", help="catalog set of the seen bags (the demonstration bags)")
    unseen_set: str = param("evaluation", help="catalog set of the unseen (novel) bags")
    bags_per_set: int = param(1, min=0, help="first bags of each set evaluated; 0 = every bag (paper)")
    deformations: list[str] = param(["VC", "TF", "IF"], choices=DEFORMATION_LABELS,
                                    help="start states evaluated; paper: all five")
    trials: int = param(1, min=1, help="trials per (bag, state); paper: 3")
    steps: int = param(206, min=1, help="control steps per trial (robot.control_rate); = expert.steps, set from the "
                                        "expert's knot step (docs/knot_check.md)")
    keypoint_source: str = param("track", choices=KEYPOINT_SOURCES,
                                 help="DexKnot keypoints at run time: track (paper), reidentify (w/o TAP) or "
                                      "ground_truth (the simulator's true keypoints: a diagnosis of perception, "
                                      "never a result)")
    policy_dir: str = param("models/policy", help="trained policies, one folder per method (= policy.out_dir; a "
                                                  "separate input so that policies trained elsewhere can be scored)")
    temporal_ensemble: bool = param(False, help="average overlapping chunks (ACT) instead of executing the latest")
    workers: int = param(0, min=0, help="parallel trial processes; 0 = one per core")
    ray_address: str = param("", help="where the independent episodes run: \"\" = workers local processes; "
                                      "local = a Ray cluster of workers CPUs for this run; auto / HOST:PORT / "
                                      "ray://HOST:10001 = a running Ray cluster (dexknot.core.parallel)")
    rollout_size: list[int] = param([120, 160], min=16, max=1024, help="rollout GIF frame size [height, width] px")
    rollout_stride: int = param(4, min=1, help="rollout GIFs keep every n-th control step")
    report: str = param("reports/eval.json", help="per-trial results")
    tables_dir: str = param("reports/tables", help="seen.md, unseen.md (and ablation.md from the CLI)")
    plots_dir: str = param("reports/plots", help="data files of the DVC plots")
    figures_dir: str = param("reports/figures", help="static PNG plots and rollout GIF")
    metrics: str = param("reports/metrics/eval.json", help="success tables (DVC metrics)")


@dataclass(frozen=True)
class LearningCurveParams:
    """Closed-loop success of the EMA snapshots along training (``learning_curve`` stage, issue 18).

    Every snapshot of ``policy.snapshot_dir/<method>/`` runs the evaluation's trials (its loop, its
    ``evaluate.steps``, keypoint source, seeds and safety filter) on the seen bags' ``deformations``;
    the expert runs the same starts as the reference row (its success is the ceiling).
    """

    methods: list[str] = param(["dexknot"], choices=METHODS,
                               help="trained methods whose snapshots are scored (each must be in trained_methods); "
                                    "[] = the stage writes an empty curve")
    bags_per_set: int = param(0, min=0, help="first seen (demonstration) bags evaluated; 0 = all (the expert knots in "
                                             "bag04 least: 0 of its 6 curve trials there in the first run)")
    deformations: list[str] = param(["VC", "HC"], choices=DEFORMATION_LABELS,
                                    help="start states: the demonstrated ones")
    trials: int = param(2, min=1, help="trials per (bag, state) and snapshot; issue 18 asks 20 for a reading")
    workers: int = param(0, min=0, help="parallel trial processes; 0 = one per core")
    metrics: str = param("reports/metrics/learning_curve.json", help="success and val error per snapshot")
    figure: str = param("reports/figures/policy_learning_curve.png", help="success and val error against step")


@dataclass(frozen=True)
class DataScalingParams:
    """One policy's success against the number of demonstrations (``dexknot data-scaling``, no stage; issue 18).

    The expert demonstrates once, in ``expert``'s cells with the largest ``episodes_per_cell``; each
    level's demonstrations are what the ``expert`` stage would keep with ``episodes_per_bag_deformation``
    = that level and ``max_attempts_per_bag_deformation`` = ``ceil(attempts_per_episode x`` level``)``
    (attempts are seeded per cell and index, so the levels nest and the one matching ``expert`` is the
    pipeline's own set). Each level is preprocessed as ``demos``, trained as ``train_policy@<method>``
    and run on the learning curve's trials (seen bags, its deformations and trials), the expert on the
    same starts as the ceiling.
    """

    method: str = param("dexknot", choices=METHODS, help="the policy trained at every level")
    episodes_per_cell: list[int] = param([9, 25, 50], min=1,
                                         help="demonstrations kept per (bag, deformation) at each level, ascending "
                                              "(3 bags x VC/HC: 54 the paper's count, 150, 300)")
    attempts_per_episode: float = param(3.0, min=1.0, max=1000.0,
                                        help="expert attempts per kept demonstration at most (expert's 27 / 9)")
    equal_steps: bool = param(False, help="false: every level trains policy.train.epochs (compute grows with the "
                                          "data); true: epochs scaled down by demonstrations so every level "
                                          "trains about the smallest level's gradient steps")
    workers: int = param(0, min=0, help="parallel expert cells and trial processes; 0 = one per core")
    work_dir: str = param("data/data_scaling", help="the expert's episodes and one folder per level: its "
                                                    "demonstrations (links), replay store, policy")
    metrics: str = param("reports/metrics/data_scaling.json", help="demonstrations, training and success per level")
    table: str = param("reports/tables/data_scaling.md", help="the data-scaling table (Markdown)")
    figure: str = param("reports/figures/data_scaling.png", help="success against demonstrations, the expert's line")

    def __post_init__(self) -> None:
        levels = list(self.episodes_per_cell)
        if not levels or levels != sorted(set(levels)):
            raise ValueError(f"data_scaling.episodes_per_cell: expected distinct levels in ascending order, got "
                             f"{levels}")


@dataclass(frozen=True)
class RobotClientParams:
    """The robot client example: one simulated episode driven through a running ``dexknot serve``.

    No stage reads them; ``dexknot robot-client --sim`` does (its flags override them). The
    start state and the policy's seed are the ``evaluate`` trial ``trial`` of (``bag_id``,
    ``deformation``), so the run repeats that in-process trial. It connects to the runtime's
    ``deploy.server.port`` and keeps ``robot.control_rate`` (``--port``, ``--rate``, ``--fast`` override).
    """

    host: str = param("127.0.0.1", help="the runtime's address (dexknot serve); separate from "
                                        "deploy.server.host, the bind address, which may be 0.0.0.0")
    steps: int = param(206, min=1, help="control steps of the episode (it ends earlier at instability); "
                                        "separate from evaluate.steps so that a quick check can run fewer")
    bag_id: str = param("bag04", help="catalog bag of the episode (evaluate.catalog)")
    deformation: str = param("VC", choices=DEFORMATION_LABELS, help="start-state deformation of the episode")
    trial: int = param(0, min=0, help="evaluation trial index: the start state and the policy's seed")
    result: str = param("reports/robot_client.json", help="the episode's JSON result")

