"""The bag world with the dual-arm robot: built, settled and ready to step at 10 Hz control.

:func:`build_robot_world` samples a deformation state and bag pose (the same samplers as
the manual-deformation videos), composes :func:`dexknot.sim.bag_model.build_world_spec`
(without the person's mocap hands) with :func:`dexknot.robot.model.add_robot`,
puts the arms at their home posture and lets the handles settle.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexknot.config import KnotParams, RobotParams, SynthParams
from dexknot.core.errors import DexKnotError
from dexknot.core.joints import ARM_JOINTS, SIDES
from dexknot.robot.model import RobotHandles, add_robot, calibrate_pinch, home_posture
from dexknot.sim.bag_model import HANDLES, BagPose, build_world_spec
from dexknot.sim.catalog import BagSpec
from dexknot.sim.deformation import DeformationSample, handle_curves, sample_deformation
from dexknot.sim.grasp import GraspController
from dexknot.sim.ik import ArmIK
from dexknot.sim.knot_tug import flex_vertices, untied_violation
from dexknot.sim.manual_video import sample_pose


@dataclass
class RobotWorld:
    """A compiled, settled robot world.

    Attributes:
        model, data: MuJoCo model and state.
        robot: joint/actuator index maps in the 26-D order.
        grasps: the pinch-weld controller.
        ik: per side, IK of the ``pinch`` site.
        sample, pose: the deformation state and bag placement drawn.
        rest_length: per handle, rest arc length (m).
        start_rejections: start states drawn and refused as not untied before this one.
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    robot: RobotHandles
    grasps: GraspController
    ik: dict[str, ArmIK]
    sample: DeformationSample
    pose: BagPose
    rest_length: dict[str, float]
    start_rejections: int = 0

    def vertices(self, handle: str) -> np.ndarray:
        """(N, 3) world positions of a handle's vertices, outer pin first (m)."""
        return flex_vertices(self.model, self.data, handle)

    def site(self, side: str, name: str) -> np.ndarray:
        return self.data.site(f"{side}_{name}").xpos.copy()

    def stretch(self) -> np.ndarray:
        """(2,) relative length change of the left and right handle."""
        return np.array([np.linalg.norm(np.diff(self.vertices(h), axis=0), axis=1).sum() / self.rest_length[h] - 1.0
                         for h in HANDLES])


class StartStateError(DexKnotError, RuntimeError):
    """No untied start state was drawn within ``synth.start.max_resamples`` redraws."""


def build_robot_world(bag: BagSpec, deformation: str, synth: SynthParams, robot: RobotParams, knot: KnotParams,
                      rng: np.random.Generator) -> RobotWorld:
    """Sample an untied start state of ``deformation`` for ``bag`` and build the robot world around it.

    The arms start at ``robot.home_posture`` with open hands, held by their servos while the
    handles settle for ``synth.physics.settle_time``. A settled start that is not untied and
    physical (:func:`dexknot.sim.knot_tug.untied_violation`) is redrawn from the same generator,
    so a start that passes the first time is the same as without the check; the redraws are
    counted in ``start_rejections``.

    Raises:
        StartStateError: ``synth.start.max_resamples`` redraws all failed.
    """
    reasons = []
    for rejections in range(synth.start.max_resamples + 1):
        world = _settled_world(bag, deformation, synth, robot, rng)
        reason = untied_violation(world.model, world.data, knot, synth.start)
        if reason is None:
            world.start_rejections = rejections
            return world
        reasons.append(reason)
    raise StartStateError(f"{bag.bag_id} {deformation}: no untied start in {len(reasons)} draws "
                          f"(synth.start.max_resamples = {synth.start.max_resamples}); last: {reasons[-1]}")


def _settled_world(bag: BagSpec, deformation: str, synth: SynthParams, robot: RobotParams,
                   rng: np.random.Generator) -> RobotWorld:
    """One draw of a start state, built and settled (not yet checked)."""
    phys = synth.physics
    sample = sample_deformation(synth.deformation, deformation, rng)
    curves = handle_curves(bag, sample, phys.n_segments, phys.rim_clearance)
    pose = sample_pose(synth, rng)
    spec = build_world_spec(bag, curves, sample.section, pose, phys, synth.world, synth.hand,
                            synth.width, synth.height, with_hands=False)
    add_robot(spec, robot)
    model = spec.compile()
    calibrate_pinch(model, robot)
    data = mujoco.MjData(model)
    handles = RobotHandles(model)
    q_home = home_posture(robot)
    handles.set_qpos(data, q_home)
    handles.set_ctrl(data, q_home)
    mujoco.mj_forward(model, data)
    iks = {side: ArmIK(model, [f"{side}_arm_{j}" for j in ARM_JOINTS], f"{side}_pinch", robot) for side in SIDES}
    world = RobotWorld(model=model, data=data, robot=handles, grasps=GraspController(model, robot), ik=iks,
                       sample=sample, pose=pose, rest_length={})
    world.rest_length = {h: float(np.linalg.norm(np.diff(world.vertices(h), axis=0), axis=1).sum()) for h in HANDLES}
    for _ in range(int(round(phys.settle_time / phys.timestep))):
        mujoco.mj_step(model, data)
    return world
