"""Training and evaluation data of the encoder from the track store and the pair list.

- :func:`load_track_frames` reads the usable frames of every video of the track store
  (cloud, keypoint labels, lifted 3-D keypoints), subsampled to the encoder's n_pc.
- :func:`split_videos` holds out whole videos per deformation (never frames).
- :func:`training_pairs` turns the rows of ``pairs.npz`` whose two videos are both training
  videos into :class:`~dexknot.correspondence.dataset.CorrespondencePair` objects.
- :func:`choose_reference` picks the reference observation (video, frame).

Subsampling (when the track clouds have more than ``n_points`` points) keeps every labelled
keypoint point and a random subset of the others drawn from ``SeedSequence([seed,
crc32(video_id), frame])``, so it depends on neither the order nor the number of videos.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dexknot.core.errors import DexKnotError
from dexknot.correspondence.dataset import CorrespondencePair
from dexknot.correspondence.pairs import PairSet
from dexknot.io.track_store import TrackedVideo, read_track_index

log = logging.getLogger(__name__)

RGB_MAX = 255.0  # cloud_rgb is uint8; the encoder takes colours in [0, 1]


class EncoderDataError(DexKnotError, ValueError):
    """The track store or pair list cannot give the encoder what it needs (message says what to fix)."""


@dataclass(frozen=True)
class TrackFrame:
    """One usable frame of the track store, ready for the encoder.

    Attributes:
        video_id, bag_id, deformation, frame: where it comes from.
        cloud: (n_points, 3) float32 metres, base frame.
        keypoint_idx: (10,) int64 index of each keypoint's cloud point; -1 when unlabelled.
        keypoints_3d: (10, 3) float32 metres, the lifted keypoints (NaN when unlabelled).
        color: (n_points, 3) float32 RGB in [0, 1] of each point, or None (read only when asked).
    """

    video_id: str
    bag_id: str
    deformation: str
    frame: int
    cloud: np.ndarray
    keypoint_idx: np.ndarray
    keypoints_3d: np.ndarray
    color: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        """(10,) bool, keypoint labelled in this frame."""
        return self.keypoint_idx >= 0


@dataclass(frozen=True)
class VideoInfo:
    video_id: str
    bag_id: str
    deformation: str


def subsample_index(n: int, n_points: int, rng: np.random.Generator, keep: np.ndarray | None = None) -> np.ndarray:
    """Sorted indices (n_points,) of ``n_points`` of ``n`` cloud points: every index of ``keep`` and
    the rest drawn uniformly without replacement with ``rng``; how the encoder's training clouds
    are reduced to ``encoder.model.n_points`` (and so every identification cloud, the bundle's
    ``training_cloud`` record). All ``n`` when ``n == n_points``.

    Raises:
        EncoderDataError: ``n < n_points``.
    """
    if n < n_points:
        raise EncoderDataError(f"a track cloud has {n} points but encoder.model.n_points={n_points}; lower "
                               "encoder.model.n_points or raise track.cloud.n_points")
    if n == n_points:
        return np.arange(n)
    must = np.unique(np.asarray(keep if keep is not None else [], np.int64))
    others = np.setdiff1d(np.arange(n), must)
    return np.sort(np.concatenate([must, rng.choice(others, n_points - len(must), replace=False)]))


def subsample_cloud(cloud: np.ndarray, keypoint_idx: np.ndarray, n_points: int, rng: np.random.Generator,
                    color: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Keep ``n_points`` of the N points of ``cloud`` (N, 3), every labelled keypoint point among them.

    Returns:
        cloud (n_points, 3), keypoint_idx (K,) remapped (-1 stays -1), color (n_points, 3) or
        None. The kept points keep their order in the input.
    """
    n = len(cloud)
    if n == n_points:
        return cloud, keypoint_idx, color
    keep = subsample_index(n, n_points, rng, keypoint_idx[keypoint_idx >= 0])
    new_index = np.full(n, -1, np.int64)
    new_index[keep] = np.arange(n_points)
    remapped = np.where(keypoint_idx >= 0, new_index[np.maximum(keypoint_idx, 0)], -1)
    return cloud[keep], remapped.astype(np.int64), None if color is None else color[keep]


