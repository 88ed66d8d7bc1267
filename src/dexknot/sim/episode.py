"""Episodes in the robot world: control at 10 Hz, head RGB-D, the knot check (staged diagnostics and the tug).

:func:`simulate_episode` is the episode loop shared by the expert demonstrations and the
closed-loop evaluation (:mod:`dexknot.evaluation.closed_loop`): world building, stepping,
instability checks and the knot check, with a :class:`Commander` choosing each command.
:func:`run_expert_episode` builds the world for a (bag, deformation) start state, runs the
:class:`dexknot.sim.expert.ScriptedExpert` for ``expert.steps`` control steps and
returns the recording in the layout of :mod:`dexknot.io.demo_episode` plus the knot
check's result. At step t the recorded ``qpos`` and images are observed *before* the
command ``action[t]`` is applied (ALOHA convention); the knot check sees the state after
each step's physics. Nothing here writes files.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import mujoco
import numpy as np

from dexknot.config import ExpertParams, ExpertScriptParams, KnotParams, RobotParams, SynthParams
from dexknot.core.joints import JOINT_LIMITS, SIDES
from dexknot.io.demo_episode import DemoEpisode, DemoEpisodeMeta
from dexknot.sim.camera import HeadCamera, camera_to_base, intrinsics_of
from dexknot.sim.catalog import BagSpec
from dexknot.sim.depth_noise import apply_depth_noise, to_depth_units
from dexknot.sim.expert import ScriptedExpert
from dexknot.sim.grasp import GraspEvent
from dexknot.sim.keypoints import keypoints_from_handles
from dexknot.sim.knot_check import KnotObservation, KnotResult, StagedKnotCheck
from dexknot.sim.knot_tug import TugResult, flex_vertex_rows, pull_apart, tug_test
from dexknot.sim.manual_video import DEPTH_SCALE
from dexknot.sim.robot_world import RobotWorld, build_robot_world

SOURCE = "synthetic:dexknot.sim.expert"
FINGERTIPS = ("index_tip", "thumb_tip")
# Where an episode's time goes (SimulatedEpisode.phase_seconds): world building and settling, head
# rendering, depth noise, the commander (perception and policy), physics (control period, grasp
# welds, instability test), the knot check's staged predicates, its tugs (on claims and at the end).
PHASES = ("world", "render", "depth_noise", "commander", "physics", "knot_check", "tug")


@dataclass
class ExpertEpisode:
    """A simulated episode: the recording (images empty when not rendered), the knot result, diagnostics."""

    episode: DemoEpisode
    knot: KnotResult
    unstable: str | None
    max_ik_error: float  # largest pinch-to-waypoint distance after a control step (m)
    start_rejections: int = 0  # start states drawn and refused (not untied) before this one


def knot_observation(world: RobotWorld, motion: np.ndarray | None = None) -> KnotObservation:
    """The knot check's view of the current state (true handle vertices, fingertips, grasp welds) and of the
    handles' ``motion`` over the control step that led to it (see :class:`KnotObservation`)."""
    data = world.data
    tips = {side: np.asarray([data.site(f"{side}_{name}").xpos.copy() for name in FINGERTIPS]) for side in SIDES}
    handles = {h: world.vertices(h) for h in ("left", "right")}
    held = {side: (None if grasp is None else (grasp.handle, grasp.vertex)) for side, grasp in world.grasps.held.items()}
    return KnotObservation(handles=handles, fingertips=tips, held=held, stretch=world.stretch(), motion=motion)


def handle_vertex_index(world: RobotWorld) -> np.ndarray:
    """(2, N) rows of ``data.flexvert_xpos`` holding the left and the right handle's vertices, outer pin first."""
    rows = [flex_vertex_rows(world.model, handle) for handle in ("left", "right")]
    return np.stack([np.arange(r.start, r.stop) for r in rows])


def _hand_equalities(world: RobotWorld) -> list[int]:
    """The equality ids by which the hands hold the handles (a tug turns them off on its copy)."""
    return [int(world.grasps.eq[side]) for side in SIDES]


