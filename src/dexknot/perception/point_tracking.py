"""Online point tracking behind one interface, with a classical OpenCV default.

Interface (:class:`PointTracker`): ``init(frame0, points_xy)`` once, then ``step(frame)``
once per new frame, returning ``(points_xy, visible)``; it never looks ahead, so the
policy can call it at every control step. :func:`track_video` runs a whole video.

Default back-end (:class:`LucasKanadeTracker`): pyramidal Lucas-Kanade (OpenCV) per frame,
on the three colour channels by default (``colour``; on the simulated set this raised AJ
from 52 to 63 over grey: thin colour-banded handles in front of a grey wall have little
grey contrast), and, per point:
- forward-backward check: track t-1 -> t -> t-1; a round trip error above
  ``fb_threshold_px`` (or a failed LK status) rejects the step;
- re-anchoring: the first-frame appearance (a (2r+1)^2 patch) is searched by normalised
  cross-correlation in a small window around the LK estimate; when it matches well the
  point snaps to the match. This removes the slow drift that forward-backward checking
  cannot see (a consistently wrong flow passes the round trip);
- appearance check: without an anchor, the patch at the LK estimate must still correlate
  with the first-frame or the last confident appearance, else the point is occluded;
- depth jump: a point whose robust depth differs from its last visible depth by more than
  ``depth_jump_m`` per frame since then is occluded (something moved in front of it);
- mask: a visible point must lie on the object mask (within ``mask_margin_px``);
- recovery: an occluded point is predicted with the median motion of the visible points
  and searched for (first-frame and last confident appearance) in a wider window; it
  becomes visible again when the match is good.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from dexknot.config.perception import LKTrackerParams
from dexknot.perception.geometry import lookup_depth

log = logging.getLogger(__name__)


@runtime_checkable
class PointTracker(Protocol):
    """An online 2-D point tracker.

    ``frame`` is an (H, W, 3) uint8 RGB image; ``depth`` an optional (H, W) depth image in
    depth units (0 = no return); ``mask`` an optional (H, W) object mask (non-zero = object).
    Back-ends that cannot use depth or mask ignore them.
    """

    def init(
        self, frame0: np.ndarray, points_xy: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> None:
        """Start tracking (N, 2) pixel points (u, v) given on ``frame0``."""

    def step(
        self, frame: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Track into the next frame: (N, 2) float32 pixels and (N,) bool visibility."""