def load_track_frames(tracks_dir: str | Path, n_points: int, seed: int,
                      frames: Mapping[str, Iterable[int]] | None = None,
                      with_color: bool = False) -> tuple[list[VideoInfo], dict[tuple[str, int], TrackFrame]]:
    """The videos of the track store and their usable frames (``frame_valid``).

    Args:
        frames: optional {video_id: frame numbers} to read only those (others are skipped);
            a requested frame that is not usable raises :class:`EncoderDataError`.
        with_color: also read ``cloud_rgb`` (written with ``track.cloud_colour: true``).
    Returns:
        (videos in index order, {(video_id, frame): TrackFrame}).
    """
    tracks_dir = Path(tracks_dir)
    videos, loaded = [], {}
    for entry in read_track_index(tracks_dir):
        video = TrackedVideo.open(tracks_dir / entry["path"])
        videos.append(VideoInfo(video.video_id, video.bag_id, video.deformation))
        frame_valid = np.asarray(video["frame_valid"][...], bool)
        if frames is None:
            wanted = np.flatnonzero(frame_valid)
        elif video.video_id in frames:
            wanted = np.unique(np.asarray(list(frames[video.video_id]), np.int64))
            bad = [int(t) for t in wanted if not (0 <= t < len(frame_valid) and frame_valid[t])]
            if bad:
                raise EncoderDataError(f"{video.path}: frames {bad[:10]} are not usable (frame_valid is false or "
                                       f"out of range 0..{len(frame_valid) - 1})")
        else:
            continue
        kp_index = np.asarray(video["keypoint_index"][...], np.int64)
        kp_3d = np.asarray(video["keypoints_3d"][...], np.float32)
        cloud_array = video["cloud"]
        color_array = _color_array(video) if with_color else None
        for t in wanted.tolist():
            rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(video.video_id.encode()), t]))
            rgb = None if color_array is None else np.asarray(color_array[t], np.float32) / RGB_MAX
            cloud, idx, rgb = subsample_cloud(np.asarray(cloud_array[t], np.float32), kp_index[t], n_points, rng, rgb)
            loaded[(video.video_id, t)] = TrackFrame(video.video_id, video.bag_id, video.deformation, t, cloud,
                                                     idx, kp_3d[t], rgb)
    return videos, loaded


def _color_array(video: TrackedVideo):
    try:
        return video["cloud_rgb"]
    except KeyError:
        raise EncoderDataError(f"{video.path}: no cloud_rgb array, but encoder.model.use_color=true; set "
                               "track.cloud_colour: true (and rerun track) or encoder.model.use_color: false") from None


def split_videos(videos: Sequence[VideoInfo], per_deformation: int, seed: int,
                 keep_in_training: Sequence[str] = ()) -> tuple[list[str], list[str]]:
    """Hold out ``per_deformation`` videos of every deformation (fewer when it has few videos:
    each deformation keeps at least one training video); ``keep_in_training`` are never held out.

    Returns:
        (training video ids, held-out video ids), each sorted.
    """
    rng = np.random.default_rng(seed)
    held_out: list[str] = []
    by_deformation: dict[str, list[str]] = {}
    for v in videos:
        by_deformation.setdefault(v.deformation, []).append(v.video_id)
    for deformation in sorted(by_deformation):
        ids = sorted(by_deformation[deformation])
        candidates = [vid for vid in ids if vid not in keep_in_training]
        count = min(per_deformation, len(ids) - 1, len(candidates))
        if count > 0:
            held_out += sorted(rng.choice(candidates, count, replace=False).tolist())
    training = sorted(v.video_id for v in videos if v.video_id not in set(held_out))
    return training, sorted(held_out)


