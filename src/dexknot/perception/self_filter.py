"""Robot self-filter: which depth pixels see the robot's own arms and hands.

The encoder was trained on clouds of the bag alone (``track`` segments the bag in the
recordings), but on the robot the head camera also sees both arms and hands inside the
workspace box; their points pull the per-cloud normalisation and the argmax of the
identification away from the bag. Like the URDF self-filters of ROS perception stacks,
the filter poses the robot's geometric model (:mod:`dexknot.robot.model`: capsules,
spheres, cylinders and boxes) at the measured 26-D joint state and drops every point
within ``margin_m`` of a robot geom (signed distance, so points inside count too).
On a real robot the same model and the calibrated ``camera_to_base`` are all it needs.
"""

from __future__ import annotations

import cv2
import mujoco
import numpy as np
from scipy.spatial import cKDTree

from dexknot.config import RobotParams
from dexknot.core.camera import Intrinsics
from dexknot.perception.geometry import box_pixels, pixel_mask
from dexknot.robot.model import PosedArms

_SPHERE, _CAPSULE, _CYLINDER, _BOX = (int(t) for t in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
                                                         mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_BOX))


KD_TREE_MIN_POINTS = 256  # below this the plain distance test is cheaper than building a tree

def _box_sdf(local: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(local) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def _capsule_sdf(local: np.ndarray, radius: float, half_length: float) -> np.ndarray:
    z = np.clip(local[..., 2], -half_length, half_length)
    axis_point = np.zeros_like(local)
    axis_point[..., 2] = z
    return np.linalg.norm(local - axis_point, axis=-1) - radius


def _cylinder_sdf(local: np.ndarray, radius: float, half_length: float) -> np.ndarray:
    d = np.stack([np.linalg.norm(local[..., :2], axis=-1) - radius, np.abs(local[..., 2]) - half_length], axis=-1)
    return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(axis=-1), 0.0)


