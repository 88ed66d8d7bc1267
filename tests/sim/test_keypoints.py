import numpy as np

from dexknot.core.keypoints import N_KEYPOINTS
from dexknot.sim.keypoints import KEYPOINT_FRACTIONS, keypoints_from_handles


def test_order_left_outer_to_right_outer():
    n = 25
    t = np.linspace(0, 1, n)[:, None]
    # Straight handles along y, vertex 0 at the outer pin (simulation order).
    left = np.array([0, 0.20, 0]) + t * np.array([0, -0.12, 0])
    right = np.array([0, -0.20, 0]) + t * np.array([0, 0.12, 0])
    kp = keypoints_from_handles(left, right)
    assert kp.shape == (N_KEYPOINTS, 3)
    # y decreases monotonically: left outer (robot left, +y) ... right outer (-y).
    assert np.all(np.diff(kp[:, 1]) < 0)
    np.testing.assert_allclose(kp[0, 1], 0.20 - 0.12 * KEYPOINT_FRACTIONS[0])
    np.testing.assert_allclose(kp[5, 1], -0.08 - 0.12 * KEYPOINT_FRACTIONS[0])
    np.testing.assert_allclose(kp[2], left[12])  # apex is the middle vertex
