"""The staged knot check: Gauss linking number, eye crossings and the four stages in order."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dexknot.config import KnotParams, RobotParams
from dexknot.sim.knot_check import (KnotObservation, StagedKnotCheck, check_episode, close_through_rim,
                                    eye_crossings, linking_number, rope_crossings, solid_angle)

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


def _solid_angle_of_vectors(points: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """The fan solid angle (P,) with numpy's vector products, one loop at a time."""
    a = (loop.mean(axis=0) - points)[:, None, :]
    b = loop[None] - points[:, None, :]
    c = np.roll(b, -1, axis=1)
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    numerator = np.sum(a * np.cross(b, c), axis=-1)
    denominator = (la * lb * lc + np.sum(a * b, axis=-1) * lc + np.sum(a * c, axis=-1) * lb
                   + np.sum(b * c, axis=-1) * la)
    return np.sum(2.0 * np.arctan2(numerator, denominator), axis=1)


def _crossings_per_sub_move(start, end, loop, loop_end, substeps):
    """Eye crossings by their definition: the 4 pi jumps of the solid angle, one sub-move at a time."""
    total = np.zeros(len(start), dtype=int)
    previous = _solid_angle_of_vectors(start, loop)
    for k in range(1, substeps + 1):
        w = k / substeps
        current = _solid_angle_of_vectors((1.0 - w) * start + w * end, (1.0 - w) * loop + w * loop_end)
        change = current - previous
        continuous = (change + 2.0 * np.pi) % (4.0 * np.pi) - 2.0 * np.pi
        total += np.rint((change - continuous) / (4.0 * np.pi)).astype(int)
        previous = current
    return total


def test_batched_eye_crossings_equal_the_sub_move_definition_bitwise() -> None:
    # The knot check's verdicts (S1 and everything after it) must not change with the batched,
    # per-coordinate computation: the solid angles are bitwise those of the vector formula.
    rng = np.random.default_rng(0)
    crossed = 0
    for trial in range(60):
        p, k = rng.integers(1, 30), rng.integers(3, 30)
        loop = rng.normal(size=(k, 3)) * 0.1
        loop_end = loop + rng.normal(size=(k, 3)) * 0.02
        start = rng.normal(size=(p, 3)) * 0.15
        end = start + rng.normal(size=(p, 3)) * rng.choice([0.01, 0.1, 0.3])
        np.testing.assert_array_equal(solid_angle(start, loop), _solid_angle_of_vectors(start, loop))
        for substeps in (1, 8):
            got = eye_crossings(start, end, loop, loop_end, substeps)
            np.testing.assert_array_equal(got, _crossings_per_sub_move(start, end, loop, loop_end, substeps))
            crossed += bool(np.any(got != 0))
    assert crossed > 10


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
    assert check_episode(episode, KnotParams(hold_steps=3)).reached["S1"] is None


def _obs(left, right, tips=None, stretch=0.0, held=None) -> KnotObservation:
    tips = tips or {"left": np.array([[0.3, 0.5, 1.3]] * 2), "right": np.array([[0.3, -0.5, 1.3]] * 2)}
    return KnotObservation(handles={"left": left.copy(), "right": right.copy()}, fingertips=tips,
                           held=held or {"left": None, "right": None}, stretch=np.full(2, stretch))


def _staged_episode(left_holds: tuple[str, int] = ("right", 3), right_holds: tuple[str, int] = ("right", 17)
                    ) -> list[KnotObservation]:
    """Rest (0-4), right apex through the left eye (5-14), right hook (15-), left hook (20-), pull (25-).

    The right hand holds ``right_holds`` (the expert's bight of its own handle) at the left inner
    part; the left hand's weld holds ``left_holds`` from step 20.
    """
    obs = [_obs(LEFT, RIGHT) for _ in range(5)]
    right = RIGHT.copy()
    for x in np.linspace(-0.06, 0.06, 10):
        right[12] = [x, 0.08, RIM + 0.05]
        obs.append(_obs(LEFT, right))
    left = LEFT.copy()
    far_left = np.array([[0.3, 0.5, 1.3]] * 2)
    for step in range(15, 35):
        tips = {"right": np.array([left[18], left[18]]), "left": far_left}
        held = {"left": None, "right": right_holds}
        if step >= 20:
            tips["left"] = np.array([right[3], right[3]])
            held = {"left": left_holds, "right": right_holds}
        if step >= 25:
            left[18] = [0.0, 0.22, RIM + 0.1]
            right[3] = [0.0, -0.22, RIM + 0.1]
            tips = {"right": np.array([left[18]] * 2), "left": np.array([right[3]] * 2)}
        obs.append(_obs(left, right, tips=tips, held=held))
    return obs


