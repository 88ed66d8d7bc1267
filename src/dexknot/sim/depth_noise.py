"""D435-like depth imperfections on a clean planar depth image.

Model (active stereo): disparity d = f * B / z (px). Noise is added to the disparity
(Gaussian, ``disparity_noise_px``), which is then quantised to the sub-pixel step of the
matcher (``subpixel_step_px``), so depth noise and quantisation both grow as z^2, like a
D435 (about 2 mm at 0.8 m with the defaults). Pixels on depth discontinuities lose their
return with probability ``edge_dropout`` (stereo occlusion / matching failure at edges),
a small fraction of random pixels have no return, and returns outside
[min_range, max_range] are dropped. Output is uint16 in depth units (0 = no return).
"""

from __future__ import annotations

import cv2
import numpy as np

from dexknot.config import SynthDepthNoiseParams


def to_depth_units(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Metres -> uint16 depth units (rounded), 0 stays 0; values beyond uint16 become 0."""
    units = np.rint(depth_m / depth_scale)
    units[(units < 0) | (units > np.iinfo(np.uint16).max) | ~np.isfinite(units)] = 0
    return units.astype(np.uint16)


def apply_depth_noise(depth_m: np.ndarray, focal_px: float, params: SynthDepthNoiseParams,
                      rng: np.random.Generator) -> np.ndarray:
    """Apply the imperfections.

    Args:
        depth_m: (H, W) float planar depth in metres, 0 = no return.
        focal_px: focal length of the depth camera (px).
        rng: generator (seeded per frame by the caller, for reproducibility).
    Returns:
        (H, W) float32 metres, 0 = no return.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    valid = depth > 0
    fb = np.float32(focal_px * params.baseline)
    # In place where a temporary is not needed: this runs on every rendered frame of an episode. Pixels without a
    # return get a meaningless disparity (inf, or NaN for bad input) at no cost: `ok` leaves them out.
    with np.errstate(divide="ignore", invalid="ignore"):
        disparity = np.divide(fb, depth)
        noise = rng.standard_normal(depth.shape, dtype=np.float32)
        noise *= np.float32(params.disparity_noise_px)
        disparity += noise
        if params.subpixel_step_px > 0:
            step = np.float32(params.subpixel_step_px)
            disparity /= step
            np.round(disparity, out=disparity)
            disparity *= step
        ok = valid & (disparity > 0)
        out = np.divide(fb, disparity)
    # Edges: a large jump to any 4-neighbour marks a discontinuity; a band around it drops out.
    jump = np.zeros(depth.shape, dtype=bool)
    dz_x = cv2.absdiff(depth[:, 1:], depth[:, :-1]) > params.edge_threshold
    dz_y = cv2.absdiff(depth[1:], depth[:-1]) > params.edge_threshold
    jump[:, 1:] |= dz_x
    jump[:, :-1] |= dz_x
    jump[1:, :] |= dz_y
    jump[:-1, :] |= dz_y
    if params.edge_width_px > 1:
        size = 2 * (params.edge_width_px - 1) + 1
        jump = cv2.dilate(jump.view(np.uint8), np.ones((size, size), np.uint8)).view(bool)
    uniform = rng.random(depth.shape, dtype=np.float32)
    # One uniform draw serves both: edge pixels drop below edge_dropout, others below missing_rate (both compared
    # in float32, as numpy compares a float32 array with a Python float).
    threshold = np.where(jump, np.float32(params.edge_dropout), np.float32(params.missing_rate))
    drop = uniform < threshold
    drop |= ~ok
    with np.errstate(invalid="ignore"):
        drop |= (out < params.min_range) | (out > params.max_range)
    np.copyto(out, np.float32(0.0), where=drop)
    return out