def choose_reference(videos: Sequence[VideoInfo], frames: Mapping[tuple[str, int], TrackFrame], video_id: str,
                     deformation: str, frame: int, tracks_dir: str | Path) -> TrackFrame:
    """The reference observation: ``video_id`` at ``frame`` (-1: its first usable frame with all
    keypoints labelled). An empty ``video_id`` takes the first video (by id) of ``deformation``
    that has such a frame.

    Raises:
        EncoderDataError: the video does not exist, or the frame is not usable or lacks keypoints.
    """
    ids = sorted(v.video_id for v in videos)

    def complete_frames(vid: str) -> list[int]:
        return sorted(t for (v, t), f in frames.items() if v == vid and f.valid.all())

    if not video_id:
        matching = sorted(v.video_id for v in videos if v.deformation == deformation)
        with_reference = [vid for vid in matching if complete_frames(vid)]
        if not with_reference:
            raise EncoderDataError(f"{tracks_dir}: no {deformation} video has a usable frame with all keypoints "
                                   f"labelled (videos: {matching[:10]}); set encoder.reference_deformation or "
                                   "encoder.reference_video")
        video_id = with_reference[0]
    if video_id not in ids:
        raise EncoderDataError(f"encoder.reference_video={video_id!r} is not in the track store {tracks_dir} "
                               f"(videos: {ids[:10]}{' ...' if len(ids) > 10 else ''})")
    if frame < 0:
        complete = complete_frames(video_id)
        if not complete:
            raise EncoderDataError(f"encoder.reference_video={video_id}: no usable frame has all keypoints "
                                   "labelled; choose another video")
        return frames[(video_id, complete[0])]
    if (video_id, frame) not in frames:
        usable = sorted(t for (v, t) in frames if v == video_id)
        raise EncoderDataError(f"encoder.reference_frame={frame} of {video_id} is not a usable frame of the track "
                               f"store (usable: {usable[:20]})")
    chosen = frames[(video_id, frame)]
    if not chosen.valid.all():
        raise EncoderDataError(f"encoder.reference_frame={frame} of {video_id} has keypoints "
                               f"{np.flatnonzero(~chosen.valid).tolist()} unlabelled; the reference needs all "
                               f"{len(chosen.valid)} (pick another frame, or -1 for the first complete one)")
    return chosen


def training_pairs(pair_set: PairSet, frames: Mapping[tuple[str, int], TrackFrame], training_videos: Iterable[str],
                   pairs_file: str | Path) -> list[CorrespondencePair]:
    """The pairs of ``pair_set`` whose both frames belong to training videos, with at least one
    keypoint labelled in both frames (others carry no loss term and are left out).

    Raises:
        EncoderDataError: a pair names a frame missing from ``frames``, or no pair is left.
    """
    training = set(training_videos)
    pairs, n_cross, n_no_keypoint = [], 0, 0
    for va, fa, vb, fb in zip(pair_set.video_a, pair_set.frame_a, pair_set.video_b, pair_set.frame_b):
        id_a, id_b = pair_set.video_ids[int(va)], pair_set.video_ids[int(vb)]
        if id_a not in training or id_b not in training:
            n_cross += 1
            continue
        ends = []
        for vid, t in ((id_a, int(fa)), (id_b, int(fb))):
            if (vid, t) not in frames:
                raise EncoderDataError(f"{pairs_file}: pair frame {t} of {vid} is not a usable frame of the track "
                                       "store (rerun the pairs stage after the track stage)")
            ends.append(frames[(vid, t)])
        a, b = ends
        if not (a.valid & b.valid).any():
            n_no_keypoint += 1
            continue
        pairs.append(_pair(a, b))
    if not pairs:
        raise EncoderDataError(f"{pairs_file}: no valid training pair: {len(pair_set)} pairs, {n_cross} touch a "
                               f"held-out or excluded video, {n_no_keypoint} share no labelled keypoint; raise "
                               "pairs.p_m, lower encoder.val_videos_per_deformation or record more videos")
    log.info("%d training pairs (%d dropped touching held-out/excluded videos, %d without a shared keypoint)",
             len(pairs), n_cross, n_no_keypoint)
    return pairs


def reference_pairs(reference: TrackFrame, targets: Iterable[TrackFrame]) -> list[CorrespondencePair]:
    """(reference, target) pairs for validation: identify the reference keypoints in each target."""
    return [_pair(reference, t) for t in targets]


def _pair(a: TrackFrame, b: TrackFrame) -> CorrespondencePair:
    """Unlabelled keypoints get index 0 and valid False (masked out of the loss, not fed as points)."""
    return CorrespondencePair(a.cloud, np.maximum(a.keypoint_idx, 0), a.valid, b.cloud, np.maximum(b.keypoint_idx, 0),
                              b.valid, a.color, b.color)


def evenly_spaced(frames: Sequence[int], count: int) -> list[int]:
    """At most ``count`` of ``frames`` (sorted), evenly spaced, first and last included."""
    frames = sorted(frames)
    if len(frames) <= count:
        return frames
    picks = np.unique(np.round(np.linspace(0, len(frames) - 1, count)).astype(int))
    return [frames[i] for i in picks]
