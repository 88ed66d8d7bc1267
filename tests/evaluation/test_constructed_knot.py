"""The ideal hands of the constructed knots: the force law, the path's timing, and a clean release."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dexknot.config import KnotParams, RobotParams, SynthParams
from dexknot.config.evaluation import ConstructedKnotParams
from dexknot.evaluation.constructed_knot import ConstructedKnot, ideal_hand_force
from dexknot.sim.catalog import load_catalog
from dexknot.sim.episode import simulate_episode
from dexknot.sim.robot_world import build_robot_world
from tests.conftest import CATALOG


def test_ideal_hand_force_pulls_towards_the_target_damps_motion_and_is_capped() -> None:
    force = ideal_hand_force(np.array([0.0, 0.0, 0.1]), np.zeros(3), np.zeros(3), kp=5.0, kd=1.0, max_force=10.0)
    np.testing.assert_allclose(force, [0.0, 0.0, 0.5])
    damped = ideal_hand_force(np.zeros(3), np.zeros(3), np.array([0.2, 0.0, 0.0]), kp=5.0, kd=1.0, max_force=10.0)
    np.testing.assert_allclose(damped, [-0.2, 0.0, 0.0])
    capped = ideal_hand_force(np.array([1.0, 0.0, 0.0]), np.zeros(3), np.zeros(3), kp=100.0, kd=0.0, max_force=2.0)
    np.testing.assert_allclose(capped, [2.0, 0.0, 0.0])


def test_constructed_knot_lifts_the_apexes_then_releases_every_force_before_the_end() -> None:
    steps, release = 24, 8
    params = dataclasses.replace(ConstructedKnotParams(), release_steps=release)
    forces, heights, first = [], [], {}

    class Recorded(ConstructedKnot):
        def command(self, observation):
            heights.append(float(np.mean([self.world.data.xpos[b][2] for b in self.finger_bodies["left"]])))
            return super().command(observation)

        def before_substep(self, world, substep: int) -> None:
            if not first:  # the settled start: the force is the spring's, towards the first target
                first["to_target"] = self.target("left", 1) - world.data.xpos[self.finger_bodies["left"]]
                super().before_substep(world, substep)
                first["force"] = self.forces["left"].copy()
            else:
                super().before_substep(world, substep)

        def after_step(self, world) -> None:
            forces.append({h: f.copy() for h, f in self.forces.items()})

    robot = RobotParams()
    run = simulate_episode(load_catalog(CATALOG).bags["bag04"], "VC", SynthParams(catalog=str(CATALOG)), robot,
                           KnotParams(), np.random.SeedSequence([0]),
                           lambda world, rng, camera: Recorded(world, params, steps, robot.control_rate), steps,
                           render=False)
    commander = run.commander
    assert [w.name for w in commander.waypoints][:2] == ["start", "lift"]
    assert run.unstable is None and len(forces) == steps
    # The first force points at the finger's target; while lifting, the apexes rise.
    for force, to_target in zip(first["force"], first["to_target"]):
        assert np.dot(force, to_target) > 0.9 * np.linalg.norm(force) * np.linalg.norm(to_target) > 0
    assert heights[steps - release] > heights[0] + 0.02
    # The last release_steps steps carry no force, and the state the tug copies holds none.
    assert all(not np.any(step[h]) for step in forces[-release:] for h in step)
    assert not np.any(commander.world.data.xfrc_applied)


def test_the_unwrapped_twist_circles_back_to_where_the_twist_began_before_the_same_pull() -> None:
    robot, params = RobotParams(), ConstructedKnotParams(construction="twist")
    world = build_robot_world(load_catalog(CATALOG).bags["bag04"], "VC", SynthParams(catalog=str(CATALOG)), robot,
                              KnotParams(), np.random.default_rng(0))
    knot = ConstructedKnot(world, params, 160, robot.control_rate)
    control = ConstructedKnot(world, params, 160, robot.control_rate, variant="unwrapped")
    twists = [w for w in control.waypoints if w.name.startswith("twist_")]
    assert len(twists) == 2 * params.twist_waypoints
    halfway = twists[params.twist_waypoints // 2 - 1]  # half the twist: the apexes have swapped sides
    lift = control.waypoints[1]
    assert np.sign(halfway.targets["left"][:, 1].mean()) == -np.sign(lift.targets["left"][:, 1].mean())
    for handle in ("left", "right"):
        np.testing.assert_allclose(twists[-1].targets[handle], lift.targets[handle], atol=1e-9)
        np.testing.assert_allclose(control.waypoints[-1].targets[handle], knot.waypoints[-1].targets[handle])


def test_the_unwrapped_clasp_takes_the_bight_back_out_of_the_eye_instead_of_over_the_apex() -> None:
    robot, params = RobotParams(), ConstructedKnotParams(construction="clasp")
    world = build_robot_world(load_catalog(CATALOG).bags["bag04"], "VC", SynthParams(catalog=str(CATALOG)), robot,
                              KnotParams(), np.random.default_rng(0))
    knot = {w.name: w for w in ConstructedKnot(world, params, 160, robot.control_rate).waypoints}
    control = {w.name: w for w in ConstructedKnot(world, params, 160, robot.control_rate, "unwrapped").waypoints}
    assert "right_over_left_apex" in knot and "right_over_left_apex" not in control
    back_out = control["right_back_out_of_left_eye"].targets["right"]
    np.testing.assert_allclose(back_out, knot["left_lean_right_before_eye"].targets["right"])
    assert back_out[0, 0] < 0 < knot["right_through_left_eye"].targets["right"][0, 0]  # in front of the eye again
    np.testing.assert_allclose(control["left_pulled_back"].targets["left"], knot["left_pulled_back"].targets["left"])


@pytest.mark.slow
def test_the_constructed_clasp_holds_the_tug_on_its_own_where_its_unwrapped_control_does_not() -> None:
    # Measured start (docs/knot_check.md, "Constructed knots"): bag04 VC, SeedSequence([0]); the ideal hands let go
    # 20 steps before the end, so the tug judges a knot that stands on its own. About 3 s per episode.
    robot, knot, params = RobotParams(), KnotParams(), ConstructedKnotParams()
    bag = load_catalog(CATALOG).bags["bag04"]
    runs = {variant: simulate_episode(bag, "VC", SynthParams(catalog=str(CATALOG)), robot, knot,
                                      np.random.SeedSequence([0]),
                                      lambda world, rng, camera, v=variant: ConstructedKnot(world, params, 160,
                                                                                            robot.control_rate, v),
                                      160, render=False)
            for variant in ("knot", "unwrapped")}
    clasp = runs["knot"]
    assert clasp.unstable is None and clasp.knot.passage is None and len(clasp.action) == 160
    assert abs(clasp.knot.final_linking) < knot.link_threshold
    # Tugged every 10 steps from the threading (S1, step 59): held from step 79 on, through the release (step 140)
    # to the last state's tug.
    assert clasp.knot.reached["S1"] == 59 and clasp.knot.reached["S4"] == 79
    assert clasp.knot.tug["holds"] and clasp.knot.tug["confirm"]["holds"]
    assert clasp.knot.tug["min_distance"] < knot.tug_contact_distance
    control = runs["unwrapped"]
    assert control.unstable is None and not control.knot.success
    assert control.knot.tug["min_distance"] > 2 * knot.tug_contact_distance
