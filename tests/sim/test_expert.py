"""The scripted expert's waypoint geometry: the push through the left eye, the hook near the left inner pin."""

from __future__ import annotations

import numpy as np
import pytest

from dexknot.config import ExpertScriptParams, KnotParams, RobotParams, SynthParams
from dexknot.sim.expert import ScriptedExpert
from dexknot.sim.knot_check import close_through_rim, eye_crossings
from dexknot.sim.robot_world import build_robot_world
from tests.conftest import CATALOG


@pytest.mark.parametrize("bag_id,deformation,seed", [("bag07", "HC", 1), ("bag04", "VC", 2), ("bag06", "HC", 3)])
def test_threading_push_crosses_the_left_eye_along_its_normal(catalog, bag_id, deformation, seed) -> None:
    world = build_robot_world(catalog.bags[bag_id], deformation, SynthParams(catalog=str(CATALOG)), RobotParams(), KnotParams(),
                              np.random.default_rng(seed))
    expert = ScriptedExpert(world, ExpertScriptParams(), 160, np.random.default_rng(0))
    before, through = expert._before_eye(), expert._through_eye()
    point, normal = expert._eye()
    # The push runs along the eye's normal, from the right hand's side of the eye, and through the eye.
    push = (through - before) / np.linalg.norm(through - before)
    assert np.allclose(push, normal) and (world.site("right", "pinch") - point) @ normal <= 0
    loop = close_through_rim(world.vertices("left"), KnotParams().rim_closure_depth)
    assert abs(int(eye_crossings(before[None], through[None], loop, substeps=64)[0])) == 1
    # The hook then sits behind the eye along the same normal.
    assert np.allclose(expert._eye_normal, normal)


def test_hook_holds_the_bight_behind_the_left_inner_leg_near_its_pin(catalog) -> None:
    world = build_robot_world(catalog.bags["bag04"], "VC", SynthParams(catalog=str(CATALOG)), RobotParams(), KnotParams(),
                              np.random.default_rng(5))
    params = ExpertScriptParams(hook_min_height=0.0)
    expert = ScriptedExpert(world, params, 160, np.random.default_rng(0))
    _, normal = expert._eye()
    expert._through_eye()
    hook = expert._hook_point()
    left = world.vertices("left")
    # hook_offset behind the handle along the threading normal, nearer the inner pin than keypoint 4.
    on_handle = hook - params.hook_offset * normal
    edge = np.max(np.linalg.norm(np.diff(left, axis=0), axis=1))
    assert np.min(np.linalg.norm(left - on_handle, axis=1)) < edge
    keypoint_4 = expert._keypoints()[4]
    assert np.linalg.norm(on_handle - left[-1]) < np.linalg.norm(keypoint_4 - left[-1])


def test_the_hook_stays_above_the_left_inner_pin(catalog) -> None:
    # Held lower, the bight is dragged under the pin (a rope passage the knot check refuses).
    world = build_robot_world(catalog.bags["bag04"], "VC", SynthParams(catalog=str(CATALOG)), RobotParams(), KnotParams(),
                              np.random.default_rng(5))
    params = ExpertScriptParams()
    expert = ScriptedExpert(world, params, 160, np.random.default_rng(0))
    expert._through_eye()
    assert params.hook_min_height > 0
    assert expert._hook_point()[2] >= world.vertices("left")[-1, 2] + params.hook_min_height - 1e-9


def test_clasp_bight_rests_at_its_level_above_the_inner_pins(catalog) -> None:
    # The rest height is in half handle lengths above the inner pins (as the constructed clasp lays the bight),
    # not an offset from the left handle, which the lowered apex moves.
    world = build_robot_world(catalog.bags["bag06"], "HC", SynthParams(catalog=str(CATALOG)), RobotParams(), KnotParams(),
                              np.random.default_rng(1))
    levels = {}
    for level in (0.3, 0.6):
        expert = ScriptedExpert(world, ExpertScriptParams(plan="clasp", clasp_rest_level=level), 160,
                                np.random.default_rng(0))
        rest = expert._rest_point(-0.03)
        over = expert._clasp_point(-0.03, 0.0, 0.0, over=True)
        half_length = 0.25 * (world.rest_length["left"] + world.rest_length["right"])
        pins = 0.5 * (world.vertices("left")[-1, 2] + world.vertices("right")[-1, 2])
        assert np.allclose(rest[:2], over[:2])
        levels[level] = (rest[2] - pins) / half_length
    assert np.allclose([levels[0.3], levels[0.6]], [0.3, 0.6])


@pytest.mark.slow
def test_clasp_plan_ties_a_knot_that_holds_the_tug(catalog) -> None:
    # Measured start (docs/knot_check.md, "Toward an expert that knots"): the clasp holds the tug and its
    # confirmation with the handles untied (linking number 0: no rope passed through), where the
    # thread_hook plan's state comes apart under the same tug.
    import dataclasses

    from dexknot.config import ExpertParams
    from dexknot.sim.episode import run_expert_episode

    results = {}
    for plan in ("clasp", "thread_hook"):
        expert = dataclasses.replace(ExpertParams(workers=1), script=ExpertScriptParams(plan=plan))
        results[plan] = run_expert_episode(catalog.bags["bag04"], "VC", SynthParams(catalog=str(CATALOG)), expert,
                                           RobotParams(), KnotParams(), np.random.SeedSequence([0]), render=False)
    clasp = results["clasp"]
    assert clasp.unstable is None and clasp.knot.passage is None
    assert abs(clasp.knot.final_linking) < KnotParams().link_threshold
    assert clasp.knot.success and clasp.episode.meta.success
    assert clasp.knot.tug["holds"] and clasp.knot.tug["confirm"]["holds"]
    assert clasp.knot.tug["min_distance"] < KnotParams().tug_contact_distance
    assert not results["thread_hook"].knot.success


def test_both_plans_open_the_right_hand_with_the_same_grasp_and_threading(catalog) -> None:
    # One _grasp_and_thread serves both plans: with the same grasp fraction and untimed phases the right hand's
    # first five segments (approach, pinch, close, before the eye, through it) give the same waypoints.
    world = build_robot_world(catalog.bags["bag04"], "VC", SynthParams(catalog=str(CATALOG)), RobotParams(), KnotParams(),
                              np.random.default_rng(2))
    openings = {}
    for plan in ("clasp", "thread_hook"):
        params = ExpertScriptParams(plan=plan, timing_jitter=0.0, clasp_grasp_fraction=0.4, right_grasp_fraction=0.4)
        expert = ScriptedExpert(world, params, 160, np.random.default_rng(7))
        segments = expert.plan["right"][:5]
        openings[plan] = [(s.end, s.closure, s.track, s.grasp, None if s.target is None else s.target())
                          for s in segments]
    assert [o[:4] for o in openings["clasp"]] == [o[:4] for o in openings["thread_hook"]]
    for (*_, a), (*_, b) in zip(openings["clasp"], openings["thread_hook"]):
        assert (a is None and b is None) or np.array_equal(a, b)
    assert openings["clasp"][4][4] is not None and openings["clasp"][3][2]