def tug_world(world: RobotWorld, knot: KnotParams, out: mujoco.MjData | None = None) -> TugResult:
    """The knot check's tug (:func:`dexknot.sim.knot_tug.tug_test`) on a copy of the world's current state
    (into ``out`` if given)."""
    return tug_test(world.model, world.data, world.rest_length, world.pose.rotation(), _hand_equalities(world),
                    knot, out)


def pull_world(world: RobotWorld, knot: KnotParams, force: float, seconds: float) -> TugResult:
    """One pull (:func:`dexknot.sim.knot_tug.pull_apart`: hands released, handles pulled apart with ``force`` N
    for ``seconds``, in ``knot``'s direction and at its vertex) on a copy of the world's current state."""
    return pull_apart(world.model, world.data, world.rest_length, world.pose.rotation(), _hand_equalities(world),
                      knot, force, seconds)


@dataclass(frozen=True)
class StepObservation:
    """What a commander sees at one control step, before its command is applied.

    ``qpos`` (26,) float64 rad, clipped to the joint limits (as an encoder reports);
    ``keypoints_gt`` (10, 3) float64 metres, base frame (true handle state, for errors and
    the oracle); ``rgb`` (H, W, 3) uint8 and ``depth`` (H, W) uint16 depth units of the head
    camera, or None when the episode is not rendered.
    """

    step: int
    qpos: np.ndarray
    keypoints_gt: np.ndarray
    rgb: np.ndarray | None
    depth: np.ndarray | None


@dataclass(frozen=True)
class HeadCameraInfo:
    """The head camera as perception needs it: intrinsics, metres per depth unit, camera-to-base (4, 4)."""

    intrinsics: Any
    depth_scale: float
    camera_to_base: np.ndarray


class Commander(Protocol):
    """Produces the (26,) joint command of each step from its observation (expert, policy, random)."""

    def command(self, observation: StepObservation) -> np.ndarray: ...

    def after_step(self, world: RobotWorld) -> None: ...


# A commander may also define ``before_substep(world, substep)``: called before each physics substep of the
# control step (substep 0..S-1), for forces that act at the physics rate (the ideal hands of
# dexknot.evaluation.constructed_knot: a spring-damper held for a whole 100 ms control period is unstable).


# (settled world, the episode's commander generator, head camera) -> commander
CommanderFactory = Callable[[RobotWorld, np.random.Generator, HeadCameraInfo], Commander]


@dataclass
class SimulatedEpisode:
    """The raw arrays of one simulated episode (leading axis: executed steps) and its outcome."""

    qpos: np.ndarray
    action: np.ndarray
    rgb: list[np.ndarray]
    depth: list[np.ndarray]
    keypoints_gt: np.ndarray
    camera: HeadCameraInfo
    knot: KnotResult
    unstable: str | None
    commander: Commander
    start_rejections: int = 0
    grasp_events: list[GraspEvent] = field(default_factory=list)  # the hands' welds, releases and misses, in order
    phase_seconds: dict[str, float] = field(default_factory=dict)  # wall seconds per PHASES entry
    phase_cpu_seconds: dict[str, float] = field(default_factory=dict)  # CPU seconds (all threads) per entry


