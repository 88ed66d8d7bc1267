"""The staged knot check: Gauss linking number, eye crossings and the four stages in order."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dexknot.config import KnotParams, RobotParams
from dexknot.sim.knot_check import (KnotObservation, StagedKnotCheck, check_episode, close_through_rim,
                                    eye_crossings, linking_number)

RIM = 1.0
N = 25


def circle(centre, normal, radius, n=40) -> np.ndarray:
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.asarray(centre, float) + radius * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)


def resample(points: np.ndarray, n: int = N) -> np.ndarray:
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    target = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(target, cum, points[:, k]) for k in range(3)], axis=1)


def arch(y_outer: float, y_inner: float, height: float = 0.12) -> np.ndarray:
    """A handle standing in the x = 0 plane, outer pin first."""
    t = np.linspace(0.0, np.pi, 200)
    y = 0.5 * (y_outer + y_inner) + 0.5 * (y_outer - y_inner) * np.cos(t)
    return resample(np.stack([np.zeros_like(t), y, RIM + height * np.sin(t)], axis=1))


LEFT = arch(0.125, 0.035)
RIGHT = arch(-0.125, -0.035)


def threaded_right() -> np.ndarray:
    """The right handle passed once through the left handle's eye and back over the left arch."""
    points = np.array([[0.0, -0.125, RIM], [-0.05, -0.05, RIM + 0.08], [-0.05, 0.08, RIM + 0.05],
                       [0.05, 0.08, RIM + 0.05], [0.05, 0.08, RIM + 0.22], [-0.03, 0.02, RIM + 0.2],
                       [0.0, -0.035, RIM]])
    return resample(points)


def ring_around(handle: np.ndarray, vertex: int, radius: float = 0.015) -> np.ndarray:
    tangent = handle[vertex + 1] - handle[vertex - 1]
    return circle(handle[vertex], tangent, radius, n=12)


def test_hopf_link_has_linking_number_one_and_separate_rings_zero() -> None:
    a = circle([0, 0, 0], [0, 0, 1], 1.0)
    b = circle([1, 0, 0], [0, 1, 0], 1.0)
    assert abs(linking_number(a, b)) == pytest.approx(1.0, abs=1e-6)
    assert linking_number(a, b) == pytest.approx(-linking_number(a, b[::-1]), abs=1e-9)
    far = circle([5, 0, 0], [0, 1, 0], 1.0)
    assert linking_number(a, far) == pytest.approx(0.0, abs=1e-6)


def test_doubly_wound_loop_gives_two() -> None:
    t = np.linspace(0.0, 4.0 * np.pi, 160, endpoint=False)
    # Once around the torus the long way, twice around its tube: it winds twice through the unit circle.
    double = np.stack([np.cos(t / 2.0) * (1.0 + 0.4 * np.cos(t)), np.sin(t / 2.0) * (1.0 + 0.4 * np.cos(t)),
                       0.4 * np.sin(t)], axis=1)
    core = circle([0, 0, 0], [0, 0, 1], 1.0)
    assert abs(linking_number(core, double)) == pytest.approx(2.0, abs=1e-6)


def test_side_by_side_handles_are_unlinked_and_threaded_handles_linked() -> None:
    left = close_through_rim(LEFT, 0.05)
    assert linking_number(left, close_through_rim(RIGHT, 0.05)) == pytest.approx(0.0, abs=1e-6)
    assert abs(linking_number(left, close_through_rim(threaded_right(), 0.05))) == pytest.approx(1.0, abs=1e-6)


def test_eye_crossings_count_a_move_through_the_loop_with_its_sign() -> None:
    loop = close_through_rim(LEFT, 0.05)
    start = np.array([[-0.05, 0.08, RIM + 0.05], [-0.05, -0.2, RIM + 0.05], [-0.05, 0.08, RIM + 0.3]])
    end = start + np.array([0.1, 0.0, 0.0])
    crossings = eye_crossings(start, end, loop)
    assert crossings[1] == 0 and crossings[2] == 0 and abs(crossings[0]) == 1
    assert eye_crossings(end, start, loop)[0] == -crossings[0]


def test_eye_crossings_count_the_loop_sweeping_over_a_resting_point() -> None:
    # The eye moving over a vertex is a crossing as much as the vertex moving through the eye;
    # an eye that sweeps over a point and back leaves no net crossing.
    loop = close_through_rim(LEFT, 0.05)
    point = np.array([[0.05, 0.08, RIM + 0.05]])
    moved = loop + np.array([0.1, 0.0, 0.0])
    there = eye_crossings(point, point, loop, moved)
    assert abs(there[0]) == 1
    assert there[0] + eye_crossings(point, point, moved, loop)[0] == 0
    assert eye_crossings(point, point, loop, loop + np.array([0.0, 0.0, 0.5]))[0] == 0


def test_geometric_threading_ignores_an_eye_passing_over_a_vertex_and_the_vertex_following() -> None:
    # The eye moves over a right-handle vertex, then the vertex follows it back through: no net
    # crossing in the relative motion, so no S1 (counting only the vertex's own move through the
    # current eye would report one).
    right = RIGHT.copy()
    right[12] = [0.03, 0.08, RIM + 0.05]
    shifted = LEFT + np.array([0.06, 0.0, 0.0])
    followed = right.copy()
    followed[12] = [0.09, 0.08, RIM + 0.05]
    episode = [_obs(LEFT, right)] + [_obs(shifted, right)] * 2 + [_obs(shifted, followed)] * 6
    assert check_episode(episode, KnotParams(mode="geometric", hold_steps=3)).reached["S1"] is None


