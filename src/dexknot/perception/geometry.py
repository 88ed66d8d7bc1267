"""RGB-D geometry: back-projection, bag point clouds of exactly n_pc points, 3-D keypoints.

Conventions:
- pixels are (u, v) = (column, row), u right, v down, pixel centres at integer coordinates;
- the camera frame is OpenCV's (x right, y down, z forward), metres;
- ``camera_to_base`` is a (4, 4) homogeneous transform taking camera-frame points to the
  robot base frame (= MuJoCo world frame);
- depth images are integer depth units, ``depth_scale`` metres per unit, 0 = no return.

The cloud pipeline (:func:`build_cloud`) is: masked back-projection -> base frame ->
workspace crop (:func:`box_pixels`, height first) -> statistical outlier removal (vectorised on the image grid, or open3d)
-> deterministic stride thinning to a point budget -> farthest point sampling to exactly ``n_points`` (``fpsample``), or,
for clouds with fewer points than that, resampling with replacement (flagged).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import fpsample
import numpy as np
import open3d as o3d

from dexknot.config.perception import OUTLIER_METHODS, CloudParams
from dexknot.core.camera import Intrinsics

log = logging.getLogger(__name__)


def _check_transform(camera_to_base: np.ndarray) -> np.ndarray:
    T = np.asarray(camera_to_base, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"camera_to_base: expected a (4, 4) transform, got shape {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"camera_to_base: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def _valid_pixels(depth: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """(H, W) bool: pixels with depth, inside ``mask`` (same shape as depth, nonzero = keep) when given."""
    valid = depth > 0
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != depth.shape:
            raise ValueError(f"mask: expected shape {depth.shape} like depth, got {mask.shape}")
        valid &= mask != 0
    return valid


def _check_depth(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected a (H, W) image, got shape {depth.shape}")
    return depth


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) homogeneous transform to (N, 3) points; returns (N, 3) float64."""
    T = _check_transform(transform)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {pts.shape}")
    return pts @ T[:3, :3].T + T[:3, 3]


