"""The 26-D joint vector of the DexKnot robot: order, names and limits.

Every state ``s_t`` and action ``a_t`` in the project (simulation, demonstration files,
policy, robot runtime) is a ``(26,)`` vector of joint angles in radians, in this order::

    [ 0: 7]  left arm   j1..j7  (RealMan RM75-6F)
    [ 7:13]  left hand  thumb_yaw, thumb_flex, index, middle, ring, little
    [13:20]  right arm  j1..j7
    [20:26]  right hand thumb_yaw, thumb_flex, index, middle, ring, little

Arm limits are RealMan's (public URDF RM75/urdf/RM75-6F). The hand is a 6-actuator
stand-in for the PsiBot G0-R, which has no public model: each finger value is the
flexion of its proximal joint (0 = open, upper limit = closed), the distal joints
follow it through a coupling in the simulated hand; the thumb has a yaw (opposition)
and a flexion actuator.
"""

from __future__ import annotations

import numpy as np

ARM_JOINTS = tuple(f"j{i}" for i in range(1, 8))
HAND_JOINTS = ("thumb_yaw", "thumb_flex", "index", "middle", "ring", "little")
SIDES = ("left", "right")

JOINT_NAMES: tuple[str, ...] = tuple(
    f"{side}_{part}_{joint}"
    for side in SIDES
    for part, joints in (("arm", ARM_JOINTS), ("hand", HAND_JOINTS))
    for joint in joints
)
N_JOINTS = len(JOINT_NAMES)  # 26

# RM75-6F joint limits (rad), j1..j7.
ARM_LIMITS = np.array([[-3.106, 3.106], [-2.2689, 2.2689], [-3.106, 3.106], [-2.356, 2.356],
                       [-3.106, 3.106], [-2.234, 2.234], [-6.28, 6.28]])
# Hand stand-in limits (rad): thumb yaw (opposition), thumb flexion, four finger flexions.
HAND_LIMITS = np.array([[0.0, 1.6], [0.0, 1.2], [0.0, 1.6], [0.0, 1.6], [0.0, 1.6], [0.0, 1.6]])

JOINT_LIMITS: np.ndarray = np.concatenate([ARM_LIMITS, HAND_LIMITS, ARM_LIMITS, HAND_LIMITS])  # (26, 2)
JOINT_LIMITS.setflags(write=False)


def joint_slice(side: str, part: str) -> slice:
    """Where ``side`` ('left'/'right') ``part`` ('arm'/'hand') sits in the 26-D vector."""
    if side not in SIDES or part not in ("arm", "hand"):
        raise ValueError(f"side must be one of {SIDES} and part 'arm' or 'hand', got {side!r}, {part!r}")
    start = SIDES.index(side) * 13 + (0 if part == "arm" else len(ARM_JOINTS))
    return slice(start, start + (len(ARM_JOINTS) if part == "arm" else len(HAND_JOINTS)))


def limit_violations(q: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
    """Boolean mask of entries of ``q`` (``(..., 26)`` radians) outside the joint limits by more than ``tolerance``."""
    q = np.asarray(q)
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"joint vector has {q.shape[-1]} entries, expected {N_JOINTS}")
    return (q < JOINT_LIMITS[:, 0] - tolerance) | (q > JOINT_LIMITS[:, 1] + tolerance)