class RobotSelfFilter:
    """Signed distance of base-frame points to the robot posed at a joint state.

    Args:
        params: the ``robot`` params (mount poses, link radius, distal coupling).
        margin_m: points closer than this to a robot geom are on the robot (m, >= 0);
            covers depth noise and the hand stand-in's difference from the real hand.
        stride_px: :meth:`background_mask` tests every ``stride_px``-th pixel of each row and
            column against the model and gives the others the verdict of the tested pixels
            around them (1: every pixel).
    """

    def __init__(self, params: RobotParams, margin_m: float, stride_px: int = 1):
        if margin_m < 0:
            raise ValueError(f"robot self-filter margin_m: expected >= 0 m, got {margin_m}")
        if stride_px < 1:
            raise ValueError(f"robot self-filter stride_px: expected >= 1 px, got {stride_px}")
        self.stride_px = int(stride_px)
        self.arms = PosedArms(params)
        self.model, self.data = self.arms.model, self.arms.data
        self.margin_m = float(margin_m)
        model = self.model
        kinds = {_SPHERE, _CAPSULE, _CYLINDER, _BOX}
        unsupported = sorted({int(t) for t in model.geom_type} - kinds)
        if unsupported:
            raise ValueError(f"robot self-filter: the robot model has geom types {unsupported} (mjtGeom); "
                             "only spheres, capsules, cylinders and boxes are supported")
        self.geoms = list(range(model.ngeom))

    def pose(self, state: np.ndarray) -> None:
        """Place the model at ``state`` (26,) rad in the documented joint order (:meth:`PosedArms.pose`)."""
        self.arms.pose(state)

    def signed_distance(self, points: np.ndarray, cutoff: float = np.inf) -> np.ndarray:
        """(N,) signed distance (m; < 0 inside) of base-frame points (N, 3) to the posed robot.

        Distances of ``cutoff`` or more are exact only in being ``>= cutoff`` (a geom's
        bounding sphere skips the points that cannot come closer, which bounds the cost).
        """
        points = np.asarray(points, float)
        best = np.full(len(points), np.inf)
        # With a finite cutoff, a KD-tree finds each geom's nearby points (the centre-distance test over
        # all points for every geom dominated the cost on a 640x480 frame: ~250 ms -> tens of ms).
        tree = cKDTree(points) if np.isfinite(cutoff) and len(points) > KD_TREE_MIN_POINTS else None
        for g in self.geoms:
            if tree is not None:
                near = np.sort(np.asarray(tree.query_ball_point(self.data.geom_xpos[g],
                                                                self.model.geom_rbound[g] + cutoff), np.int64))
            else:
                centre_distance = np.linalg.norm(points - self.data.geom_xpos[g], axis=1)
                near = np.flatnonzero(centre_distance < self.model.geom_rbound[g] + cutoff)
            if len(near) == 0:
                continue
            rot = self.data.geom_xmat[g].reshape(3, 3)
            local = (points[near] - self.data.geom_xpos[g]) @ rot
            size = self.model.geom_size[g]
            kind = int(self.model.geom_type[g])
            if kind == _SPHERE:
                dist = np.linalg.norm(local, axis=-1) - size[0]
            elif kind == _CAPSULE:
                dist = _capsule_sdf(local, size[0], size[1])
            elif kind == _CYLINDER:
                dist = _cylinder_sdf(local, size[0], size[1])
            else:
                dist = _box_sdf(local, size)
            best[near] = np.minimum(best[near], dist)
        return best

    def on_robot(self, points: np.ndarray, state: np.ndarray) -> np.ndarray:
        """(N,) bool: base-frame points (N, 3) within ``margin_m`` of the robot at ``state`` (26,)."""
        self.pose(state)
        return self.signed_distance(points, cutoff=self.margin_m) < self.margin_m

    def hides(self, points: np.ndarray, state: np.ndarray, camera_origin: np.ndarray, step_m: float,
              skip_m: float) -> np.ndarray:
        """(N,) bool: the robot at ``state`` (26,) lies between the camera at ``camera_origin`` (3,) and
        each base-frame point (N, 3) (NaN rows: False).

        The sight line is sampled every ``step_m`` (m) and a sample inside a robot geom hides the
        point; the last ``skip_m`` (m) before the point are not tested, since a hand that holds a
        handle touches it there without hiding it. With the true keypoints of the simulated
        demonstrations this finds 92 % of the hidden ones and 93 % of those it flags are hidden
        (docs/results.md, "Demonstration keypoints")."""
        points = np.asarray(points, float).reshape(-1, 3)
        finite = np.isfinite(points).all(axis=1)
        hidden = np.zeros(len(points), bool)
        if not finite.any():
            return hidden
        self.pose(state)
        origin = np.asarray(camera_origin, float)
        ray = points[finite] - origin
        length = np.linalg.norm(ray, axis=1)
        n_samples = max(2, int(np.ceil(length.max() / step_m)))
        fraction = np.linspace(0.0, 1.0, n_samples)
        samples = origin + fraction[None, :, None] * ray[:, None, :]
        tested = (1.0 - fraction[None]) * length[:, None] > skip_m
        inside = self.signed_distance(samples.reshape(-1, 3), cutoff=0.0).reshape(samples.shape[:2]) < 0.0
        hidden[finite] = (inside & tested).any(axis=1)
        return hidden

    def background_mask(self, depth: np.ndarray, intrinsics: Intrinsics, depth_scale: float,
                        camera_to_base: np.ndarray, state: np.ndarray, box_min: np.ndarray,
                        box_max: np.ndarray) -> np.ndarray:
        """(H, W) uint8 mask, 1 where a depth pixel lies inside the base-frame box and off the robot.

        Only the pixels inside the box are tested against the robot (the box bounds the cost).
        With ``stride_px`` s > 1 only the box pixels on the s-pixel grid are tested (the arms
        and hands cover most of the box, about 100 k pixels of a 640 x 480 frame, so the test
        costs ~s^2 times less), and a pixel is on the robot when a tested pixel within s - 1
        pixels of it is: the robot's silhouette grows by under s pixels (millimetres at the
        table, well inside ``margin_m``), and no robot part wider than s pixels leaks through.
        """
        points, pixel_index = box_pixels(depth, intrinsics, depth_scale, camera_to_base, box_min, box_max)
        s = self.stride_px
        if s == 1:
            return pixel_mask(pixel_index[~self.on_robot(points, state)], depth.shape)
        in_box = pixel_mask(pixel_index, depth.shape)
        width, near = depth.shape[1], np.ones((2 * s - 1, 2 * s - 1), np.uint8)
        on_grid = ((pixel_index % width) % s == 0) & ((pixel_index // width) % s == 0)
        # Box pixels with no grid pixel of the box near them (along the box's edges) are tested too.
        covered = cv2.dilate(pixel_mask(pixel_index[on_grid], depth.shape), near).reshape(-1)[pixel_index]
        tested = np.flatnonzero(on_grid | (covered == 0))
        robot = pixel_mask(pixel_index[tested[self.on_robot(points[tested], state)]], depth.shape)
        return in_box & (1 - cv2.dilate(robot, near))