def back_project(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    depth_scale: float,
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project the valid (non-zero, optionally masked) depth pixels to the camera frame.

    Args:
        depth: (H, W) integer depth image in depth units; 0 means no return.
        intrinsics: pinhole intrinsics (fx, fy, cx, cy) in pixels.
        depth_scale: metres per depth unit (> 0), e.g. 0.001 for millimetres.
        mask: optional (H, W) array, non-zero where the pixel belongs to the object.

    Returns:
        points: (N, 3) float64 camera-frame points in metres, in row-major pixel order.
        pixel_index: (N,) int64 flat index ``v * W + u`` of each point's pixel.
    """
    depth = _check_depth(depth)
    if depth_scale <= 0:
        raise ValueError(f"depth_scale: expected > 0 metres per unit, got {depth_scale}")
    valid = _valid_pixels(depth, mask)
    flat = np.flatnonzero(valid)
    width = depth.shape[1]
    v, u = np.divmod(flat, width)
    z = depth.ravel()[flat].astype(np.float64) * depth_scale
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1), flat.astype(np.int64)


def crop_to_box(points: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """Boolean (N,) mask of the (N, 3) points inside the axis-aligned box [box_min, box_max]."""
    lo = np.asarray(box_min, dtype=np.float64).reshape(3)
    hi = np.asarray(box_max, dtype=np.float64).reshape(3)
    if np.any(hi < lo):
        raise ValueError(f"workspace box: expected box_min <= box_max, got {lo.tolist()} and {hi.tolist()}")
    return np.all((points >= lo) & (points <= hi), axis=1)


def box_pixels(depth: np.ndarray, intrinsics: Intrinsics, depth_scale: float, camera_to_base: np.ndarray,
               box_min: np.ndarray, box_max: np.ndarray,
               mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points (N, 3) float64 metres and flat pixel indices (N,) of the valid (optionally masked)
    depth pixels inside the axis-aligned base-frame box, in row-major pixel order.

    The same points as :func:`back_project`, :func:`transform_points` and :func:`crop_to_box` in
    turn (to 1e-15 m: the rotation is summed per coordinate instead of by a matrix product), at
    a fraction of the cost: the base-frame height is computed first, on the whole pixel grid, and
    the box's z range, which cuts the table away, leaves few pixels to compute x and y of.
    """
    points, pixel_index, _ = _box_points(depth, intrinsics, depth_scale, camera_to_base, box_min, box_max, mask)
    return points, pixel_index


def _box_points(depth: np.ndarray, intrinsics: Intrinsics, depth_scale: float, camera_to_base: np.ndarray,
                box_min: np.ndarray, box_max: np.ndarray,
                mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`box_pixels` and the number of valid (masked) pixels before the box."""
    depth = _check_depth(depth)
    T = _check_transform(camera_to_base)
    if depth_scale <= 0:
        raise ValueError(f"depth_scale: expected > 0 metres per unit, got {depth_scale}")
    lo = np.asarray(box_min, dtype=np.float64).reshape(3)
    hi = np.asarray(box_max, dtype=np.float64).reshape(3)
    if np.any(hi < lo):
        raise ValueError(f"workspace box: expected box_min <= box_max, got {lo.tolist()} and {hi.tolist()}")
    valid = _valid_pixels(depth, mask)
    height_px, width_px = depth.shape
    rot, shift = T[:3, :3], T[:3, 3]
    # On the whole image grid (cheaper than gathering the valid pixels first), with the
    # arithmetic of back_project per pixel: x = (u - cx) * z / fx.
    z = depth.astype(np.float64) * depth_scale
    x = (np.arange(width_px) - intrinsics.cx)[None, :] * z / intrinsics.fx
    y = (np.arange(height_px) - intrinsics.cy)[:, None] * z / intrinsics.fy

    def base(k: int, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        return x * rot[k, 0] + y * rot[k, 1] + z * rot[k, 2] + shift[k]

    height = base(2, x, y, z)
    flat = np.flatnonzero(valid & (height >= lo[2]) & (height <= hi[2]))
    x, y, z, height = x.ravel()[flat], y.ravel()[flat], z.ravel()[flat], height.ravel()[flat]
    bx, by = base(0, x, y, z), base(1, x, y, z)
    keep = np.flatnonzero((bx >= lo[0]) & (bx <= hi[0]) & (by >= lo[1]) & (by <= hi[1]))
    return np.stack([bx[keep], by[keep], height[keep]], axis=1), flat[keep].astype(np.int64), int(valid.sum())


def pixel_mask(pixel_index: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 mask, 1 at the flat pixel indices ``v * W + u``."""
    mask = np.zeros(int(np.prod(shape)), np.uint8)
    mask[pixel_index] = 1
    return mask.reshape(shape)


def drop_small_components(mask: np.ndarray, min_area_px: int) -> np.ndarray:
    """(H, W) uint8 copy of ``mask`` without its 8-connected components smaller than ``min_area_px``.

    Depth speckle on a table top survives a height threshold in clumps of a few pixels;
    a bag, and even a thin handle seen over a few centimetres, is one large component.
    """
    mask = (np.asarray(mask) != 0).astype(np.uint8)
    if min_area_px <= 1:
        return mask
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    large = stats[:, cv2.CC_STAT_AREA] >= min_area_px
    large[0] = False  # label 0 is the background
    return large[labels].astype(np.uint8)


def remove_statistical_outliers(points: np.ndarray, nb_neighbors: int, std_ratio: float) -> np.ndarray:
    """Indices (M,) of the inliers of open3d's statistical outlier removal.

    A point is an outlier when its mean distance to its ``nb_neighbors`` nearest neighbours
    exceeds the cloud-wide mean of that quantity by more than ``std_ratio`` standard
    deviations. Clouds with no more than ``nb_neighbors`` points are returned whole.
    """
    if nb_neighbors < 1 or std_ratio <= 0:
        raise ValueError(f"outlier removal: expected nb_neighbors >= 1 and std_ratio > 0, got {nb_neighbors}, {std_ratio}")
    n = len(points)
    if n <= nb_neighbors:
        return np.arange(n)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    return np.asarray(kept, dtype=np.int64)


def image_statistical_outliers(
    depth: np.ndarray,
    valid: np.ndarray,
    intrinsics: Intrinsics,
    depth_scale: float,
    window_radius: int,
    std_ratio: float,
) -> np.ndarray:
    """Vectorised statistical outlier removal on the depth image grid; (H, W) bool inliers.

    The same statistic as open3d's, with the k nearest neighbours replaced by the valid
    pixels of the (2r+1)^2 window (for a depth image these are the 3-D neighbours, except
    across depth edges, which is what should be caught): a valid pixel is an outlier when
    its mean 3-D distance to them exceeds the mean over all valid pixels by more than
    ``std_ratio`` standard deviations, or when it has no valid neighbour. Only the bounding
    box of ``valid`` is processed, so the cost follows the object size.
    """
    if window_radius < 1 or std_ratio <= 0:
        raise ValueError(f"outlier removal: expected window_radius >= 1 and std_ratio > 0, got {window_radius}, {std_ratio}")
    depth = _check_depth(depth)
    valid = np.asarray(valid, dtype=bool)
    out = np.zeros(depth.shape, bool)
    rows, cols = np.nonzero(np.any(valid, axis=1))[0], np.nonzero(np.any(valid, axis=0))[0]
    if len(rows) == 0:
        return out
    r = window_radius
    v0, v1 = max(rows[0] - r, 0), min(rows[-1] + r + 1, depth.shape[0])
    u0, u1 = max(cols[0] - r, 0), min(cols[-1] + r + 1, depth.shape[1])
    ok = valid[v0:v1, u0:u1] & (depth[v0:v1, u0:u1] > 0)
    z = depth[v0:v1, u0:u1].astype(np.float32) * np.float32(depth_scale)
    uu = (np.arange(u0, u1, dtype=np.float32) - intrinsics.cx) / intrinsics.fx
    vv = (np.arange(v0, v1, dtype=np.float32) - intrinsics.cy) / intrinsics.fy
    h, w = ok.shape
    # x, y, z planes padded by 2r: the distances below are computed on the r-padded grid.
    planes = [np.pad(c, 2 * r) for c in (z * uu[None, :], z * vv[:, None], z)]
    pad_ok = np.pad(ok, r)
    offsets = [(dv, du) for dv in range(-r, r + 1) for du in range(-r, r + 1) if (dv, du) != (0, 0)]
    # The distance from p to p + o is the distance from p + o to p: each of the offsets after
    # (0, 0) is computed once, on the r-padded grid (index q = p + r), and read shifted for -o.
    # Per channel (dx^2 + dy^2) + dz^2 in float32, the order np.linalg.norm sums them in.
    forward = {}
    for dv, du in offsets[len(offsets) // 2:]:
        dx, dy, dz = (c[r + dv:r + dv + h + 2 * r, r + du:r + du + w + 2 * r] - c[r:r + h + 2 * r, r:r + w + 2 * r]
                      for c in planes)
        forward[(dv, du)] = np.sqrt(dx * dx + dy * dy + dz * dz)
    dist_sum = np.zeros((h, w), np.float32)
    count = np.zeros((h, w), np.int32)
    for dv, du in offsets:
        n_ok = pad_ok[r + dv : r + dv + h, r + du : r + du + w] & ok
        if (dv, du) in forward:
            d = forward[(dv, du)][r:r + h, r:r + w]
        else:
            d = forward[(-dv, -du)][r + dv:r + dv + h, r + du:r + du + w]
        dist_sum += np.where(n_ok, d, 0.0)
        count += n_ok
    has = ok & (count > 0)
    mean_d = np.where(has, dist_sum / np.maximum(count, 1), np.inf)
    vals = mean_d[has]
    if vals.size:
        limit = vals.mean() + std_ratio * vals.std()
        out[v0:v1, u0:u1] = has & (mean_d <= limit)
    return out


def farthest_point_sample(points: np.ndarray, n_samples: int, bucket_height: int, start_index: int = 0) -> np.ndarray:
    """Indices (n_samples,) of a farthest point sample of (N, 3) points, N >= n_samples.

    Uses ``fpsample.bucket_fps_kdline_sampling`` (exact FPS accelerated by a KD-tree of
    height ``bucket_height``); deterministic for a fixed ``start_index``.
    """
    n = len(points)
    if n_samples < 1 or n < n_samples:
        raise ValueError(f"farthest point sampling: need 1 <= n_samples <= N, got n_samples={n_samples}, N={n}")
    if n == n_samples:
        return np.arange(n)
    pts = np.ascontiguousarray(points, dtype=np.float32)
    idx = fpsample.bucket_fps_kdline_sampling(pts, n_samples, h=bucket_height, start_idx=start_index)
    return np.asarray(idx, dtype=np.int64)


@dataclass(frozen=True)
class Cloud:
    """A bag point cloud of exactly ``n_points`` points in the base frame.

    Attributes:
        points: (n_points, 3) float32 base-frame metres; zeros when ``n_unique == 0``.
        pixel_index: (n_points,) int64 flat pixel index (v * W + u) of each point; -1 for
            the zero-filled points of an empty cloud.
        valid: True when at least ``min_points`` distinct points survived filtering.
        resampled: True when fewer than ``n_points`` distinct points were available and
            the cloud was filled by sampling them again with replacement (duplicates).
        n_unique: number of distinct points in ``points``.
        counts: point counts after each step: "masked", "cropped", "thinned" (after the
            image outlier removal, if used, and the stride), "inliers" (final).
    """

    points: np.ndarray
    pixel_index: np.ndarray
    valid: bool
    resampled: bool
    n_unique: int
    counts: dict[str, int]


def build_cloud(
    depth: np.ndarray,
    mask: np.ndarray | None,
    intrinsics: Intrinsics,
    depth_scale: float,
    camera_to_base: np.ndarray,
    params: CloudParams,
    rng: np.random.Generator,
) -> Cloud:
    """Bag point cloud of exactly ``n_points`` base-frame points from one depth frame.

    Steps: back-project the masked valid depth, transform with ``camera_to_base``, keep
    points inside the workspace box (base frame), remove statistical outliers (FPS would
    otherwise pick stray depth pixels first), thin by a regular stride to at most
    ``max_points_before_filter`` points (bounds the FPS cost; the stride keeps the pixel
    grid's spatial uniformity), then farthest point sampling to ``n_points``.
    ``outlier_method`` "image" runs :func:`image_statistical_outliers` on all cropped
    pixels (fast); "open3d" runs :func:`remove_statistical_outliers` on the thinned points.

    With fewer than ``n_points`` inliers (but at least one), all of them are kept and
    ``n_points - n`` more are drawn uniformly with replacement from them using ``rng``;
    ``resampled`` is then True and ``valid`` says whether ``n >= min_points``. An empty
    cloud gives zeros, ``pixel_index`` -1 and ``valid`` False.

    Args:
        depth: (H, W) integer depth image; mask: (H, W) bag mask (non-zero = bag) or None.
        intrinsics, depth_scale: see :func:`back_project`.
        camera_to_base: (4, 4) camera-to-base transform (OpenCV camera convention).
        params: the knobs (params.yaml ``track.cloud``): n_points (n_pc), workspace box
            (base frame, m), FPS budget, outlier removal, min_points; see :class:`CloudParams`.
        rng: generator used only for the with-replacement fill.
    """
    n_points = params.n_points
    max_points_before_filter = params.max_points_before_filter
    outlier_method = params.outlier_method
    if n_points < 1:
        raise ValueError(f"track.cloud.n_points: expected >= 1, got {n_points}")
    if max_points_before_filter < n_points:
        raise ValueError(
            f"track.cloud.max_points_before_filter: expected >= n_points={n_points}, got {max_points_before_filter}"
        )
    if not 1 <= params.min_points <= n_points:
        raise ValueError(f"track.cloud.min_points: expected 1..{n_points}, got {params.min_points}")
    if outlier_method not in OUTLIER_METHODS:
        raise ValueError(f"track.cloud.outlier_method: expected one of {OUTLIER_METHODS}, got {outlier_method!r}")
    counts: dict[str, int] = {}
    base_pts, pix, counts["masked"] = _box_points(depth, intrinsics, depth_scale, camera_to_base,
                                                  params.workspace_min, params.workspace_max, mask)
    counts["cropped"] = len(base_pts)
    if outlier_method == "image":
        valid = np.zeros(np.asarray(depth).size, bool)
        valid[pix] = True
        inl = image_statistical_outliers(
            depth, valid.reshape(np.asarray(depth).shape), intrinsics, depth_scale, params.outlier_window_radius,
            params.outlier_std_ratio,
        ).ravel()[pix]
        base_pts, pix = base_pts[inl], pix[inl]
    if len(base_pts) > max_points_before_filter:
        stride = int(np.ceil(len(base_pts) / max_points_before_filter))
        base_pts, pix = base_pts[::stride], pix[::stride]
    counts["thinned"] = len(base_pts)
    if outlier_method == "open3d":
        kept = remove_statistical_outliers(base_pts, params.outlier_neighbors, params.outlier_std_ratio)
        base_pts, pix = base_pts[kept], pix[kept]
    n = len(base_pts)
    counts["inliers"] = n
    if n == 0:
        log.debug("empty cloud after filtering: counts %s", counts)
        return Cloud(
            points=np.zeros((n_points, 3), np.float32),
            pixel_index=np.full(n_points, -1, np.int64),
            valid=False,
            resampled=True,
            n_unique=0,
            counts=counts,
        )
    if n >= n_points:
        idx = farthest_point_sample(base_pts, n_points, params.fps_bucket_height)
        resampled = False
        n_unique = n_points
    else:
        idx = np.concatenate([np.arange(n), rng.integers(0, n, size=n_points - n)])
        resampled = True
        n_unique = n
    return Cloud(
        points=base_pts[idx].astype(np.float32),
        pixel_index=pix[idx],
        valid=n_unique >= params.min_points,
        resampled=resampled,
        n_unique=n_unique,
        counts=counts,
    )


def lookup_depth(
    depth: np.ndarray,
    points_xy: np.ndarray,
    depth_scale: float,
    window_radius: int,
    min_valid: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Robust depth at sub-pixel image points: median of the valid depth in a square window.

    Args:
        depth: (H, W) integer depth image (0 = no return).
        points_xy: (N, 2) pixel coordinates (u, v).
        depth_scale: metres per depth unit.
        window_radius: the window is (2r+1) x (2r+1) pixels around the rounded point.
        min_valid: least number of valid depth pixels in the window (>= 1).

    Returns:
        z: (N,) float64 metres (NaN where invalid); valid: (N,) bool. Points outside the
        image or with fewer than ``min_valid`` valid pixels are invalid.
    """
    depth = _check_depth(depth)
    if window_radius < 0 or min_valid < 1:
        raise ValueError(f"depth lookup: expected window_radius >= 0 and min_valid >= 1, got {window_radius}, {min_valid}")
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    h, w = depth.shape
    z = np.full(len(pts), np.nan)
    finite = np.all(np.isfinite(pts), axis=1)
    uv = np.zeros((len(pts), 2), np.int64)
    uv[finite] = np.rint(pts[finite]).astype(np.int64)
    inside = finite & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    r = window_radius
    offs = np.arange(-r, r + 1)
    # One (N, k, k) gather instead of a Python loop per point; out-of-image taps read as 0.
    cols = uv[:, 0, None, None] + offs[None, None, :]
    rows = uv[:, 1, None, None] + offs[None, :, None]
    in_img = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    patch = np.where(in_img, depth[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)], 0).astype(np.float64)
    patch = patch.reshape(len(pts), -1)
    patch[patch <= 0] = np.nan
    n_valid = np.sum(np.isfinite(patch), axis=1)
    ok = inside & (n_valid >= min_valid)
    if np.any(ok):
        z[ok] = _row_nanmedian(patch[ok], n_valid[ok]) * depth_scale
    return z, ok


def _row_nanmedian(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``np.nanmedian(values, axis=1)`` of (N, K) float64 rows holding ``counts`` (N,) >= 1 finite values each, bit
    for bit: numpy's small-array path also sorts and halves the sum of the low and high middle values (the same
    value twice for an odd count), through masked arrays at about 10x the cost (the tracker looks up 10 points twice
    per control step)."""
    ordered = np.sort(values, axis=1)  # NaN sorts last
    high = counts // 2
    low = np.where(counts % 2 == 1, high, high - 1)
    rows = np.arange(len(values))
    return (ordered[rows, low] + ordered[rows, high]) / 2.0


def lift_keypoints(
    points_xy: np.ndarray,
    visible: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    depth_scale: float,
    camera_to_base: np.ndarray,
    window_radius: int,
    min_valid: int,
) -> tuple[np.ndarray, np.ndarray]:
    """3-D keypoints in the base frame from 2-D tracks and depth.

    Args:
        points_xy: (N, 2) pixel coordinates (u, v); visible: (N,) bool tracker visibility.
        depth, intrinsics, depth_scale, camera_to_base: as in :func:`build_cloud`.
        window_radius, min_valid: see :func:`lookup_depth`.

    Returns:
        keypoints: (N, 3) float64 base-frame metres, NaN where invalid.
        valid: (N,) bool: visible and with a robust depth.
    """
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    vis = np.asarray(visible, dtype=bool).reshape(-1)
    if len(vis) != len(pts):
        raise ValueError(f"visible: expected {len(pts)} flags like points_xy, got {len(vis)}")
    z, ok = lookup_depth(depth, pts, depth_scale, window_radius, min_valid)
    ok &= vis
    cam = np.full((len(pts), 3), np.nan)
    cam[:, 0] = (pts[:, 0] - intrinsics.cx) * z / intrinsics.fx
    cam[:, 1] = (pts[:, 1] - intrinsics.cy) * z / intrinsics.fy
    cam[:, 2] = z
    out = np.full((len(pts), 3), np.nan)
    if np.any(ok):
        out[ok] = transform_points(camera_to_base, cam[ok])
    return out, ok


def keypoint_visibility(
    keypoints: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    depth_scale: float,
    camera_to_base: np.ndarray,
    window_radius: int,
    tolerance_m: float,
) -> np.ndarray:
    """Which known 3-D keypoints the camera sees: the ground truth of a validity signal.

    A keypoint is seen when it projects into the image and some depth return within
    ``window_radius`` pixels of its projection lies within ``tolerance_m`` of its own depth;
    otherwise something is in front of it (an arm, a hand, the bag) or it is out of view.

    Args:
        keypoints: (N, 3) base-frame metres (e.g. the simulator's true keypoints; NaN: not seen).
        depth, intrinsics, depth_scale, camera_to_base: as in :func:`build_cloud`.

    Returns:
        (N,) bool.
    """
    pts = np.asarray(keypoints, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(pts).all(axis=1)
    cam = transform_points(np.linalg.inv(_check_transform(camera_to_base)), np.where(finite[:, None], pts, 0.0))
    z = cam[:, 2]
    ahead = finite & (z > 0)
    safe_z = np.where(ahead, z, 1.0)
    u = np.round(intrinsics.fx * cam[:, 0] / safe_z + intrinsics.cx).astype(np.int64)
    v = np.round(intrinsics.fy * cam[:, 1] / safe_z + intrinsics.cy).astype(np.int64)
    height, width = depth.shape
    seen = np.zeros(len(pts), bool)
    for k in np.flatnonzero(ahead & (u >= 0) & (u < width) & (v >= 0) & (v < height)):
        window = depth[max(v[k] - window_radius, 0):v[k] + window_radius + 1,
                       max(u[k] - window_radius, 0):u[k] + window_radius + 1].astype(np.float64) * depth_scale
        seen[k] = bool(np.any((window > 0) & (np.abs(window - z[k]) <= tolerance_m)))
    return seen


def attach_to_cloud(
    keypoints: np.ndarray, valid: np.ndarray, cloud_points: np.ndarray, max_distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest cloud point of each 3-D keypoint: the contrastive correspondence labels.

    Args:
        keypoints: (N, 3) base-frame metres; valid: (N,) bool.
        cloud_points: (P, 3) base-frame cloud (e.g. :attr:`Cloud.points`).
        max_distance: metres; a keypoint farther than this from every cloud point gets
            no label (it is not on the segmented bag surface).

    Returns:
        index: (N,) int64 cloud index, -1 where invalid; distance: (N,) float64 metres
        (NaN where the keypoint is invalid).
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 3)
    ok = np.asarray(valid, dtype=bool).reshape(-1).copy()
    cloud = np.asarray(cloud_points, dtype=np.float64).reshape(-1, 3)
    index = np.full(len(kp), -1, np.int64)
    dist = np.full(len(kp), np.nan)
    if len(cloud) == 0 or not np.any(ok):
        return index, dist
    d2 = np.sum((kp[ok, None, :] - cloud[None, :, :]) ** 2, axis=2)
    nearest = np.argmin(d2, axis=1)
    dist[ok] = np.sqrt(d2[np.arange(len(nearest)), nearest])
    index[ok] = nearest
    too_far = ok & (dist > max_distance)
    index[too_far] = -1
    return index, dist