def simulate_episode(bag: BagSpec, deformation: str, synth: SynthParams, robot: RobotParams, knot: KnotParams,
                     seed: np.random.SeedSequence, make_commander: CommanderFactory, steps: int,
                     render: bool = True, record_images: bool = True) -> SimulatedEpisode:
    """Build the world for a sampled start state of ``deformation`` and run ``steps`` control steps.

    At each step the commander sees the observation, its command is applied for one control
    period (``robot.control_rate``), the physics is checked for instability (NaN, handle vertex
    speed above ``synth.physics.max_velocity``, handle stretch above ``synth.physics.abort_stretch``,
    a rope passing through a rope, a pin or the bag: the episode then stops) and the knot check
    sees the new state; while it claims a knot it tugs a copy every ``knot.tug_every`` steps, and it
    tugs the last state (success = that tug held: S4, from the first step of the held run that
    lasts to the end). The start state is untied (:func:`dexknot.sim.robot_world.build_robot_world`).
    ``record_images`` keeps every rendered frame in the result (the evaluation only passes them
    on). The result's ``phase_seconds`` and ``phase_cpu_seconds`` say
    where the wall and the process's CPU time (renderer threads included) went (:data:`PHASES`).
    """
    seconds, cpu_seconds = dict.fromkeys(PHASES, 0.0), dict.fromkeys(PHASES, 0.0)
    clock, cpu_clock = time.perf_counter(), time.process_time()

    def lap(phase: str) -> None:
        nonlocal clock, cpu_clock
        now, cpu_now = time.perf_counter(), time.process_time()
        seconds[phase] += now - clock
        cpu_seconds[phase] += cpu_now - cpu_clock
        clock, cpu_clock = now, cpu_now

    rng = np.random.default_rng(seed)
    world_rng, commander_rng, noise_rng = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(3))
    world = build_robot_world(bag, deformation, synth, robot, knot, world_rng)
    m, d = world.model, world.data
    camera_info = HeadCameraInfo(intrinsics_of(m, "head"), DEPTH_SCALE, camera_to_base(d, "head"))
    commander = make_commander(world, commander_rng, camera_info)
    check = StagedKnotCheck(knot)
    substeps = max(1, int(round(1.0 / (robot.control_rate * synth.physics.timestep))))
    camera = HeadCamera(m, "head", synth.world.zfar) if render else None
    qpos, actions, rgbs, depths, keypoints = [], [], [], [], []
    unstable = None
    previous_vertices = _handle_vertices(world)
    vertex_rows = handle_vertex_index(world)
    motion = np.empty((substeps + 1, *vertex_rows.shape, 3))  # (S + 1, 2, N, 3), reused every step
    before_substep = getattr(commander, "before_substep", None)
    lap("world")
    try:
        for step in range(steps):
            # MuJoCo joint limits are soft (a few mrad of penetration); an encoder reports within range.
            qpos.append(np.clip(world.robot.qpos(d), JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]))
            keypoints.append(keypoints_from_handles(world.vertices("left"), world.vertices("right")))
            rgb = depth = None
            if camera is not None:
                # The segmentation pass is not needed here: one lit pass gives RGB and depth.
                frame = camera.render(d, labels=False)
                rgb = frame.rgb
                lap("render")
                noisy = (apply_depth_noise(frame.depth, camera.intrinsics.fx, synth.depth_noise, noise_rng)
                         if synth.depth_noise.enabled else frame.depth)
                depth = to_depth_units(noisy, DEPTH_SCALE)
                if record_images:
                    rgbs.append(rgb)
                    depths.append(depth)
                lap("depth_noise")
            command = commander.command(StepObservation(step, qpos[-1], keypoints[-1], rgb, depth))
            actions.append(command)
            lap("commander")
            world.robot.set_ctrl(d, command)
            # mj_step's positions stage runs before its integration: after substep k the vertices are those
            # of instant k - 1, and the mj_forward after the loop gives the last instant.
            for k in range(substeps):
                if before_substep is not None:
                    before_substep(world, k)
                mujoco.mj_step(m, d)
                motion[k] = d.flexvert_xpos[vertex_rows]
            mujoco.mj_forward(m, d)
            motion[substeps] = d.flexvert_xpos[vertex_rows]
            commander.after_step(world)
            world.grasps.update(d, command, step)
            unstable = _instability(world, synth, previous_vertices, substeps * synth.physics.timestep)
            lap("physics")
            if unstable is not None:
                break
            previous_vertices = _handle_vertices(world)
            check.update(knot_observation(world, motion))
            lap("knot_check")
            if check.result.passage is not None:
                unstable = check.result.passage
                break
            if check.tug_due():
                check.record_tug(tug_world(world, knot))
                lap("tug")
        if unstable is None and actions:
            check.finish(None if check.tugged_last_step else tug_world(world, knot))
    finally:
        if camera is not None:
            camera.close()
    lap("tug")
    n = len(actions)
    return SimulatedEpisode(qpos=np.asarray(qpos[:n]), action=np.asarray(actions), rgb=rgbs[:n], depth=depths[:n],
                            keypoints_gt=np.asarray(keypoints[:n]), camera=camera_info, knot=check.result,
                            unstable=unstable, commander=commander, start_rejections=world.start_rejections,
                            grasp_events=list(world.grasps.events),
                            phase_seconds={k: round(v, 4) for k, v in seconds.items()},
                            phase_cpu_seconds={k: round(v, 4) for k, v in cpu_seconds.items()})


