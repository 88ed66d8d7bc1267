"""The dual-arm robot model: DH forward kinematics, IK reach, joint order, pinch grasps."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from dexknot.config import KnotParams, RobotParams, SynthParams
from dexknot.core.joints import ARM_JOINTS, ARM_LIMITS, JOINT_NAMES, N_JOINTS, joint_slice
from dexknot.robot.model import dh_forward, hand_command, home_posture, pinch_closure
from dexknot.sim.grasp import Grasp, GraspController, GraspEvent
from dexknot.sim.robot_world import build_robot_world
from tests.conftest import CATALOG


@pytest.fixture(scope="module")
def world(catalog):
    return build_robot_world(catalog.bags["bag01"], "VC", SynthParams(catalog=str(CATALOG)), RobotParams(), KnotParams(),
                             np.random.default_rng(3))


def test_actuators_and_joints_follow_the_26_d_order(world) -> None:
    m = world.model
    assert [m.actuator(int(i)).name for i in world.robot.actuator] == list(JOINT_NAMES)
    assert [m.joint(int(i)).name for i in world.robot.joint_id] == list(JOINT_NAMES)
    assert len(world.robot.actuator) == N_JOINTS


@pytest.mark.parametrize("side", ["left", "right"])
def test_flange_matches_the_dh_table_at_random_angles(world, side) -> None:
    m = world.model
    data = mujoco.MjData(m)
    rng = np.random.default_rng(11)
    base = m.body(f"{side}_base").id
    for _ in range(20):
        q = np.zeros(N_JOINTS)
        q[joint_slice(side, "arm")] = rng.uniform(ARM_LIMITS[:, 0], ARM_LIMITS[:, 1])
        world.robot.set_qpos(data, q)
        mujoco.mj_kinematics(m, data)
        rot_base = data.xmat[base].reshape(3, 3)
        flange = data.site(f"{side}_flange")
        local_pos = rot_base.T @ (flange.xpos - data.xpos[base])
        local_rot = rot_base.T @ flange.xmat.reshape(3, 3)
        expected = dh_forward(q[joint_slice(side, "arm")])
        assert np.abs(local_pos - expected[:3, 3]).max() < 1e-4  # sub-mm (0.1 mm)
        assert np.abs(local_rot - expected[:3, :3]).max() < 1e-6


def test_dh_forward_at_zero_is_the_stacked_link_lengths() -> None:
    pose = dh_forward(np.zeros(7))
    np.testing.assert_allclose(pose[:3, 3], [0.0, 0.0, 0.2405 + 0.256 + 0.21 + 0.1725], atol=1e-12)


@pytest.mark.parametrize("side", ["left", "right"])
def test_ik_reaches_targets_in_the_workspace(world, side) -> None:
    ik = world.ik[side]
    rng = np.random.default_rng(5)
    q_home = home_posture(RobotParams())[joint_slice(side, "arm")]
    errors = []
    for _ in range(30):
        target = rng.uniform([0.45, -0.2, 0.95], [0.75, 0.2, 1.25])
        result = ik.solve(target, None, q_home, world.data.qpos)
        errors.append(result.position_error)
        assert np.all(result.q >= ARM_LIMITS[:, 0]) and np.all(result.q <= ARM_LIMITS[:, 1])
    assert max(errors) < 1e-3


def test_ik_reaches_a_pose_with_orientation(world) -> None:
    ik = world.ik["right"]
    q_home = home_posture(RobotParams())[joint_slice("right", "arm")]
    pos0, rot0 = ik.forward(q_home)
    target = pos0 + np.array([0.05, 0.03, -0.04])
    result = ik.solve(target, rot0, q_home, world.data.qpos)
    assert result.position_error < 1e-3 and result.rotation_error < 0.02


def test_pinch_closure_is_the_smaller_of_index_and_thumb_flex() -> None:
    command = np.zeros(N_JOINTS)
    hand = joint_slice("right", "hand")
    command[hand] = hand_command(1.0)
    assert pinch_closure(command, "right") == pytest.approx(1.0)
    command[hand.start + 2] *= 0.5  # index half way
    assert pinch_closure(command, "right") == pytest.approx(0.5)
    assert pinch_closure(command, "left") == 0.0


def test_weld_grasp_moves_the_vertex_with_the_palm_without_a_jump(catalog) -> None:
    world = build_robot_world(catalog.bags["bag01"], "VC", SynthParams(catalog=str(CATALOG)), RobotParams(), KnotParams(),
                              np.random.default_rng(5))
    m, d = world.model, world.data
    grasp = Grasp("right", 12)
    body = m.body("handle_right_12").id
    palm = m.body("right_palm").id
    mujoco.mj_forward(m, d)
    before = d.xpos[body].copy()
    offset = d.xmat[palm].reshape(3, 3).T @ (d.xpos[body] - d.xpos[palm])
    world.grasps.attach(d, "right", grasp)
    mujoco.mj_step(m, d)
    # No jump when the weld activates: the vertex stays where it was (it was at rest).
    assert np.linalg.norm(d.xpos[body] - before) < 1e-3
    arm = joint_slice("right", "arm")
    command = world.robot.qpos(d)
    # Lift the palm 3 cm (IK of the pinch site); the handle stays slack.
    lifted = world.ik["right"].solve(d.site("right_pinch").xpos + np.array([0.0, 0.0, 0.03]), None,
                                     command[arm], d.qpos)
    command[arm] = lifted.q
    world.robot.set_ctrl(d, command)
    errors = []
    for _ in range(400):
        mujoco.mj_step(m, d)
        expected = d.xpos[palm] + d.xmat[palm].reshape(3, 3) @ offset
        errors.append(np.linalg.norm(d.xpos[body] - expected))
    assert np.linalg.norm(d.xpos[body] - before) > 0.02  # the vertex was carried
    # It followed the palm: ~2 mm while the arm accelerates, ~1 mm once it holds still (handle weight).
    assert max(errors) < 2.5e-3 and errors[-1] < 1.5e-3
    world.grasps.release(d, "right")
    assert d.eq_active[world.grasps.eq["right"]] == 0


def test_intended_handle_grasp_takes_that_handle_even_when_the_other_is_nearer(world) -> None:
    m, d = world.model, world.data
    mujoco.mj_forward(m, d)
    side = "left"
    nearest, nearest_dist = world.grasps.nearest_vertex(d, side)
    other = "right" if nearest.handle == "left" else "left"
    intended, intended_dist = world.grasps.nearest_vertex(d, side, other)
    assert intended.handle == other and intended_dist > nearest_dist  # the other handle really is farther
    # A controller whose radius reaches both handles: without an intent the nearer one is pinched...
    params = dataclasses.replace(RobotParams(), grasp_radius=intended_dist + 0.01)
    command = np.zeros(N_JOINTS)
    command[joint_slice(side, "hand")] = hand_command(1.0)
    plain = GraspController(m, params)
    plain.update(d, command, 0)
    assert plain.held[side] == nearest
    plain.release(d, side)
    # ...with one, the closing pinch takes the nearest vertex of the intended handle.
    chooser = GraspController(m, params)
    chooser.intend(side, other)
    chooser.update(d, command, 0)
    assert chooser.held[side] == intended
    chooser.release(d, side)
    with pytest.raises(ValueError, match="unknown handle"):
        chooser.intend(side, "middle")


def test_the_grasp_log_names_each_weld_release_and_empty_pinch_once(world) -> None:
    m, d = world.model, world.data
    mujoco.mj_forward(m, d)
    side = "left"
    nearest, nearest_dist = world.grasps.nearest_vertex(d, side)
    closed, opened = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
    closed[joint_slice(side, "hand")] = hand_command(1.0)
    reaching = GraspController(m, dataclasses.replace(RobotParams(), grasp_radius=nearest_dist + 0.01))
    for step, command in enumerate((closed, closed, opened)):
        reaching.update(d, command, step)
    assert reaching.events == [GraspEvent(0, side, "grasp", nearest.handle, nearest.vertex, round(nearest_dist, 4)),
                               GraspEvent(2, side, "release", nearest.handle, nearest.vertex, None)]
    assert reaching.events[0].crossed == (nearest.handle != side)
    # A pinch that closes on nothing is one miss per closing, however long it stays closed.
    short = GraspController(m, dataclasses.replace(RobotParams(), grasp_radius=nearest_dist / 2))
    for step, command in enumerate((closed, closed, opened, closed)):
        short.update(d, command, step)
    assert [(e.step, e.kind, e.handle) for e in short.events] == [(0, "miss", nearest.handle), (3, "miss", nearest.handle)]
    assert short.held[side] is None and not any(e.crossed for e in short.events)
