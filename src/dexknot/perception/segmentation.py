"""Bag segmentation behind one interface, with a classical, offline default.

Interface (:class:`Segmenter`): ``first_frame(rgb, depth, prompt) -> mask`` once per video,
then ``propagate(rgb, depth) -> mask`` for every later frame. A segmenter is the pair of a
first-frame back-end (:class:`FirstFrameSegmenter`) and a propagation back-end
(:class:`MaskPropagator`), so SAM / SAM2 (first frame) and Cutie (propagation) can be mixed
with the classical ones (see ``dexknot.perception.backends``).

Classical back-end (:class:`ClassicalSegmenter`), per frame:
1. table removal: the dominant plane of the depth cloud (seeded numpy RANSAC, see
   :func:`ransac_plane`; open3d's ``segment_plane`` is multi-threaded and gave different
   planes for the same seed and points from one call to the next, which broke the
   byte-identical outputs of the ``track`` stage)
   is the table; pixels less than ``min_height_m`` above it, or without depth, are dropped;
2. first frame: the above-table connected components holding a prompt keypoint (or lying
   mostly inside the box) propose the bag; OpenCV GrabCut inside it (proposal = probable
   background, discs around the keypoints = sure foreground, so the bag's colour model
   starts from the prompt alone) keeps what looks like the seeded bag and drops the rest
   (a hand touching it); morphology (open + close) and the
   same component rule give the mask;
3. colour model for propagation: a Lab histogram of the first mask against the other
   pixels with depth gives p(bag | colour) per pixel; pixels below
   ``colour_threshold`` are dropped;
4. propagation: the same test on the new frame, keeping the whole components that touch
   the previous mask widened by ``propagate_margin_px``; the colour model stays the first frame's
   (no drift), the plane is refitted every ``plane_refit_every`` frames (moving camera).
Masks are (H, W) uint8, 1 = bag, 0 = background.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from dexknot.config.perception import ClassicalSegmenterParams
from dexknot.core.camera import Intrinsics

log = logging.getLogger(__name__)

_RANSAC_BLOCK = 4096  # points scored per block in ransac_plane (memory bound, not a knob)


@dataclass(frozen=True)
class SegmentationPrompt:
    """The annotation that seeds the first-frame segmentation.

    Attributes:
        box: optional (u0, v0, u1, v1) pixel box around the bag.
        points_xy: optional (N, 2) pixel points (u, v) on the bag (the annotated keypoints).
    At least one of the two must be given.
    """

    box: tuple[float, float, float, float] | None = None
    points_xy: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.box is None and self.points_xy is None:
            raise ValueError("segmentation prompt: expected a box, keypoints or both, got neither")
        if self.box is not None:
            u0, v0, u1, v1 = (float(x) for x in self.box)
            if not (u1 > u0 and v1 > v0):
                raise ValueError(f"segmentation prompt: box must be (u0, v0, u1, v1) with u1 > u0, v1 > v0, got {self.box}")
        if self.points_xy is not None:
            pts = np.asarray(self.points_xy, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
                raise ValueError(f"segmentation prompt: points_xy must be (N, 2) with N >= 1, got shape {pts.shape}")


@runtime_checkable
class FirstFrameSegmenter(Protocol):
    """Segments the bag on the first frame from the annotation prompt."""

    def segment(self, rgb: np.ndarray, depth: np.ndarray | None, prompt: SegmentationPrompt) -> np.ndarray:
        """(H, W) uint8 mask (1 = bag) of (H, W, 3) uint8 RGB and (H, W) depth units."""


@runtime_checkable
class MaskPropagator(Protocol):
    """Carries a mask from frame to frame, online."""

    def start(self, rgb: np.ndarray, depth: np.ndarray | None, mask: np.ndarray) -> None:
        """Take the first frame and its mask."""

    def propagate(self, rgb: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        """(H, W) uint8 mask of the next frame."""


class Segmenter:
    """The segmentation interface used by the ``track`` stage: first frame, then propagation.

    Args:
        first: the first-frame back-end; propagator: the propagation back-end.
    """

    def __init__(self, first: FirstFrameSegmenter, propagator: MaskPropagator):
        self.first = first
        self.propagator = propagator
        self._started = False

    def first_frame(self, rgb: np.ndarray, depth: np.ndarray | None, prompt: SegmentationPrompt) -> np.ndarray:
        """Segment frame 0 from the prompt and start propagation; (H, W) uint8 mask."""
        mask = np.asarray(self.first.segment(rgb, depth, prompt), dtype=np.uint8)
        self.propagator.start(rgb, depth, mask)
        self._started = True
        return mask

    def propagate(self, rgb: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        """Mask of the next frame; (H, W) uint8."""
        if not self._started:
            raise RuntimeError("Segmenter.propagate called before first_frame")
        return np.asarray(self.propagator.propagate(rgb, depth), dtype=np.uint8)


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected (H, W, 3) uint8, got shape {rgb.shape} dtype {rgb.dtype}")
    return rgb


def ransac_plane(points: np.ndarray, distance: float, iterations: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Dominant plane of (N, 3) points by RANSAC, all hypotheses scored at once.

    Returns the plane (a, b, c, d) with unit normal (a*x + b*y + c*z + d = 0) of the
    hypothesis with the most points within ``distance`` (the first on a tie), and the
    (N,) bool inlier mask. Deterministic for a given ``rng`` state.
    """
    pts = np.asarray(points, dtype=np.float64)
    picks = rng.integers(0, len(pts), size=(iterations, 3))
    a, b, c = pts[picks[:, 0]], pts[picks[:, 1]], pts[picks[:, 2]]
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    usable = length > 1e-12  # three collinear (or repeated) points define no plane
    normals = normals[usable] / length[usable, None]
    offsets = -np.sum(normals * a[usable], axis=1)
    if len(normals) == 0:
        return np.array([0.0, 0.0, 1.0, 0.0]), np.zeros(len(pts), bool)
    counts = np.zeros(len(normals), np.int64)
    # Score in blocks of points so memory stays ~ block x iterations.
    for start in range(0, len(pts), _RANSAC_BLOCK):
        block = pts[start : start + _RANSAC_BLOCK]
        counts += np.sum(np.abs(block @ normals.T + offsets) <= distance, axis=0)
    best = int(np.argmax(counts))
    inliers = np.abs(pts @ normals[best] + offsets[best]) <= distance
    return np.array([*normals[best], offsets[best]]), inliers


