"""The 10 semantic keypoints of a bag's two handles: their order, names and handle parts.

Order: left handle outer pin -> inner pin (0-4), then right handle inner pin -> outer pin
(5-9). Every array of keypoints in DexKnot, ``(..., 10, 3)``, follows this order.
"""

N_KEYPOINTS = 10
KEYPOINTS_PER_HANDLE = 5
KEYPOINT_NAMES = tuple(
    [f"left_{f}" for f in ("outer_1", "outer_2", "apex", "inner_2", "inner_1")]
    + [f"right_{f}" for f in ("inner_1", "inner_2", "apex", "outer_2", "outer_1")])