def track_video(
    tracker: PointTracker,
    frames: Sequence[np.ndarray] | np.ndarray,
    points_xy: np.ndarray,
    depths: Sequence[np.ndarray] | np.ndarray | None = None,
    masks: Sequence[np.ndarray] | np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Track query points given on frame 0 through a whole video, online, frame by frame.

    Args:
        tracker: any :class:`PointTracker`; it is (re-)initialised on ``frames[0]``.
        frames: T frames, (H, W, 3) uint8 RGB.
        points_xy: (N, 2) pixel points (u, v) on frame 0.
        depths, masks: optional T depth images / object masks aligned with ``frames``.

    Returns:
        tracks: (T, N, 2) float32 pixels (frame 0 = the query points);
        visible: (T, N) bool (frame 0 = True for points inside the image).
    """
    n_frames = len(frames)
    if n_frames == 0:
        raise ValueError("frames: expected at least one frame, got none")
    for name, seq in (("depths", depths), ("masks", masks)):
        if seq is not None and len(seq) != n_frames:
            raise ValueError(f"{name}: expected {n_frames} entries like frames, got {len(seq)}")
    pts = np.asarray(points_xy, dtype=np.float32).reshape(-1, 2)
    tracks = np.zeros((n_frames, len(pts), 2), np.float32)
    visible = np.zeros((n_frames, len(pts)), bool)
    tracker.init(frames[0], pts, None if depths is None else depths[0], None if masks is None else masks[0])
    h, w = np.asarray(frames[0]).shape[:2]
    tracks[0] = pts
    visible[0] = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    for t in range(1, n_frames):
        tracks[t], visible[t] = tracker.step(
            frames[t], None if depths is None else depths[t], None if masks is None else masks[t]
        )
    return tracks, visible


def _to_gray(frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.ndim == 2:
        return frame if frame.dtype == np.uint8 else frame.astype(np.uint8)
    if frame.ndim == 3 and frame.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(frame, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    raise ValueError(f"frame: expected (H, W, 3) RGB or (H, W) gray, got shape {frame.shape}")


def _normalise(patch: np.ndarray) -> np.ndarray | None:
    """Zero-mean, unit-norm copy of a float patch; None when the patch is flat (no texture)."""
    p = patch.astype(np.float32) - float(patch.mean())
    norm = float(np.linalg.norm(p))
    if norm < 1e-3:
        return None
    return p / norm


def _subpixel_peak(score: np.ndarray, row: int, col: int) -> tuple[float, float]:
    """Parabolic refinement of an integer peak of a 2-D score map; returns (dx, dy) offsets."""

    def refine(a: float, b: float, c: float) -> float:
        den = a - 2.0 * b + c
        return 0.0 if abs(den) < 1e-9 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    h, w = score.shape
    dx = refine(score[row, col - 1], score[row, col], score[row, col + 1]) if 0 < col < w - 1 else 0.0
    dy = refine(score[row - 1, col], score[row, col], score[row + 1, col]) if 0 < row < h - 1 else 0.0
    return dx, dy


class LucasKanadeTracker:
    """Pyramidal Lucas-Kanade tracker with forward-backward, appearance, depth and mask checks.

    See the module docstring for the algorithm; :class:`LKTrackerParams` for the knobs.
    Deterministic (no randomness). State lives between ``init`` and the next ``init``.

    Args:
        params: the knobs (params.yaml ``track.tracker.lk``).
        depth_scale: metres per depth unit of the depth images given to ``init``/``step``
            (from the recording's metadata).
    """

    def __init__(self, params: LKTrackerParams, depth_scale: float):
        if not depth_scale > 0:
            raise ValueError(f"depth_scale: expected > 0 metres per depth unit, got {depth_scale}")
        self.params = params
        self.depth_scale = float(depth_scale)
        self._criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, params.max_iterations, params.epsilon)
        self._prev_gray: np.ndarray | None = None
        self._points = np.zeros((0, 2), np.float32)
        self._visible = np.zeros(0, bool)
        self._ref: list[np.ndarray | None] = []
        self._recent: list[np.ndarray | None] = []
        self._last_depth = np.zeros(0)
        self._since_visible = np.zeros(0, np.int64)

    # -- appearance helpers -------------------------------------------------------------
    def _image(self, frame: np.ndarray) -> np.ndarray:
        """What flow and patches see: the RGB channels (``colour``) or the grey image."""
        frame = np.asarray(frame)
        if self.params.colour and frame.ndim == 3 and frame.shape[2] == 3:
            return np.ascontiguousarray(frame, dtype=np.uint8)
        return _to_gray(frame)

    def _patch(self, gray: np.ndarray, xy: np.ndarray) -> np.ndarray | None:
        r = self.params.patch_radius
        h, w = gray.shape[:2]
        x, y = float(xy[0]), float(xy[1])
        if not (r <= x <= w - 1 - r and r <= y <= h - 1 - r):
            return None
        return _normalise(cv2.getRectSubPix(gray, (2 * r + 1, 2 * r + 1), (x, y), patchType=cv2.CV_32F))

    def _search(
        self, gray: np.ndarray, template: np.ndarray | None, centre: np.ndarray, radius: int
    ) -> tuple[float, np.ndarray]:
        """Best NCC of ``template`` within ``radius`` px of ``centre``; (score, subpixel xy)."""
        if template is None:
            return -np.inf, centre
        r = self.params.patch_radius
        h, w = gray.shape[:2]
        cx, cy = int(round(float(centre[0]))), int(round(float(centre[1])))
        x0, x1 = max(cx - radius - r, 0), min(cx + radius + r + 1, w)
        y0, y1 = max(cy - radius - r, 0), min(cy + radius + r + 1, h)
        if x1 - x0 < 2 * r + 1 or y1 - y0 < 2 * r + 1:
            return -np.inf, centre
        region = gray[y0:y1, x0:x1].astype(np.float32)
        score = cv2.matchTemplate(region, template, cv2.TM_CCOEFF_NORMED)
        row, col = np.unravel_index(int(np.argmax(score)), score.shape)
        dx, dy = _subpixel_peak(score, row, col)
        best = np.array([x0 + col + r + dx, y0 + row + r + dy], np.float32)
        return float(score[row, col]), best

    @staticmethod
    def _ncc(a: np.ndarray | None, b: np.ndarray | None) -> float:
        if a is None or b is None:
            return -np.inf
        return float(np.sum(a * b))

    def _depth(self, depth: np.ndarray | None, pts: np.ndarray) -> np.ndarray:
        if depth is None:
            return np.full(len(pts), np.nan)
        p = self.params
        z, ok = lookup_depth(depth, pts, self.depth_scale, p.depth_window_radius, p.depth_min_valid)
        return np.where(ok, z, np.nan)

    def _on_mask(self, mask: np.ndarray | None, pts: np.ndarray) -> np.ndarray:
        if mask is None:
            return np.ones(len(pts), bool)
        m = self.params.mask_margin_px
        h, w = mask.shape[:2]
        out = np.zeros(len(pts), bool)
        for i, (x, y) in enumerate(np.rint(pts).astype(np.int64)):
            x0, x1, y0, y1 = max(x - m, 0), min(x + m + 1, w), max(y - m, 0), min(y + m + 1, h)
            out[i] = x0 < x1 and y0 < y1 and bool(np.any(mask[y0:y1, x0:x1]))
        return out

    # -- interface ----------------------------------------------------------------------
    def init(
        self, frame0: np.ndarray, points_xy: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> None:
        """Start tracking (N, 2) pixel points (u, v) on ``frame0`` (see :class:`PointTracker`)."""
        pts = np.asarray(points_xy, dtype=np.float32).reshape(-1, 2)
        if not np.all(np.isfinite(pts)):
            raise ValueError("points_xy: expected finite pixel coordinates")
        gray = self._image(frame0)
        h, w = gray.shape[:2]
        self._prev_gray = gray
        self._points = pts.copy()
        self._visible = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
        self._ref = [self._patch(gray, p) for p in pts]
        self._recent = list(self._ref)
        flat = [i for i, t in enumerate(self._ref) if t is None and self._visible[i]]
        if flat:
            log.warning("points %s have no texture or sit at the border: no appearance check for them", flat)
        self._last_depth = self._depth(depth, pts)
        self._since_visible = np.zeros(len(pts), np.int64)

    def mark_lost(self, index: np.ndarray) -> None:
        """Treat the points ``index`` as occluded from now on (an outside check rejected them): they
        stop updating their appearance and are searched for by recovery, like points LK lost."""
        index = np.asarray(index, np.int64)
        self._visible[index] = False

    def reseed(self, frame: np.ndarray, index: np.ndarray, points_xy: np.ndarray,
               depth: np.ndarray | None = None) -> None:
        """Restart the points ``index`` at pixels (M, 2) (u, v) of ``frame``, the current frame (the one
        last given to ``step``): e.g. re-identified by the encoder. Their first-frame appearance is
        kept (the keypoint's identity); the recent appearance becomes the patch at the new pixel."""
        if self._prev_gray is None:
            raise RuntimeError("LucasKanadeTracker.reseed called before init")
        index = np.asarray(index, np.int64)
        pts = np.asarray(points_xy, np.float32).reshape(-1, 2)
        if len(pts) != len(index) or not np.all(np.isfinite(pts)):
            raise ValueError(f"reseed: expected {len(index)} finite pixels, got shape {pts.shape}")
        gray = self._image(frame)
        self._points[index] = pts
        self._visible[index] = True
        z = self._depth(depth, pts)
        for i, p, zi in zip(index.tolist(), pts, z):
            self._recent[i] = self._patch(gray, p)
            self._last_depth[i] = zi
        self._since_visible[index] = 0

    def step(
        self, frame: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Track into ``frame``; returns (N, 2) float32 pixels and (N,) bool visibility."""
        if self._prev_gray is None:
            raise RuntimeError("LucasKanadeTracker.step called before init")
        p = self.params
        gray = self._image(frame)
        if gray.shape != self._prev_gray.shape:
            raise ValueError(f"frame: expected size {self._prev_gray.shape}, got {gray.shape}")
        h, w = gray.shape[:2]
        n = len(self._points)
        if n == 0:
            self._prev_gray = gray
            return self._points.copy(), self._visible.copy()
        prev = self._points.reshape(-1, 1, 2)
        lk = dict(winSize=(p.win_size, p.win_size), maxLevel=p.max_level, criteria=self._criteria)
        fwd, st_f, _ = cv2.calcOpticalFlowPyrLK(self._prev_gray, gray, prev, None, **lk)
        bwd, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, self._prev_gray, fwd, None, **lk)
        fwd, bwd = fwd.reshape(-1, 2), bwd.reshape(-1, 2)
        fb_err = np.linalg.norm(bwd - self._points, axis=1)
        inside = (fwd[:, 0] >= 0) & (fwd[:, 0] <= w - 1) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= h - 1)
        lk_ok = (st_f.ravel() == 1) & (st_b.ravel() == 1) & (fb_err <= p.fb_threshold_px) & inside & self._visible

        # Occluded / lost points follow the median motion of the reliably tracked ones.
        motion = np.median(fwd[lk_ok] - self._points[lk_ok], axis=0) if np.any(lk_ok) else np.zeros(2, np.float32)
        new_pts = self._points.copy()
        visible = np.zeros(n, bool)
        confident = np.zeros(n, bool)
        for i in range(n):
            if lk_ok[i]:
                score, match = self._search(gray, self._ref[i], fwd[i], p.reanchor_radius)
                if score >= p.reanchor_ncc:
                    new_pts[i], visible[i], confident[i] = match, True, True
                    continue
                new_pts[i] = fwd[i]
                patch = self._patch(gray, fwd[i])
                ncc = max(self._ncc(patch, self._ref[i]), self._ncc(patch, self._recent[i]))
                # Points without texture (no template) cannot be appearance-checked: trust LK.
                visible[i] = ncc >= p.visible_ncc or self._ref[i] is None
                # A weak match stays visible but must not replace the remembered appearance:
                # else a static occluder that crept in becomes the template it is checked against.
                confident[i] = visible[i] and (ncc >= p.confident_ncc or self._ref[i] is None)
            else:
                pred = np.clip(self._points[i] + motion, [0, 0], [w - 1, h - 1]).astype(np.float32)
                s_ref, m_ref = self._search(gray, self._ref[i], pred, p.recovery_radius)
                s_rec, m_rec = self._search(gray, self._recent[i], pred, p.recovery_radius)
                score, match = (s_ref, m_ref) if s_ref >= s_rec else (s_rec, m_rec)
                if score >= p.recovery_ncc:
                    new_pts[i], visible[i] = match, True
                else:
                    new_pts[i] = pred

        z = self._depth(depth, new_pts)
        # The allowed depth change grows with the frames since the point was last visible:
        # a point hidden for k frames may have moved up to k * depth_jump_m meanwhile.
        allowed = p.depth_jump_m * (self._since_visible + 1)
        jump = np.isfinite(z) & np.isfinite(self._last_depth) & (np.abs(z - self._last_depth) > allowed)
        visible &= ~jump
        visible &= self._on_mask(mask, new_pts)

        for i in np.flatnonzero(visible & confident):
            patch = self._patch(gray, new_pts[i])
            if patch is not None:
                self._recent[i] = patch
        self._since_visible = np.where(visible, 0, self._since_visible + 1)
        update_depth = visible & np.isfinite(z)
        self._last_depth[update_depth] = z[update_depth]
        self._points, self._visible, self._prev_gray = new_pts, visible, gray
        return new_pts.copy(), visible.copy()
