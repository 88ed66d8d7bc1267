import numpy as np
import pytest

from dexknot.core.joints import JOINT_LIMITS, JOINT_NAMES, N_JOINTS, joint_slice, limit_violations


def test_order_is_left_arm_hand_then_right_arm_hand() -> None:
    assert N_JOINTS == 26 and len(set(JOINT_NAMES)) == 26
    assert JOINT_NAMES[joint_slice("left", "arm")][0] == "left_arm_j1"
    assert JOINT_NAMES[joint_slice("left", "hand")] == tuple(
        f"left_hand_{j}" for j in ("thumb_yaw", "thumb_flex", "index", "middle", "ring", "little"))
    assert JOINT_NAMES[joint_slice("right", "arm")][-1] == "right_arm_j7"
    assert joint_slice("right", "hand") == slice(20, 26)


def test_limits_are_ordered_and_symmetric_between_sides() -> None:
    assert JOINT_LIMITS.shape == (26, 2) and (JOINT_LIMITS[:, 0] < JOINT_LIMITS[:, 1]).all()
    np.testing.assert_array_equal(JOINT_LIMITS[:13], JOINT_LIMITS[13:])


def test_limit_violations_flags_only_out_of_range_entries() -> None:
    q = JOINT_LIMITS.mean(axis=1)
    q[3] = 3.0  # left j4 limit is 2.356
    q[21] = -0.1  # right thumb flex below 0
    assert np.flatnonzero(limit_violations(q)).tolist() == [3, 21]
    assert not limit_violations(q, tolerance=0.7).any()
    with pytest.raises(ValueError, match="expected 26"):
        limit_violations(np.zeros(25))
