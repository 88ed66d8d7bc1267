"""The hand motion prior: keypoints move with the closed pinches that hold them, and only then."""

from __future__ import annotations

import numpy as np
import pytest

import dexknot.sim  # noqa: F401  (selects MUJOCO_GL=egl before mujoco is imported)
from dexknot.config import RobotParams
from dexknot.core.joints import joint_slice
from dexknot.perception.hand_motion import HandMotionPrior
from dexknot.robot.model import PosedArms, hand_command, home_posture

PARAMS = RobotParams()


@pytest.fixture(scope="module")
def arms() -> PosedArms:
    return PosedArms(PARAMS)


def _states(closure: float) -> tuple[np.ndarray, np.ndarray]:
    """Two joint states, both hands at ``closure``; in the second the right shoulder turns 0.1 rad."""
    before = home_posture(PARAMS)
    for side in ("left", "right"):
        before[joint_slice(side, "hand")] = hand_command(closure)
    after = before.copy()
    after[joint_slice("right", "arm").start] += 0.1
    return before, after


def test_a_keypoint_at_a_closed_pinch_moves_with_it_and_a_far_one_stays(arms) -> None:
    before, after = _states(1.0)
    pinch_before, pinch_after = arms.pinch(before)["right"], arms.pinch(after)["right"]
    far = np.array([2.0, 2.0, 2.0])
    points = np.stack([pinch_before, pinch_before + [0.06, 0.0, 0.0], far, np.full(3, np.nan)])
    prior = HandMotionPrior(arms, PARAMS.grasp_close, sigma_m=0.06)
    np.testing.assert_array_equal(prior.predict(points, before), points)  # the first call only records the hands
    moved = prior.predict(points, after)
    shift = pinch_after - pinch_before
    assert np.linalg.norm(shift) > 0.01
    np.testing.assert_allclose(moved[0], pinch_after, atol=1e-9)
    np.testing.assert_allclose(moved[1] - points[1], np.exp(-1.0) * shift, atol=1e-9)  # one sigma away: e^-1
    np.testing.assert_array_equal(moved[2], far)
    assert np.isnan(moved[3]).all()


def test_an_open_hand_carries_nothing(arms) -> None:
    before, after = _states(0.0)
    assert PARAMS.grasp_close > 0.0
    pinch = arms.pinch(before)["right"][None]
    prior = HandMotionPrior(arms, PARAMS.grasp_close, sigma_m=0.06)
    prior.predict(pinch, before)
    np.testing.assert_array_equal(prior.predict(pinch, after), pinch)


def test_a_bad_reach_is_refused(arms) -> None:
    with pytest.raises(ValueError, match="sigma_m must be > 0"):
        HandMotionPrior(arms, PARAMS.grasp_close, sigma_m=0.0)