class ClassicalSegmenter:
    """Depth + colour + connected-components bag segmenter (both first frame and propagation).

    Args:
        params: see :class:`ClassicalSegmenterParams` (params.yaml ``track.segmentation.classical``).
        intrinsics: pinhole intrinsics of the (depth-aligned) colour camera.
        depth_scale: metres per depth unit of the depth images (from the recording's metadata).
    """

    def __init__(self, params: ClassicalSegmenterParams, intrinsics: Intrinsics, depth_scale: float):
        if not depth_scale > 0:
            raise ValueError(f"depth_scale: expected > 0 metres per depth unit, got {depth_scale}")
        self.params = params
        self.depth_scale = float(depth_scale)
        self.intrinsics = intrinsics
        self._plane: np.ndarray | None = None
        self._ratio_hist: np.ndarray | None = None
        self._prev_mask: np.ndarray | None = None
        self._frames_since_fit = 0
        self._seeded = False  # segment() fitted plane and colour for the video being started
        self._rays: tuple[np.ndarray, np.ndarray] | None = None
        r = params.morph_radius_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)) if r > 0 else None
        m = params.propagate_margin_px
        self._band_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1))

    # -- geometry -----------------------------------------------------------------------
    def _ray_maps(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        if self._rays is None or self._rays[0].shape != shape:
            h, w = shape
            k = self.intrinsics
            xs = ((np.arange(w, dtype=np.float32) - k.cx) / k.fx)[None, :].repeat(h, 0)
            ys = ((np.arange(h, dtype=np.float32) - k.cy) / k.fy)[:, None].repeat(w, 1)
            self._rays = (xs, ys)
        return self._rays

    def _metres(self, depth: np.ndarray) -> np.ndarray:
        z = depth.astype(np.float32) * np.float32(self.depth_scale)
        z[z > self.params.max_depth_m] = 0.0
        return z

    def fit_plane(self, depth: np.ndarray) -> np.ndarray | None:
        """Table plane (a, b, c, d) in the camera frame, unit normal pointing to the camera.

        Signed height of a camera-frame point p above the table is ``a*x + b*y + c*z + d``.
        Returns None when there are too few depth points.
        """
        p = self.params
        z = self._metres(np.asarray(depth))
        xs, ys = self._ray_maps(z.shape)
        valid = np.flatnonzero(z > 0)
        if len(valid) < 3:
            return None
        stride = max(1, len(valid) // p.plane_sample_points)
        idx = valid[::stride]
        zz = z.ravel()[idx]
        pts = np.stack([xs.ravel()[idx] * zz, ys.ravel()[idx] * zz, zz], axis=1).astype(np.float64)
        model, inliers = ransac_plane(pts, p.plane_distance_m, p.plane_ransac_iterations,
                                      np.random.default_rng(p.seed))
        inl = pts[inliers]
        # Least-squares refinement on the inliers: the RANSAC model is from 3 points only.
        centroid = inl.mean(axis=0)
        normal = np.linalg.svd(inl - centroid, full_matrices=False)[2][2]
        d = -float(normal @ centroid)
        if d < 0:  # the camera (origin) must be on the positive side
            normal, d = -normal, -d
        log.debug("table plane %s (RANSAC %s), %d inliers of %d", (normal, d), model, len(inl), len(pts))
        return np.array([*normal, d])

    def _above_table(self, depth: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
        if depth is None:
            return np.ones(shape, bool)
        z = self._metres(np.asarray(depth))
        if self._plane is None:
            return z > 0
        xs, ys = self._ray_maps(z.shape)
        a, b, c, d = self._plane
        height = z * (a * xs + b * ys + c) + d
        return (z > 0) & (height >= self.params.min_height_m)

    # -- colour -------------------------------------------------------------------------
    def _lab(self, rgb: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB)

    def _fit_colour(self, lab: np.ndarray, seed: np.ndarray, valid: np.ndarray) -> None:
        bins = list(self.params.colour_bins)
        ranges = [0, 256, 0, 256, 0, 256]
        fg_mask = (seed & valid).astype(np.uint8)
        bg_mask = (~seed & valid).astype(np.uint8)
        if not fg_mask.any():
            fg_mask = seed.astype(np.uint8)
        fg = cv2.calcHist([lab], [0, 1, 2], fg_mask, bins, ranges)
        bg = cv2.calcHist([lab], [0, 1, 2], bg_mask, bins, ranges)
        if self.params.colour_smoothing_bins > 0:
            fg = gaussian_filter(fg, self.params.colour_smoothing_bins, mode="constant")
            bg = gaussian_filter(bg, self.params.colour_smoothing_bins, mode="constant")
        fg /= max(float(fg.sum()), 1e-12)
        bg /= max(float(bg.sum()), 1e-12)
        # p(bag | colour) with equal class priors (robust to the seed region's size) and a
        # pseudo-count per bin: a colour seen in neither histogram scores 0.5, so a sparse
        # seed does not reject the bag's unseen texture colours, while colours seen only
        # outside the seed (the hand, clutter) score near 0.
        a = self.params.colour_prior
        self._ratio_hist = ((fg + a) / (fg + bg + 2.0 * a)).astype(np.float32)

    def _colour_ok(self, lab: np.ndarray) -> np.ndarray:
        assert self._ratio_hist is not None
        bins = self.params.colour_bins
        idx = [(lab[..., c].astype(np.int32) * bins[c]) >> 8 for c in range(3)]
        prob = self._ratio_hist[idx[0], idx[1], idx[2]]
        return prob >= self.params.colour_threshold

    def _clean(self, mask: np.ndarray) -> np.ndarray:
        m = mask.astype(np.uint8)
        if self._kernel is not None:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, self._kernel)
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, self._kernel)
        return m

    # -- first frame --------------------------------------------------------------------
    def _seed_region(self, shape: tuple[int, int], prompt: SegmentationPrompt) -> np.ndarray:
        seed = np.zeros(shape, np.uint8)
        if prompt.points_xy is not None:
            for u, v in np.rint(np.asarray(prompt.points_xy, dtype=np.float64)).astype(int):
                cv2.circle(seed, (int(u), int(v)), self.params.seed_radius_px, 1, -1)
        if prompt.box is not None and prompt.points_xy is None:
            u0, v0, u1, v1 = (int(round(float(x))) for x in prompt.box)
            seed[max(v0, 0) : max(v1 + 1, 0), max(u0, 0) : max(u1 + 1, 0)] = 1
        return seed.astype(bool)

    def _prompted_components(self, candidate: np.ndarray, prompt: SegmentationPrompt) -> np.ndarray:
        """Components of ``candidate`` holding a prompt keypoint or lying mostly in the box."""
        n, labels, stats, _ = cv2.connectedComponentsWithStats(candidate, connectivity=8)
        keep = np.zeros(n, bool)
        h, w = candidate.shape
        if prompt.points_xy is not None:
            uv = np.rint(np.asarray(prompt.points_xy, dtype=np.float64)).astype(int)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            keep[labels[uv[ok, 1], uv[ok, 0]]] = True
        if prompt.box is not None:
            u0, v0, u1, v1 = (int(round(float(x))) for x in prompt.box)
            inside = np.bincount(labels[max(v0, 0) : v1 + 1, max(u0, 0) : u1 + 1].ravel(), minlength=n)
            keep |= inside >= self.params.box_min_inside_fraction * stats[:, cv2.CC_STAT_AREA]
        keep[0] = False
        return keep[labels].astype(np.uint8)

    def _grabcut(self, rgb: np.ndarray, proposal: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """GrabCut inside the proposal's bounding box (plus margin); (H, W) bool foreground."""
        m = self.params.propagate_margin_px
        rows, cols = np.nonzero(proposal.any(axis=1))[0], np.nonzero(proposal.any(axis=0))[0]
        h, w = proposal.shape
        v0, v1 = max(rows[0] - m, 0), min(rows[-1] + m + 1, h)
        u0, u1 = max(cols[0] - m, 0), min(cols[-1] + m + 1, w)
        prop = proposal[v0:v1, u0:u1].astype(bool)
        gc = np.full(prop.shape, cv2.GC_BGD, np.uint8)
        # Probable background, not foreground: the foreground colour model must start from
        # the prompt's pixels only, else a hand inside the proposal joins it.
        gc[prop] = cv2.GC_PR_BGD
        gc[prop & seed[v0:v1, u0:u1]] = cv2.GC_FGD
        out = np.zeros((h, w), bool)
        if not (gc == cv2.GC_BGD).any():
            out[v0:v1, u0:u1] = prop
            return out
        bgr = np.ascontiguousarray(cv2.cvtColor(rgb[v0:v1, u0:u1], cv2.COLOR_RGB2BGR))
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(self.params.seed)
        cv2.grabCut(bgr, gc, None, bgd, fgd, self.params.grabcut_iterations, cv2.GC_INIT_WITH_MASK)
        out[v0:v1, u0:u1] = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        return out

    def segment(self, rgb: np.ndarray, depth: np.ndarray | None, prompt: SegmentationPrompt) -> np.ndarray:
        """First-frame bag mask from the prompt; (H, W) uint8 (see :class:`FirstFrameSegmenter`)."""
        rgb = _check_rgb(rgb)
        shape = rgb.shape[:2]
        if depth is not None and np.asarray(depth).shape != shape:
            raise ValueError(f"depth: expected shape {shape} like rgb, got {np.asarray(depth).shape}")
        self._plane = self.fit_plane(depth) if depth is not None else None
        above = self._above_table(depth, shape)
        # Depth proposes the bag (the above-table components the prompt touches); GrabCut's
        # colour models then cut away what does not look like the seeded bag (a hand).
        proposal = self._prompted_components(self._clean(above), prompt)
        mask = self._grabcut(rgb, proposal, self._seed_region(shape, prompt)) if proposal.any() else proposal
        mask = self._prompted_components(self._clean(mask.astype(bool) & above), prompt)
        valid = np.asarray(depth) > 0 if depth is not None else np.ones(shape, bool)
        self._fit_colour(self._lab(rgb), mask.astype(bool), valid)
        self._seeded = True
        if not mask.any():
            log.warning("first-frame segmentation found no bag pixels for prompt %s", prompt)
        return mask

    # -- propagation --------------------------------------------------------------------
    def start(self, rgb: np.ndarray, depth: np.ndarray | None, mask: np.ndarray) -> None:
        """Start propagation from a first-frame mask (see :class:`MaskPropagator`).

        When the mask comes from another first-frame back-end (e.g. SAM), the plane and the
        colour model are fitted here, with the mask itself as the colour seed.
        """
        rgb = _check_rgb(rgb)
        mask = np.asarray(mask) != 0
        if mask.shape != rgb.shape[:2]:
            raise ValueError(f"mask: expected shape {rgb.shape[:2]} like rgb, got {mask.shape}")
        if not self._seeded:
            self._plane = self.fit_plane(depth) if depth is not None else None
            self._fit_colour(self._lab(rgb), mask, self._above_table(depth, mask.shape))
        self._seeded = False
        self._prev_mask = mask.astype(np.uint8)
        self._frames_since_fit = 0

    def propagate(self, rgb: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        """Mask of the next frame from the previous one; (H, W) uint8."""
        if self._prev_mask is None:
            raise RuntimeError("ClassicalSegmenter.propagate called before start")
        rgb = _check_rgb(rgb)
        p = self.params
        self._frames_since_fit += 1
        if depth is not None and p.plane_refit_every > 0 and self._frames_since_fit >= p.plane_refit_every:
            plane = self.fit_plane(depth)
            if plane is not None:
                self._plane = plane
            self._frames_since_fit = 0
        candidate = self._clean(self._above_table(depth, rgb.shape[:2]) & self._colour_ok(self._lab(rgb)))
        # Whole components are kept (not just their part inside the band), so a bag that
        # moved far still comes back whole as long as it touches the widened old mask.
        band = cv2.dilate(self._prev_mask, self._band_kernel)
        mask = self._components_touching(candidate, band)
        if int(mask.sum()) >= p.min_area_px:
            self._prev_mask = mask
        else:
            log.warning(
                "mask propagation found %d bag pixels (< min_area_px=%d): bag lost; the previous mask stays the seed",
                int(mask.sum()),
                p.min_area_px,
            )
        return mask

    @staticmethod
    def _components_touching(candidate: np.ndarray, seed: np.ndarray) -> np.ndarray:
        n, labels = cv2.connectedComponents(candidate.astype(np.uint8), connectivity=8)
        touched = np.zeros(n, bool)
        touched[np.unique(labels[seed.astype(bool)])] = True
        touched[0] = False
        return touched[labels].astype(np.uint8)


def classical_segmenter(params: ClassicalSegmenterParams, intrinsics: Intrinsics, depth_scale: float) -> Segmenter:
    """The default :class:`Segmenter`: classical first frame and classical propagation."""
    backend = ClassicalSegmenter(params, intrinsics, depth_scale)
    return Segmenter(backend, backend)
