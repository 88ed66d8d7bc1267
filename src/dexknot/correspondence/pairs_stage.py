"""The ``pairs`` stage: frame pairs of the track store, sampled at p_m, written as one npz.

Input: the track store (:mod:`dexknot.io.track_store`); a frame is usable when the
track stage marked it valid (``frame_valid``) and it has at least ``min_valid_keypoints``
labelled keypoints (``keypoint_index >= 0``), so the pair set can be made stricter without
tracking again.

Output ``<out_dir>/pairs.npz`` (:data:`PAIRS_FILE`), arrays:
- ``video_ids`` (V,) str: the videos sampled from (after ``exclude_deformations``), in
  track-index order; ``video_a``/``video_b`` index into it;
- ``video_a``, ``frame_a``, ``video_b``, ``frame_b`` (K,) int64: pair r joins frame
  ``frame_a[r]`` of ``video_ids[video_a[r]]`` with frame ``frame_b[r]`` of
  ``video_ids[video_b[r]]`` (frame numbers of the track store = ingested frames);
- ``n_frames``, ``n_possible`` () int64: N usable frames and M = N (N - 1) / 2 pairs;
- ``p_m`` () float64 and ``seed`` () int64: how they were drawn.

Beside it, ``<out_dir>/summary.json`` (:data:`SUMMARY_FILE`): the summary of
:func:`dexknot.correspondence.pairs.summarise_pairs` (count, pairs per bag, cross-bag
share, deformation mix) plus ``exclude_deformations``; the stage's metrics are the same.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dexknot.core.errors import DexKnotError
from dexknot.correspondence.pairs import PairSet, VideoFrames, sample_pairs, summarise_pairs
from dexknot.io.atomic import atomic_write_bytes, atomic_write_json
from dexknot.io.track_store import TrackedVideo, read_track_index

log = logging.getLogger(__name__)

PAIRS_FILE = "pairs.npz"
SUMMARY_FILE = "summary.json"


class PairsError(DexKnotError, RuntimeError):
    """The pair set cannot be built (no usable frames, or no pair drawn)."""


def load_video_frames(tracks_dir: str | Path, min_valid_keypoints: int) -> list[VideoFrames]:
    """Usable frames of every video of the track store, in index order."""
    tracks_dir = Path(tracks_dir)
    videos = []
    for entry in read_track_index(tracks_dir):
        video = TrackedVideo.open(tracks_dir / entry["path"])
        labelled = (np.asarray(video["keypoint_index"][...]) >= 0).sum(axis=1)
        valid = np.asarray(video["frame_valid"][...], dtype=bool) & (labelled >= min_valid_keypoints)
        videos.append(VideoFrames(video.video_id, video.bag_id, video.deformation, valid))
    return videos


def build_pairs(videos: Sequence[VideoFrames], p_m: float, seed: int,
                exclude_deformations: Sequence[str] = ()) -> PairSet:
    """:func:`sample_pairs`, refusing an empty result with the numbers to fix it.

    Raises:
        PairsError: fewer than two usable frames, or zero pairs drawn (the message gives
            the valid frames, the possible and the expected pairs, and the param to raise).
    """
    pairs = sample_pairs(videos, p_m, seed, exclude_deformations)
    if pairs.n_frames < 2:
        excluded = f" after excluding {list(exclude_deformations)}" if exclude_deformations else ""
        raise PairsError(f"pairs: only {pairs.n_frames} usable frames in {len(pairs.video_ids)} videos{excluded}; "
                         "at least 2 are needed (see the warnings of reports/track.json, or lower "
                         "pairs.min_valid_keypoints / track.min_valid_keypoints)")
    if len(pairs) == 0:
        expected = pairs.n_possible * p_m
        raise PairsError(f"pairs: 0 pairs drawn from {pairs.n_frames} usable frames ({pairs.n_possible} possible pairs, "
                         f"expected {expected:.3g} at pairs.p_m={p_m:g}); raise pairs.p_m (e.g. "
                         f"dvc exp run -S pairs.p_m={min(1.0, 20.0 / max(pairs.n_possible, 1)):.3g}) or record more frames")
    return pairs


def write_pairs(path: str | Path, pairs: PairSet, p_m: float, seed: int) -> None:
    """Write the npz of the module docstring atomically."""
    buffer = io.BytesIO()
    np.savez(buffer, video_ids=np.asarray(pairs.video_ids, dtype=str), video_a=pairs.video_a, frame_a=pairs.frame_a,
             video_b=pairs.video_b, frame_b=pairs.frame_b, n_frames=np.int64(pairs.n_frames),
             n_possible=np.int64(pairs.n_possible), p_m=np.float64(p_m), seed=np.int64(seed))
    atomic_write_bytes(path, buffer.getvalue())


def read_pairs(path: str | Path) -> PairSet:
    """The :class:`PairSet` of a ``pairs.npz``."""
    with np.load(path, allow_pickle=False) as data:
        return PairSet(video_ids=tuple(str(v) for v in data["video_ids"]), video_a=data["video_a"],
                       frame_a=data["frame_a"], video_b=data["video_b"], frame_b=data["frame_b"],
                       n_frames=int(data["n_frames"]), n_possible=int(data["n_possible"]))


def run_pairs(tracks_dir: str | Path, out_dir: str | Path, p_m: float, seed: int,
              exclude_deformations: Sequence[str], min_valid_keypoints: int) -> dict:
    """Sample and write the pairs and their summary; returns the summary (:func:`summarise_pairs`)."""
    videos = load_video_frames(tracks_dir, min_valid_keypoints)
    pairs = build_pairs(videos, p_m, seed, exclude_deformations)
    out_dir = Path(out_dir)
    write_pairs(out_dir / PAIRS_FILE, pairs, p_m, seed)
    summary = summarise_pairs(pairs, videos, p_m)
    atomic_write_json(out_dir / SUMMARY_FILE, {**summary, "exclude_deformations": sorted(exclude_deformations)})
    log.info("wrote %d pairs over %d usable frames to %s", len(pairs), pairs.n_frames, out_dir / PAIRS_FILE)
    return summary
