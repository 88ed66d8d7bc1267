"""One expert demonstration episode in the robot world: control at 10 Hz, head RGB-D, staged knot check.

:func:`run_expert_episode` builds the world for a (bag, deformation) start state, runs the
:class:`dexknot.sim.expert.ScriptedExpert` for ``synth.demos.steps`` control steps and
returns the recording in the layout of :mod:`dexknot.io.demo_episode` plus the knot
check's result. At step t the recorded ``qpos`` and images are observed *before* the
command ``action[t]`` is applied (ALOHA convention); the knot check sees the state after
each step's physics. Nothing here writes files.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexknot.config import KnotParams, RobotParams, SynthParams
from dexknot.io.demo_episode import DemoEpisode, DemoEpisodeMeta
from dexknot.robot.joints import JOINT_LIMITS, SIDES
from dexknot.sim.camera import HeadCamera, camera_to_base, intrinsics_of
from dexknot.sim.catalog import BagSpec
from dexknot.sim.depth_noise import apply_depth_noise, to_depth_units
from dexknot.sim.expert import ScriptedExpert
from dexknot.sim.grasp import pinch_closure
from dexknot.sim.keypoints import keypoints_from_handles
from dexknot.sim.knot_check import KnotObservation, KnotResult, StagedKnotCheck
from dexknot.sim.manual_video import DEPTH_SCALE
from dexknot.sim.robot_world import RobotWorld, build_robot_world

SOURCE = "synthetic:dexknot.sim.expert"
FINGER_LOOP_POINTS = ("index_proximal", "index_distal", "index_tip", "thumb_tip", "thumb_distal", "thumb_proximal")


@dataclass
class ExpertEpisode:
    """A simulated episode: the recording (images empty when not rendered), the knot result, diagnostics."""

    episode: DemoEpisode
    knot: KnotResult
    unstable: str | None
    max_ik_error: float  # largest pinch-to-waypoint distance after a control step (m)


def knot_observation(world: RobotWorld, command: np.ndarray, robot: RobotParams) -> KnotObservation:
    """The knot check's view of the current state (true handle vertices and finger geometry)."""
    data = world.data
    loops, tips, closed = {}, {}, {}
    for side in SIDES:
        points = []
        for name in FINGER_LOOP_POINTS:
            if name.endswith("_tip"):
                points.append(data.site(f"{side}_{name}").xpos.copy())
            else:
                points.append(data.body(f"{side}_{name}").xpos.copy())
        loops[side] = np.asarray(points)
        tips[side] = np.asarray([points[2], points[3]])
        closed[side] = pinch_closure(command, side) >= robot.grasp_close
    handles = {h: world.vertices(h) for h in ("left", "right")}
    rim = float(0.5 * (handles["left"][0, 2] + handles["right"][0, 2]))
    return KnotObservation(handles=handles, finger_loops=loops, fingertips=tips, closed=closed,
                           stretch=world.stretch(), rim_height=rim)


def run_expert_episode(bag: BagSpec, deformation: str, synth: SynthParams, robot: RobotParams, knot: KnotParams,
                       seed: np.random.SeedSequence, render: bool = True) -> ExpertEpisode:
    """Simulate one expert episode from a sampled start state of ``deformation``.

    Returns the episode (``success`` = the staged knot check reached S4 and the physics stayed
    stable); ``unstable`` names the first instability (NaN, dof speed above
    ``synth.physics.max_velocity``, handle stretch above ``synth.demos.abort_stretch``), after which
    the episode stops early (its arrays then have fewer than ``steps`` rows).
    """
    demos = synth.demos
    rng = np.random.default_rng(seed)
    world_rng, expert_rng, noise_rng = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(3))
    world = build_robot_world(bag, deformation, synth, robot, world_rng)
    m, d = world.model, world.data
    expert = ScriptedExpert(world, demos.expert, demos.steps, expert_rng)
    check = StagedKnotCheck(knot)
    substeps = max(1, int(round(1.0 / (demos.fps * synth.physics.timestep))))
    camera = HeadCamera(m, "head", synth.world.zfar) if render else None
    qpos, actions, rgbs, depths, keypoints = [], [], [], [], []
    unstable = None
    max_ik = 0.0
    previous_vertices = _handle_vertices(world)
    try:
        intr = camera.intrinsics if camera else None
        cam_to_base = camera_to_base(d, "head")
        for step in range(demos.steps):
            # MuJoCo joint limits are soft (a few mrad of penetration); an encoder reports within range.
            qpos.append(np.clip(world.robot.qpos(d), JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]))
            keypoints.append(keypoints_from_handles(world.vertices("left"), world.vertices("right")))
            if camera is not None:
                frame = camera.render(d)
                rgbs.append(frame.rgb)
                noisy = (apply_depth_noise(frame.depth, intr.fx, synth.depth_noise, noise_rng)
                         if synth.depth_noise.enabled else frame.depth)
                depths.append(to_depth_units(noisy, DEPTH_SCALE))
            command = expert.command(step)
            actions.append(command)
            world.robot.set_ctrl(d, command)
            for _ in range(substeps):
                mujoco.mj_step(m, d)
            mujoco.mj_forward(m, d)
            for side in SIDES:
                max_ik = max(max_ik, float(np.linalg.norm(d.site(f"{side}_pinch").xpos - expert.target(side))))
            world.grasps.update(d, command)
            unstable = _instability(world, synth, previous_vertices, substeps * synth.physics.timestep)
            if unstable is not None:
                break
            previous_vertices = _handle_vertices(world)
            check.update(knot_observation(world, command, robot))
    finally:
        if camera is not None:
            camera.close()
    if camera is None:
        intr = intrinsics_of(m, "head")
    n = len(actions)
    height, width = intr.height, intr.width
    success = unstable is None and check.result.success
    meta = DemoEpisodeMeta(bag_id=bag.bag_id, deformation=deformation, success=bool(success), fps=float(demos.fps),
                           intrinsics=intr, depth_scale=DEPTH_SCALE, camera_to_base=cam_to_base, source=SOURCE)
    episode = DemoEpisode(
        meta=meta, qpos=np.asarray(qpos[:n]), action=np.asarray(actions),
        head_rgb=np.asarray(rgbs[:n], dtype=np.uint8) if rgbs else np.zeros((0, height, width, 3), np.uint8),
        head_depth=np.asarray(depths[:n], dtype=np.uint16) if depths else np.zeros((0, height, width), np.uint16),
        timestamps=np.arange(n, dtype=np.float64) / demos.fps, keypoints_3d_gt=np.asarray(keypoints[:n]))
    return ExpertEpisode(episode=episode, knot=check.result, unstable=unstable, max_ik_error=max_ik)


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
    if stretch > synth.demos.abort_stretch:
        return f"handle stretch {stretch:.3f} > {synth.demos.abort_stretch}"
    return None
