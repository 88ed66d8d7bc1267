"""Synthetic images, cameras and depth for the perception tests."""

from __future__ import annotations

import cv2
import numpy as np


def textured_image(height: int, width: int, seed: int, blur_sigma: float = 1.5) -> np.ndarray:
    """(H, W, 3) uint8 smooth random texture (blurred noise, contrast-stretched)."""
    rng = np.random.default_rng(seed)
    noise = rng.random((height, width, 3)).astype(np.float32)
    img = cv2.GaussianBlur(noise, (0, 0), blur_sigma)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def warp(img: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply a (2, 3) affine map (source pixel -> destination pixel) with reflected borders."""
    h, w = img.shape[:2]
    return cv2.warpAffine(img, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


FX = FY = 615.0
CX, CY = 319.5, 239.5


def looking_down_camera(height_m: float, tilt_deg: float) -> np.ndarray:
    """camera_to_base of an OpenCV camera ``height_m`` above the base origin, pitched
    ``tilt_deg`` from straight down (z forward looks at the table z = 0)."""
    a = np.deg2rad(tilt_deg)
    # Straight down: camera x = base x, camera y = base -y, camera z = base -z.
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = down @ tilt
    T[:3, 3] = [0.0, 0.0, height_m]
    return T


def render_plane_depth(camera_to_base: np.ndarray, plane_z: float, depth_scale: float, shape=(480, 640)) -> np.ndarray:
    """uint16 depth image of the horizontal base-frame plane z = plane_z (0 where missed)."""
    h, w = shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], axis=-1)
    R, t = camera_to_base[:3, :3], camera_to_base[:3, 3]
    dir_z = rays @ R[2]  # base-frame z component of each ray (per unit camera z)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (plane_z - t[2]) / dir_z
    z[~np.isfinite(z) | (z <= 0)] = 0
    return np.rint(z / depth_scale).astype(np.uint16)


DEPTH_SCALE = 0.001  # metres per depth unit of the synthetic depth images (millimetres, like a D435)