def _claims(episode: list[KnotObservation], params: KnotParams) -> list[int]:
    """Steps at which the check asks for a tug."""
    check, due = StagedKnotCheck(params), []
    for step, obs in enumerate(episode):
        check.update(obs)
        if check.tug_due():
            due.append(step)
            check.record_tug(_Tug(False))
    return due


@dataclasses.dataclass(frozen=True)
class _Tug:
    holds: bool

    def to_dict(self) -> dict:
        return {"holds": self.holds}


def test_staged_diagnostics_reach_each_stage_in_order_and_claim_the_pull_for_a_tug() -> None:
    params = KnotParams(hold_steps=3, separation=0.2, tug_every=4, tug_from="S3")
    result = check_episode(_staged_episode(), params)
    reached = result.reached
    assert 10 <= reached["S1"] <= 14
    assert reached["S2"] == 17 and reached["S3"] == 22
    # No tug, no knot: the staged predicates alone never make a success.
    assert reached["S4"] is None and not result.success and result.stage_reached == 3
    assert _claims(_staged_episode(), params) == [25, 29, 33]


def test_tugs_from_the_threading_on_when_tug_from_is_s1() -> None:
    # The clasp holds its own handles (no hook ever comes): the tug is tried from the held threading on,
    # whatever the hands' separation, and never before it.
    params = KnotParams(hold_steps=3, separation=0.2, tug_every=4, tug_from="S1")
    s1 = check_episode(_staged_episode(), params).reached["S1"]
    claims = _claims(_staged_episode(), params)
    assert claims[0] == s1 and all(b - a == 4 for a, b in zip(claims, claims[1:])), (s1, claims)
    assert _claims(_staged_episode()[:5] + _staged_episode()[15:], params) == []


def test_success_is_the_final_tug_and_s4_the_start_of_the_held_run_that_lasts() -> None:
    check = StagedKnotCheck(KnotParams(hold_steps=3, separation=0.2, tug_every=4, tug_from="S3"))
    for step, obs in enumerate(_staged_episode()):
        check.update(obs)
        if check.tug_due():
            check.record_tug(_Tug(step >= 29))
    # Held at 29 and 33; no success until the episode ends and its last state is tugged.
    assert check.result.tugs == 3 and not check.result.success
    assert check.finish(None if check.tugged_last_step else _Tug(True))
    assert check.result.reached["S4"] == 29 and check.result.stage_reached == 4 and not check.tug_due()


def test_a_knot_undone_before_the_end_is_no_success() -> None:
    # A bight threaded and then pulled back out held a tug midway (measured: the clasp's threading, 1.9 cm).
    check = StagedKnotCheck(KnotParams(hold_steps=3, separation=0.2, tug_every=4, tug_from="S3"))
    for step, obs in enumerate(_staged_episode()):
        check.update(obs)
        if check.tug_due():
            check.record_tug(_Tug(step == 25))
    assert not check.finish(_Tug(False)) and check.result.reached["S4"] is None
    # Held, let go, held again to the end: S4 is where the last run of holds began.
    check = StagedKnotCheck(KnotParams(hold_steps=3, separation=0.2, tug_every=4, tug_from="S3"))
    for step, obs in enumerate(_staged_episode()):
        check.update(obs)
        if check.tug_due():
            check.record_tug(_Tug(step != 29))
    assert check.finish(_Tug(True)) and check.result.reached["S4"] == 33


def test_stages_must_be_held_and_in_order() -> None:
    episode = _staged_episode()
    # A hold longer than the S3 phase: S3 is never held, so no tug is ever claimed.
    params = KnotParams(hold_steps=6, separation=0.2)
    result = check_episode(episode, params)
    assert result.reached["S2"] is not None and result.reached["S3"] is not None
    result = check_episode(episode[:5] + episode[15:], KnotParams(separation=0.2))
    # Without threading nothing counts, even though the hooks and the pull happen.
    assert result.stage_reached == 0 and _claims(episode[:5] + episode[15:], KnotParams(separation=0.2)) == []


def test_a_hook_is_a_held_vertex_of_the_named_part_not_a_closed_hand_nearby() -> None:
    params = KnotParams(separation=0.2)
    # The left hand closed on its own handle right next to the right outer part: no S3.
    assert check_episode(_staged_episode(left_holds=("left", 3)), params).reached["S3"] is None
    # Holding the right handle, but its inner part: no S3 either.
    assert check_episode(_staged_episode(left_holds=("right", 20)), params).reached["S3"] is None
    # A closed hand that holds nothing (no weld) hooks nothing.
    episode = [dataclasses.replace(o, held={"left": None, "right": None}) for o in _staged_episode()]
    assert check_episode(episode, params).reached["S2"] is None


