"""Where the robot's own hands carried the keypoints since the last step: a motion prior for the guard.

In this task the bag only moves where a closed hand pulls it, and the robot knows where its
hands are (forward kinematics of the measured joint state). So between two control steps a
keypoint near a closed pinch moves with that pinch, and one far from both hands stays put.
The prior blends the two: keypoint k moves by ``sum_h w_hk * (pinch_h(t) - pinch_h(t-1))`` over
the hands h closed at both steps, with ``w_hk = exp(-(d_hk / sigma)^2)`` and ``d_hk`` the
distance of keypoint k to pinch h at t - 1 (a Gaussian skinning of the handle to the fingers
that hold it). Measured on the simulated demonstrations' true keypoints, 30 steps predicted
from a correct start are off 3.2 cm at ``sigma`` 6 cm, against 4.5 cm holding them still
(docs/results.md, "Demonstration keypoints").

The guard (:class:`dexknot.perception.online_keypoints.OnlineKeypoints`) uses the prediction
where it used the last value: a lost keypoint is carried along with the hand instead of held
stale, the step check of a tracked keypoint is measured from where the hands carried it, and
a re-identification searches around it.
"""

from __future__ import annotations

import numpy as np

from dexknot.core.joints import SIDES
from dexknot.robot.model import PosedArms, pinch_closure


class HandMotionPrior:
    """Keypoint motion from the hands' motion between consecutive joint states.

    Args:
        arms: the robot's arms (forward kinematics of the pinch points, base frame).
        grasp_close: pinch closure (0 open .. 1 tips meet) at which a hand holds what it pinches
            (``robot.grasp_close``).
        sigma_m: the reach of a closed pinch's motion along the handle (m, > 0).
    """

    def __init__(self, arms: PosedArms, grasp_close: float, sigma_m: float):
        if sigma_m <= 0:
            raise ValueError(f"hand motion prior: sigma_m must be > 0, got {sigma_m}")
        self.arms, self.grasp_close, self.sigma_m = arms, float(grasp_close), float(sigma_m)
        self.pinch: np.ndarray | None = None  # (2, 3) m, the pinch points at the previous state
        self.closed: np.ndarray | None = None  # (2,) bool, each hand closed at the previous state

    def predict(self, positions: np.ndarray, state: np.ndarray) -> np.ndarray:
        """(10, 3) keypoints carried from the previous state to ``state`` ((26,) rad); ``positions``
        (10, 3) m base frame at the previous state (NaN rows stay NaN). The first call only records
        the hands and returns ``positions`` unchanged."""
        pinch_by_side = self.arms.pinch(state)
        pinch = np.stack([pinch_by_side[side] for side in SIDES])
        closed = np.array([pinch_closure(state, side) >= self.grasp_close for side in SIDES])
        moved = np.array(positions, np.float64, copy=True)
        if self.pinch is not None:
            for h in np.flatnonzero(closed & self.closed):
                distance = np.linalg.norm(positions - self.pinch[h], axis=1)
                weight = np.exp(-(distance / self.sigma_m) ** 2)
                moved += np.nan_to_num(weight)[:, None] * (pinch[h] - self.pinch[h])
        self.pinch, self.closed = pinch, closed
        return moved
