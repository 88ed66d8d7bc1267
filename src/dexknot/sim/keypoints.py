"""The 10 handle keypoints: definition, order and how they are read from the simulation.

Frames. The bag frame has x pointing away from the robot (front to back of the bag),
y to the robot's left and z up; the robot base (world) frame has the same axes when the
bag is not yawed, and the head camera looks along +x, so the robot's left is the
image's left.

Handles. The *left* handle is the one at +y (the robot's and the image's left), the
*right* handle the one at -y. Each handle is pinned to the rim at two points: its
*outer* pin, nearer the bag's side edge, and its *inner* pin, nearer the bag's centre.

Keypoints. Five per handle at fixed arc-length fractions ``KEYPOINT_FRACTIONS`` =
(1/6, 2/6, 3/6, 4/6, 5/6) of the handle, measured from the left handle's outer pin and
from the right handle's inner pin, so the order sweeps left to right over the image:

====  ======  ==================================================
 idx  handle  position
====  ======  ==================================================
 0    left    1/6 from the outer pin (outer part)
 1    left    2/6 (outer part)
 2    left    apex (middle of the handle)
 3    left    4/6 (inner part)
 4    left    5/6, nearest the inner pin (inner part)
 5    right   1/6 from the inner pin (inner part)
 6    right   2/6 (inner part)
 7    right   apex
 8    right   4/6 (outer part)
 9    right   5/6, nearest the outer pin (outer part)
====  ======  ==================================================

The identity of a keypoint depends only on the arc-length fraction, never on the bag,
so it is the same for every bag in the catalog. Handle vertices are simulated in the
order outer pin -> inner pin for both handles (vertex 0 is the outer pin).
"""

from __future__ import annotations

import numpy as np

from dexknot.core.keypoints import KEYPOINTS_PER_HANDLE

KEYPOINT_FRACTIONS = tuple((k + 1) / 6.0 for k in range(KEYPOINTS_PER_HANDLE))


def polyline_length(points: np.ndarray) -> float:
    """Length of a (N, 3) polyline (metres)."""
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def point_at_fraction(vertices: np.ndarray, fraction: float) -> np.ndarray:
    """Point at a rest arc-length fraction of a polyline with equal rest edge lengths.

    Args:
        vertices: (N, 3) handle vertices, outer pin first, metres.
        fraction: 0 (vertex 0) .. 1 (vertex N-1).
    Returns:
        (3,) position, linear interpolation between the two neighbouring vertices.
    """
    position = fraction * (len(vertices) - 1)
    lo = int(np.floor(position))
    hi = min(lo + 1, len(vertices) - 1)
    w = position - lo
    return (1.0 - w) * vertices[lo] + w * vertices[hi]


def keypoints_from_handles(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The 10 keypoints in the documented order.

    Args:
        left, right: (N, 3) vertices of each handle, outer pin first (the simulation order).
    Returns:
        (10, 3) float64 positions in the frame of the inputs.
    """
    left_kp = [point_at_fraction(left, f) for f in KEYPOINT_FRACTIONS]
    # The right handle is read from its inner pin outward, so reverse the vertex order.
    right_kp = [point_at_fraction(right[::-1], f) for f in KEYPOINT_FRACTIONS]
    return np.asarray(left_kp + right_kp, dtype=np.float64)


def keypoint_vertex_weights(n_vertices: int) -> list[tuple[str, int, int, float]]:
    """Per keypoint ``(handle, lo_vertex, hi_vertex, weight_of_hi)`` with vertices in simulation order."""
    out = []
    for handle in ("left", "right"):
        for f in KEYPOINT_FRACTIONS:
            frac = f if handle == "left" else 1.0 - f
            position = frac * (n_vertices - 1)
            lo = int(np.floor(position + 1e-9))
            hi = min(lo + 1, n_vertices - 1)
            out.append((handle, lo, hi, float(position - lo)))
    return out