def test_the_right_hook_counts_a_held_bight_at_the_left_inner_part_within_the_grasp_radius() -> None:
    # The expert hooks the left inner leg with the bight of the right handle its pinch holds; the
    # left inner part must lie within hook_tolerance (= robot.grasp_radius) of that pinch.
    reach = 0.95 * RobotParams().grasp_radius
    episode = []
    for obs in _staged_episode():
        tips = dict(obs.fingertips)
        tips["right"] = tips["right"] + np.array([reach, 0.0, 0.0])  # off the arch's x = 0 plane
        episode.append(dataclasses.replace(obs, fingertips=tips))
    assert check_episode(episode, KnotParams(separation=0.2)).reached["S2"] is not None
    assert check_episode(episode, KnotParams(separation=0.2, hook_tolerance=0.025)).reached["S2"] is None


def test_stretch_past_the_limit_blocks_the_claim() -> None:
    episode = [dataclasses.replace(o, stretch=np.full(2, 0.3)) for o in _staged_episode()]
    params = KnotParams(separation=0.2)
    result = check_episode(episode, params)
    assert result.reached["S3"] is not None and _claims(episode, params) == []
    assert result.max_stretch == pytest.approx(0.3)


def test_a_change_of_the_linking_number_is_a_rope_passing_through() -> None:
    check = StagedKnotCheck(KnotParams())
    check.update(_obs(LEFT, RIGHT))
    check.update(_obs(LEFT, RIGHT))
    assert check.result.passage is None and check.result.initial_linking == pytest.approx(0.0, abs=1e-9)
    check.update(_obs(LEFT, threaded_right()))
    assert check.result.passage is not None and "step 2" in check.result.passage


def right_bight(x: float) -> np.ndarray:
    """The right handle with a horizontal bight at the left inner leg's mid-height, its legs 2 cm apart in x,
    the handle shifted to ``x``: moving it through x = 0 drags both legs through the left inner leg."""
    height = RIM + 0.06
    points = np.array([[x, -0.125, RIM], [x - 0.01, -0.1, height], [x - 0.01, 0.06, height], [x + 0.01, 0.06, height],
                       [x + 0.01, -0.06, height], [x, -0.035, RIM]])
    return resample(points)


def test_a_doubled_bight_through_a_rope_is_a_passage_the_linking_number_misses() -> None:
    params = KnotParams()
    start, end = right_bight(-0.05), right_bight(0.05)
    assert linking_number(close_through_rim(LEFT, params.rim_closure_depth),
                          close_through_rim(start, params.rim_closure_depth)) == pytest.approx(0.0, abs=1e-6)
    assert linking_number(close_through_rim(LEFT, params.rim_closure_depth),
                          close_through_rim(end, params.rim_closure_depth)) == pytest.approx(0.0, abs=1e-6)
    without_motion = StagedKnotCheck(params)
    without_motion.update(_obs(LEFT, start))
    without_motion.update(_obs(LEFT, end))
    assert without_motion.result.passage is None  # +1 then -1 within one control step: Lk is blind to it
    motion = np.stack([np.stack([LEFT, right_bight(x)]) for x in np.linspace(-0.05, 0.05, 51)])
    crossings = rope_crossings(motion, params.passage_tolerance)
    assert {(c.segment_a[0], c.segment_b[0]) for c in crossings} == {(0, 1)}
    assert len({c.sample for c in crossings}) == 2  # each leg of the bight once
    check = StagedKnotCheck(params)
    check.update(_obs(LEFT, start))
    check.update(dataclasses.replace(_obs(LEFT, end), motion=motion))
    assert check.result.passage is not None and "step 1" in check.result.passage
    assert "right handle" in check.result.passage and "left handle" in check.result.passage


def test_ropes_that_touch_slide_or_stop_short_do_not_cross() -> None:
    x = np.linspace(-0.1, 0.1, N)
    rope = np.stack([x, np.zeros(N), np.zeros(N)], axis=1)

    def across(z: float, shift: float = 0.0) -> np.ndarray:
        return np.stack([np.full(N, 0.013 + shift), x, np.full(N, z)], axis=1)

    def along(offset: float, z: float) -> np.ndarray:
        return np.stack([x + offset, np.zeros(N), np.full(N, z)], axis=1)

    samples = np.linspace(0.0, 1.0, 51)
    approach = np.stack([np.stack([rope, across(0.03 - 0.021 * s)]) for s in samples])  # stops a diameter above
    sliding = np.stack([np.stack([rope, along(0.05 * s, 0.009)]) for s in samples])  # in contact, parallel
    dragged = np.stack([np.stack([rope, across(0.009, 0.05 * s)]) for s in samples])  # across it, on top
    through = np.stack([np.stack([rope, across(0.03 - 0.06 * s)]) for s in samples])
    for motion in (approach, sliding, dragged):
        assert rope_crossings(motion, 0.002) == []
    assert len(rope_crossings(through, 0.002)) >= 1
    exact = np.stack([np.stack([rope, across(0.02 - 0.04 * s)]) for s in samples])  # z = 0 exactly at sample 25
    assert [c.sample for c in rope_crossings(exact, 0.002)][:1] == [24]