class ExpertCommander:
    """The scripted expert as a :class:`Commander` (reads the true state; records its IK error)."""

    def __init__(self, world: RobotWorld, params: ExpertScriptParams, steps: int, rng: np.random.Generator):
        self.expert = ScriptedExpert(world, params, steps, rng)
        self.max_ik_error = 0.0

    def command(self, observation: StepObservation) -> np.ndarray:
        return self.expert.command(observation.step)

    def after_step(self, world: RobotWorld) -> None:
        for side in SIDES:
            error = float(np.linalg.norm(world.data.site(f"{side}_pinch").xpos - self.expert.target(side)))
            self.max_ik_error = max(self.max_ik_error, error)


def expert_commander(params: ExpertScriptParams, steps: int) -> CommanderFactory:
    """A factory of :class:`ExpertCommander` for :func:`simulate_episode`."""
    return lambda world, rng, camera: ExpertCommander(world, params, steps, rng)


def run_expert_episode(bag: BagSpec, deformation: str, synth: SynthParams, expert: ExpertParams, robot: RobotParams,
                       knot: KnotParams, seed: np.random.SeedSequence, render: bool = True) -> ExpertEpisode:
    """Simulate one expert episode from a sampled start state of ``deformation``.

    Returns the episode (``success`` = the knot held under the tug and the physics stayed
    stable); ``unstable`` names the first instability (see :func:`simulate_episode`), after which
    the episode stops early (its arrays then have fewer than ``steps`` rows).
    """
    run = simulate_episode(bag, deformation, synth, robot, knot, seed, expert_commander(expert.script, expert.steps),
                           expert.steps, render=render)
    intr, n = run.camera.intrinsics, len(run.action)
    height, width = intr.height, intr.width
    success = run.unstable is None and run.knot.success
    meta = DemoEpisodeMeta(bag_id=bag.bag_id, deformation=deformation, success=bool(success), fps=float(robot.control_rate),
                           intrinsics=intr, depth_scale=DEPTH_SCALE, camera_to_base=run.camera.camera_to_base,
                           source=SOURCE)
    episode = DemoEpisode(
        meta=meta, qpos=run.qpos, action=run.action,
        head_rgb=np.asarray(run.rgb, dtype=np.uint8) if run.rgb else np.zeros((0, height, width, 3), np.uint8),
        head_depth=(np.asarray(run.depth, dtype=np.uint16) if run.depth
                    else np.zeros((0, height, width), np.uint16)),
        timestamps=np.arange(n, dtype=np.float64) / robot.control_rate, keypoints_3d_gt=run.keypoints_gt)
    return ExpertEpisode(episode=episode, knot=run.knot, unstable=run.unstable,
                         max_ik_error=run.commander.max_ik_error, start_rejections=run.start_rejections)


def _handle_vertices(world: RobotWorld) -> np.ndarray:
    return np.concatenate([world.vertices(h) for h in ("left", "right")])


def _instability(world: RobotWorld, synth: SynthParams, previous_vertices: np.ndarray, dt: float) -> str | None:
    """Why the physics is unstable, or None: NaN, a handle vertex faster than ``max_velocity``, over-stretch.

    Vertex speed is measured over the control step: the rods' twist dofs spin fast under finger
    contact without anything going wrong, so joint speeds are not a useful test here.
    """
    d = world.data
    if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
        return "NaN in the state"
    speed = float(np.linalg.norm(_handle_vertices(world) - previous_vertices, axis=1).max() / dt)
    if speed > synth.physics.max_velocity:
        return f"handle vertex speed {speed:.3g} m/s > {synth.physics.max_velocity}"
    stretch = float(np.abs(world.stretch()).max())
    if stretch > synth.physics.abort_stretch:
        return f"handle stretch {stretch:.3f} > {synth.physics.abort_stretch}"
    return None