def _obs(left, right, tips=None, closed=(False, False), loops=None, stretch=0.0) -> KnotObservation:
    tips = tips or {"left": np.array([[0.3, 0.5, 1.3]] * 2), "right": np.array([[0.3, -0.5, 1.3]] * 2)}
    loops = loops or {s: circle(tips[s][0] + [0.0, 0.0, 0.3], [0, 0, 1], 0.02, n=8) for s in ("left", "right")}
    return KnotObservation(handles={"left": left.copy(), "right": right.copy()}, finger_loops=loops,
                           fingertips=tips, closed={"left": closed[0], "right": closed[1]},
                           stretch=np.full(2, stretch), rim_height=RIM)


def _geometric_episode() -> list[KnotObservation]:
    """Rest (0-4), right apex through the left eye (5-14), right hook (15-), left hook (20-), pull (25-)."""
    obs = [_obs(LEFT, RIGHT) for _ in range(5)]
    right = RIGHT.copy()
    for x in np.linspace(-0.06, 0.06, 10):
        right[12] = [x, 0.08, RIM + 0.05]
        obs.append(_obs(LEFT, right))
    left = LEFT.copy()
    far_left = np.array([[0.3, 0.5, 1.3]] * 2)
    for step in range(15, 35):
        tips = {"right": np.array([left[18], left[18]]), "left": far_left}
        closed = (False, True)
        if step >= 20:
            tips["left"] = np.array([right[3], right[3]])
            closed = (True, True)
        if step >= 25:
            left[18] = [0.0, 0.22, RIM + 0.1]
            right[3] = [0.0, -0.22, RIM + 0.1]
            tips = {"right": np.array([left[18]] * 2), "left": np.array([right[3]] * 2)}
        obs.append(_obs(left, right, tips=tips, closed=closed))
    return obs


def test_geometric_check_detects_each_stage_in_order_on_a_scripted_episode() -> None:
    params = KnotParams(mode="geometric", hold_steps=3, separation=0.2)
    result = check_episode(_geometric_episode(), params)
    reached = result.reached
    assert 10 <= reached["S1"] <= 14
    assert reached["S2"] == 17 and reached["S3"] == 22 and reached["S4"] == 27
    assert result.success and result.stage_reached == 4


def test_stages_must_be_held_and_in_order() -> None:
    episode = _geometric_episode()
    # A hold longer than the S3 phase: S3 is never held, so S4 never counts either.
    result = check_episode(episode, KnotParams(mode="geometric", hold_steps=6, separation=0.2))
    assert result.reached["S2"] is not None and result.reached["S3"] is not None
    result = check_episode(episode[:5] + episode[15:], KnotParams(mode="geometric", separation=0.2))
    # Without threading nothing counts, even though the hooks and the pull happen.
    assert result.stage_reached == 0 and not result.success


def test_a_rope_held_at_the_grasp_radius_counts_as_hooked() -> None:
    # A pinch welds the nearest vertex within robot.grasp_radius of the pinch point; the default
    # hook tolerance must count such a held rope as hooked (0.025 < 0.03 rejected held ropes).
    reach = 0.95 * RobotParams().grasp_radius
    episode = []
    for obs in _geometric_episode():
        tips = dict(obs.fingertips)
        if obs.closed["left"]:
            tips["left"] = tips["left"] + np.array([reach, 0.0, 0.0])  # off the arch's x = 0 plane
        episode.append(dataclasses.replace(obs, fingertips=tips))
    assert check_episode(episode, KnotParams(separation=0.2)).reached["S3"] is not None
    assert check_episode(episode, KnotParams(separation=0.2, hook_tolerance=0.025)).reached["S3"] is None


def test_stretch_past_the_limit_blocks_tightening() -> None:
    episode = [dataclasses.replace(o, stretch=np.full(2, 0.3)) for o in _geometric_episode()]
    result = check_episode(episode, KnotParams(mode="geometric", separation=0.2))
    assert result.reached["S3"] is not None and result.reached["S4"] is None
    assert result.max_stretch == pytest.approx(0.3)


def test_physical_check_uses_linking_numbers() -> None:
    params = KnotParams(mode="physical", hold_steps=2, separation=0.2)
    threaded = threaded_right()
    check = StagedKnotCheck(params)
    assert not check.update(_obs(LEFT, RIGHT))["S1"]
    flags = {}
    for _ in range(2):
        flags = check.update(_obs(LEFT, threaded))
    assert flags["S1"] and not flags["S2"]
    left_pulled, right_pulled = LEFT.copy(), threaded.copy()
    tips = {"right": np.array([LEFT[19]] * 2), "left": np.array([threaded[2]] * 2)}
    loops = {"right": ring_around(LEFT, 19), "left": ring_around(threaded, 2)}
    for _ in range(2):
        flags = check.update(_obs(left_pulled, right_pulled, tips=tips, loops=loops))
    # Hooks link (right ring on the left inner part, left ring on the right outer part), hands too close for S4.
    assert flags["S2"] and flags["S3"] and not flags["S4"]
    assert check.result.max_abs_linking == pytest.approx(1.0, abs=1e-6)
    # The same rings on the wrong parts do not count.
    wrong = StagedKnotCheck(params)
    wrong_loops = {"right": ring_around(LEFT, 4), "left": ring_around(threaded, 22)}
    for _ in range(3):
        flags = wrong.update(_obs(LEFT, threaded, tips=tips, loops=wrong_loops))
    assert flags["S1"] and not flags["S2"] and not flags["S3"]
