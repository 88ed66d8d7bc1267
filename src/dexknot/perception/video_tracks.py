"""The ``track`` stage's work: every ingested video to masks, tracks, clouds and 3-D keypoints.

Per video (:func:`track_ingested_video`), starting at the annotation frame ``f`` and going
forward to the last frame, then (when ``f > 0``) backward from ``f`` to frame 0, each pass
with a freshly started segmenter and tracker (both are online, so the backward pass is the
same algorithm on the reversed frames):
1. segmentation: the first-frame back-end is prompted with the annotation (its box when
   given, else the 10 keypoints); then propagation;
2. tracking of the 10 annotated keypoints (the tracker also gets depth and mask);
3. a cloud of exactly ``n_pc`` base-frame points from the masked depth;
4. 3-D keypoints lifted from the tracks and depth, each attached to its nearest cloud
   point (index = the contrastive label, -1 when invalid or off the cloud);
5. a frame is valid when its cloud is valid and at least ``min_valid_keypoints`` keypoints
   have a label.
Problems of the input (annotation on missing depth, empty masks, all keypoints lost,
invalid clouds) are reported per video as warnings; a video with no valid frame, or one
that cannot be read, is *unusable*. When the ingested video carries synthetic ground
truth, tracking quality is measured (:mod:`dexknot.perception.tracking_report`).

:func:`track_videos` runs all videos in a spawn process pool with a progress bar and
writes the store of :mod:`dexknot.io.track_store`. Randomness (only the
with-replacement fill of small clouds) comes from ``SeedSequence([seed, crc32(video_id),
frame])``, so the output does not depend on worker count or order.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import time
import zlib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dexknot.core.errors import DexKnotError
from dexknot.core.keypoints import N_KEYPOINTS
from dexknot.io.store import IngestedVideo
from dexknot.io.track_store import write_track_index, write_tracked_video
from dexknot.perception.backends import make_point_tracker, make_segmenter
from dexknot.perception.geometry import attach_to_cloud, build_cloud, lift_keypoints, lookup_depth
from dexknot.perception.segmentation import SegmentationPrompt

log = logging.getLogger(__name__)

MAX_LISTED_FRAMES = 20  # frame lists in warnings are cut after this many entries (readability)


class TrackError(DexKnotError, RuntimeError):
    """The track stage cannot complete (no input, or too many unusable videos)."""


@dataclass
class VideoTracks:
    """All per-frame outputs of one video (shapes as in :mod:`dexknot.io.track_store`)."""

    arrays: dict[str, np.ndarray]
    warnings: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return len(self.arrays["frame_valid"])

    @property
    def n_valid(self) -> int:
        return int(self.arrays["frame_valid"].sum())


def _frame_list(frames: np.ndarray) -> str:
    idx = [int(i) for i in np.flatnonzero(frames)]
    shown = ", ".join(str(i) for i in idx[:MAX_LISTED_FRAMES])
    return f"[{shown}{', ...' if len(idx) > MAX_LISTED_FRAMES else ''}]"


def track_ingested_video(video: IngestedVideo, params: Any, seed: int) -> VideoTracks:
    """Segment, track, build clouds and lift keypoints for every frame of ``video``.

    Args:
        video: an opened ingested video.
        params: the ``track`` params (:class:`dexknot.config.TrackParams`).
        seed: the stage seed (see the module docstring for how it is used).
    Returns:
        the arrays of the track store layout and the video's warnings.
    """
    meta, ann = video.meta, video.annotations
    intr, scale = meta.intrinsics, meta.depth_scale
    cam_to_base = np.asarray(meta.camera_to_base, dtype=np.float64)
    n, h, w = video.n_frames, intr.height, intr.width
    n_pc = params.cloud.n_points
    kp_params = params.keypoints
    out = {
        "mask": np.zeros((n, h, w), np.uint8),
        "tracks_2d": np.zeros((n, N_KEYPOINTS, 2), np.float32),
        "visible": np.zeros((n, N_KEYPOINTS), bool),
        "keypoints_3d": np.full((n, N_KEYPOINTS, 3), np.nan, np.float32),
        "keypoints_valid": np.zeros((n, N_KEYPOINTS), bool),
        "keypoint_index": np.full((n, N_KEYPOINTS), -1, np.int32),
        "cloud": np.zeros((n, n_pc, 3), np.float32),
        "cloud_valid": np.zeros(n, bool),
        "frame_valid": np.zeros(n, bool),
    }
    if params.cloud_colour:
        out["cloud_rgb"] = np.zeros((n, n_pc, 3), np.uint8)
    warnings: list[str] = []
    f0 = int(ann.frame)
    kps = np.asarray(ann.keypoints_xy, dtype=np.float32).reshape(N_KEYPOINTS, 2)
    # The box alone when given: keypoint seeds sit on the handles only, so with them the
    # classical first frame learns the handles' colours and drops the bag body (measured on
    # the simulated set: IoU 0.87-0.93 with the box alone, 0.01-0.29 with box + keypoints).
    prompt = SegmentationPrompt(box=ann.box) if ann.box is not None else SegmentationPrompt(points_xy=kps)
    vid_key = zlib.crc32(video.video_id.encode("utf-8"))

    depth0 = np.asarray(video.depth[f0])
    _, has_depth = lookup_depth(depth0, kps, scale, kp_params.depth_window_radius, kp_params.depth_min_valid)
    if not has_depth.all():
        warnings.append(f"annotated keypoints {np.flatnonzero(~has_depth).tolist()} at frame {f0} fall on "
                        "missing depth: no 3-D position until they are tracked onto valid depth")

    passes = [range(f0, n)] + ([range(f0, -1, -1)] if f0 > 0 else [])
    for backward, order in enumerate(passes):
        segmenter = make_segmenter(params.segmentation, intr, scale)
        tracker = make_point_tracker(params.tracker, scale)
        for step, t in enumerate(order):
            rgb, depth = np.asarray(video.rgb[t]), depth0 if t == f0 else np.asarray(video.depth[t])
            if step == 0:
                mask = segmenter.first_frame(rgb, depth, prompt)
                tracker.init(rgb, kps, depth, mask)
                pts = kps
                vis = (kps[:, 0] >= 0) & (kps[:, 0] <= w - 1) & (kps[:, 1] >= 0) & (kps[:, 1] <= h - 1)
            else:
                mask = segmenter.propagate(rgb, depth)
                pts, vis = tracker.step(rgb, depth, mask)
            if backward and t == f0:
                continue  # the backward pass starts at frame f0 again; the forward pass stored it
            rng = np.random.default_rng(np.random.SeedSequence([seed, vid_key, t]))
            cloud = build_cloud(depth, mask, intr, scale, cam_to_base, params.cloud, rng)
            kp3d, kp_ok = lift_keypoints(pts, vis, depth, intr, scale, cam_to_base,
                                         kp_params.depth_window_radius, kp_params.depth_min_valid)
            if cloud.valid:
                index, _ = attach_to_cloud(kp3d, kp_ok, cloud.points, kp_params.max_attach_distance_m)
            else:
                index = np.full(N_KEYPOINTS, -1, np.int64)
            out["mask"][t] = mask != 0
            out["tracks_2d"][t] = pts
            out["visible"][t] = vis
            out["keypoints_3d"][t] = kp3d
            out["keypoints_valid"][t] = kp_ok
            out["keypoint_index"][t] = index
            out["cloud"][t] = cloud.points
            out["cloud_valid"][t] = cloud.valid
            if params.cloud_colour:
                has_pixel = cloud.pixel_index >= 0
                out["cloud_rgb"][t][has_pixel] = rgb.reshape(-1, 3)[cloud.pixel_index[has_pixel]]
            out["frame_valid"][t] = cloud.valid and int(np.sum(index >= 0)) >= params.min_valid_keypoints

    empty = ~out["mask"].reshape(n, -1).any(axis=1)
    if empty.any():
        warnings.append(f"empty bag mask in {int(empty.sum())} of {n} frames {_frame_list(empty)}")
    lost = ~out["visible"].any(axis=1)
    if lost.any():
        warnings.append(f"all keypoints lost in {int(lost.sum())} of {n} frames {_frame_list(lost)}")
    bad_cloud = ~out["cloud_valid"] & ~empty
    if bad_cloud.any():
        warnings.append(f"cloud has fewer than track.cloud.min_points={params.cloud.min_points} points in "
                        f"{int(bad_cloud.sum())} frames {_frame_list(bad_cloud)}")
    few = out["cloud_valid"] & ~out["frame_valid"]
    if few.any():
        warnings.append(f"fewer than track.min_valid_keypoints={params.min_valid_keypoints} labelled keypoints in "
                        f"{int(few.sum())} frames {_frame_list(few)}")
    return VideoTracks(out, warnings)


def _track_one(path: Path, out_dir: Path, params: Any, seed: int) -> dict[str, Any]:
    """Worker: track one ingested video, write its group, return its report entry."""
    from dexknot.perception.tracking_report import video_quality

    start = time.perf_counter()
    try:
        video = IngestedVideo.open(path)
    except Exception as exc:  # a broken group must not stop the other videos
        return {"video_id": path.stem, "status": "failed", "path": str(path), "warnings": [f"cannot open: {exc}"]}
    entry: dict[str, Any] = {"video_id": video.video_id, "bag_id": video.meta.bag_id,
                             "deformation": video.meta.deformation, "n_frames": video.n_frames}
    try:
        result = track_ingested_video(video, params, seed)
        write_tracked_video(out_dir, video.video_id,
                            {"bag_id": video.meta.bag_id, "deformation": video.meta.deformation,
                             "n_points": params.cloud.n_points, "annotation_frame": int(video.annotations.frame)},
                            result.arrays, params.compression_level)
        truth = video.ground_truth()
        quality = video_quality(result.arrays, truth, (video.meta.intrinsics.height, video.meta.intrinsics.width)) \
            if truth else None
    except Exception as exc:  # reported per video; the stage decides whether to fail
        log.exception("video %s failed", video.video_id)
        return {**entry, "status": "failed", "warnings": [f"{type(exc).__name__}: {exc}"]}
    entry.update({
        "status": "ok" if result.n_valid > 0 else "unusable",
        "n_valid_frames": result.n_valid,
        "n_cloud_valid": int(result.arrays["cloud_valid"].sum()),
        "mean_labelled_keypoints": float((result.arrays["keypoint_index"] >= 0).sum(axis=1).mean()),
        "warnings": result.warnings + ([] if result.n_valid else ["no valid frame: the video is unusable"]),
        "seconds": time.perf_counter() - start,
    })
    if quality is not None:
        entry["quality"] = quality
    return entry


def _check_backends(path: Path, params: Any) -> None:
    """Build the configured back-ends once, so a missing package or checkpoint stops the
    stage with one message instead of failing every video in the pool.

    Raises:
        BackendUnavailableError: naming the package or the params field of the checkpoint.
    """
    meta = IngestedVideo.open(path).meta
    make_segmenter(params.segmentation, meta.intrinsics, meta.depth_scale)
    make_point_tracker(params.tracker, meta.depth_scale)


def _init_worker() -> None:
    # One process per core: library thread pools would only oversubscribe the cores.
    import cv2

    cv2.setNumThreads(1)


@dataclass
class TrackReport:
    """What a track run did: one entry per video (status ok / unusable / failed)."""

    videos: list[dict[str, Any]]
    seconds: float

    @property
    def unusable(self) -> list[dict[str, Any]]:
        return [v for v in self.videos if v["status"] != "ok"]

    def stats(self) -> dict[str, float | int]:
        frames = sum(v.get("n_frames", 0) for v in self.videos)
        valid = sum(v.get("n_valid_frames", 0) for v in self.videos)
        return {
            "videos": len(self.videos),
            "videos_unusable": len(self.unusable),
            "frames": frames,
            "frames_valid": valid,
            "valid_frame_share": valid / frames if frames else 0.0,
            "seconds": round(self.seconds, 3),
            "frames_per_second": round(frames / self.seconds, 3) if self.seconds > 0 else 0.0,
        }


def track_videos(paths: Sequence[Path], out_dir: str | Path, params: Any, seed: int,
                 progress: bool = True) -> TrackReport:
    """Track every ingested video in ``paths`` and write the track store at ``out_dir``.

    Args:
        paths: ingested video groups (``<ingested>/videos/<id>.zarr``).
        params: the ``track`` params; ``params.workers`` processes (0 = all cores).
        seed: the stage seed.
    Raises:
        TrackError: no videos, or more than ``params.max_unusable_video_share`` of them
            unusable (each named with its reason).
        BackendUnavailableError: a learned back-end's package or checkpoint is missing.
    """
    if not paths:
        raise TrackError("no ingested videos to track (run the ingest stage first)")
    _check_backends(Path(paths[0]), params)
    out_dir = Path(out_dir)
    n_workers = max(1, min(params.workers or os.cpu_count() or 1, len(paths)))
    start = time.perf_counter()
    entries: list[dict[str, Any]] = []
    with tqdm(total=len(paths), desc="track", unit="video", disable=not progress) as bar:
        if n_workers == 1:
            for p in paths:
                entries.append(_track_one(Path(p), out_dir, params, seed))
                bar.update()
        else:
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=context, initializer=_init_worker) as pool:
                futures = [pool.submit(_track_one, Path(p), out_dir, params, seed) for p in paths]
                for future in as_completed(futures):
                    entries.append(future.result())
                    bar.update()
    report = TrackReport(sorted(entries, key=lambda e: e["video_id"]), time.perf_counter() - start)
    for v in report.videos:
        for warning in v["warnings"]:
            log.warning("video %s: %s", v["video_id"], warning)
    written = [v for v in report.videos if v["status"] != "failed"]
    write_track_index(out_dir, ({"video_id": v["video_id"], "bag_id": v["bag_id"], "deformation": v["deformation"],
                                 "n_frames": v["n_frames"], "n_valid_frames": v["n_valid_frames"],
                                 "path": f"videos/{v['video_id']}.zarr"} for v in written), params.cloud.n_points)
    bad = report.unusable
    if len(bad) > params.max_unusable_video_share * len(report.videos):
        lines = "\n  ".join(f"{v['video_id']}: {v['status']}: {'; '.join(v['warnings'])}" for v in bad)
        raise TrackError(f"{len(bad)} of {len(report.videos)} videos are unusable, more than "
                         f"track.max_unusable_video_share={params.max_unusable_video_share}:\n  {lines}")
    log.info("tracked %d videos (%d unusable), %d frames in %.1f s", len(report.videos), len(bad),
             report.stats()["frames"], report.seconds)
    return report
