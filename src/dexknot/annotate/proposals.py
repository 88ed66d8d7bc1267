"""Keypoint proposals for annotation: identification by the trained encoder, projected to pixels.

The first frame is segmented (``track.segmentation``; prompt: the recording's saved box, else
the whole image), its masked depth becomes a cloud exactly as the ``track`` stage builds it
(``track.cloud``), keypoint i is the cloud point most similar to the reference keypoint i
(:func:`dexknot.correspondence.identification.identify_keypoints`), and its pixel is the
pixel that point came from (exact, no re-projection error). The cloud is first reduced to the
encoder's training cloud (the bundle's record: ``encoder.model.n_points`` drawn uniformly,
:func:`dexknot.perception.identification_cloud.to_training_cloud`), and ``track.cloud`` must be
the record's source cloud.
Points below ``encoder.similarity_threshold`` are marked for attention.

The encoder folder is the ``train_encoder`` stage's bundle (``models/encoder/``, read with
:func:`dexknot.correspondence.bundle.load_bundle`): weights, reference observation, config.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dexknot.annotate.recordings import FirstFrame
from dexknot.config import TrackParams
from dexknot.core.errors import CheckpointError, DexKnotError
from dexknot.correspondence.bundle import TrainingCloud, load_bundle
from dexknot.correspondence.identification import (
    ReferenceObservation,
    identify_keypoints,
    identify_keypoints_geometric,
)
from dexknot.correspondence.pointnet2 import PointNet2Encoder
from dexknot.perception.backends import make_segmenter
from dexknot.perception.geometry import Cloud, attach_to_cloud, build_cloud, lift_keypoints
from dexknot.perception.identification_cloud import IdentificationCloudError, check_cloud_settings, to_training_cloud
from dexknot.perception.segmentation import SegmentationPrompt

log = logging.getLogger(__name__)

RGB_MAX = 255.0  # uint8 colours; the encoder takes them in [0, 1]


class ProposalError(DexKnotError, ValueError):
    """An encoder folder or a first frame from which no proposal can be made."""


@dataclass(frozen=True)
class Proposal:
    """Proposed first-frame keypoints.

    Attributes:
        keypoints_xy: (10, 2) float64 pixels (u, v), each the pixel of the chosen cloud point.
        similarity: (10,) float32 feature similarity in [-1, 1].
        low_similarity: (10,) bool, below the threshold: marked for the person's attention.
    """

    keypoints_xy: np.ndarray
    similarity: np.ndarray
    low_similarity: np.ndarray

    def to_json(self, encoder: str) -> dict[str, Any]:
        return {"encoder": encoder, "keypoints": np.round(self.keypoints_xy, 2).tolist(),
                "similarity": [round(float(s), 4) for s in self.similarity],
                "low_similarity": [bool(f) for f in self.low_similarity]}


@dataclass(frozen=True)
class Proposer:
    """An encoder with its reference observation and the knobs the proposals need."""

    encoder: PointNet2Encoder
    reference: ReferenceObservation
    source: str
    metadata: dict[str, Any]
    track: TrackParams
    similarity_threshold: float
    seed: int
    training_cloud: TrainingCloud


def load_proposer(encoder_dir: str | Path, track: TrackParams, similarity_threshold: float, seed: int,
                  device: str = "cpu") -> Proposer:
    """The encoder bundle in ``encoder_dir``; :class:`ProposalError` names the file and what is wrong."""
    try:
        bundle = load_bundle(encoder_dir, map_location=device)
    except CheckpointError as exc:
        raise ProposalError(f"{exc} (--encoder expects the train_encoder stage's folder, e.g. models/encoder)") \
            from exc
    try:
        check_cloud_settings(track.cloud, bundle.training_cloud, "track.cloud")
    except IdentificationCloudError as exc:
        raise ProposalError(f"{encoder_dir}: {exc}") from exc
    return Proposer(bundle.encoder, bundle.reference, str(encoder_dir), bundle.config, track, similarity_threshold,
                    seed, bundle.training_cloud)


def _cloud_rng(seed: int, video_id: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(video_id.encode("utf-8"))]))


def first_frame_cloud(frame: FirstFrame, track: TrackParams, seed: int,
                      prompt: SegmentationPrompt | None = None) -> Cloud:
    """The bag cloud of frame 0, as the ``track`` stage builds it.

    ``prompt`` defaults to the saved box, else the whole image (before any annotation
    there is nothing else to go on).
    """
    intr = frame.meta.intrinsics
    if prompt is None:
        box = frame.annotations.box if frame.annotations is not None else None
        prompt = SegmentationPrompt(box=box or (0.0, 0.0, intr.width - 1.0, intr.height - 1.0))
    segmenter = make_segmenter(track.segmentation, intr, frame.meta.depth_scale)
    mask = segmenter.first_frame(frame.rgb, frame.depth, prompt)
    return build_cloud(frame.depth, mask, intr, frame.meta.depth_scale, frame.meta.camera_to_base, track.cloud,
                       _cloud_rng(seed, frame.video_id))


def subsample_index(n: int, n_points: int, seed: int, video_id: str, keep: np.ndarray | None = None) -> np.ndarray:
    """Sorted indices of ``min(n, n_points)`` of ``n`` cloud points drawn uniformly (as the
    encoder's training clouds are subsampled), always including the indices ``keep``."""
    if n <= n_points:
        return np.arange(n)
    must = np.unique(np.asarray(keep if keep is not None else [], np.int64))
    others = np.setdiff1d(np.arange(n), must)
    chosen = _cloud_rng(seed + 1, video_id).choice(others, n_points - len(must), replace=False)
    return np.sort(np.concatenate([must, chosen]))


def take(cloud: Cloud, index: np.ndarray) -> Cloud:
    """The cloud restricted to the points ``index``."""
    return Cloud(cloud.points[index], cloud.pixel_index[index], cloud.valid, cloud.resampled,
                 min(cloud.n_unique, len(index)), cloud.counts)


def _pixels(cloud: Cloud, point_index: np.ndarray, width: int) -> np.ndarray:
    flat = cloud.pixel_index[np.asarray(point_index, np.int64)]
    v, u = np.divmod(flat, width)
    return np.stack([u, v], axis=1).astype(np.float64)


def _colours(encoder: PointNet2Encoder, frame: FirstFrame, cloud: Cloud) -> np.ndarray | None:
    if not encoder.config.use_color:
        return None
    return frame.rgb.reshape(-1, 3)[np.maximum(cloud.pixel_index, 0)].astype(np.float32) / RGB_MAX


def propose(proposer: Proposer, frame: FirstFrame, cloud: Cloud | None = None,
            box: tuple[float, float, float, float] | None = None) -> Proposal:
    """Identify the 10 keypoints on frame 0 of ``frame`` and return their pixels.

    ``box`` (u0, v0, u1, v1) prompts the segmentation (default: the saved box, else the
    whole image); ``cloud`` skips the segmentation. Raises :class:`ProposalError` when the
    segmented cloud is empty or too small (fewer than ``track.cloud.min_points`` points).
    """
    if cloud is None:
        prompt = SegmentationPrompt(box=box) if box is not None else None
        cloud = first_frame_cloud(frame, proposer.track, proposer.seed, prompt)
    if not cloud.valid:
        raise ProposalError(f"{frame.path}: frame 0 gives a bag cloud of {cloud.n_unique} points "
                            f"(< track.cloud.min_points={proposer.track.cloud.min_points}); no proposal")
    cloud = to_training_cloud(cloud, proposer.training_cloud, _cloud_rng(proposer.seed + 1, frame.video_id))
    found = identify_keypoints(proposer.encoder, proposer.reference, cloud.points, proposer.similarity_threshold,
                               _colours(proposer.encoder, frame, cloud))
    return Proposal(_pixels(cloud, found.point_index, frame.meta.intrinsics.width), found.similarity,
                    ~found.reliable)


def propose_geometric(reference: ReferenceObservation, frame: FirstFrame, cloud: Cloud) -> np.ndarray:
    """(10, 2) pixels of the geometric baseline (principal-axes alignment to the reference)."""
    found = identify_keypoints_geometric(reference.cloud, reference.keypoint_idx, cloud.points)
    return _pixels(cloud, found.point_index, frame.meta.intrinsics.width)


def reference_from_frame(encoder: PointNet2Encoder, frame: FirstFrame, track: TrackParams, seed: int,
                         n_points: int | None = None) -> ReferenceObservation:
    """A reference observation from an annotated first frame: its cloud (subsampled to
    ``n_points``, keeping the keypoint points), the cloud points nearest the lifted
    annotated keypoints, and their features.

    Raises :class:`ProposalError` when the frame is not annotated or a keypoint has no
    cloud point within ``track.keypoints.max_attach_distance_m``.
    """
    if frame.annotations is None:
        raise ProposalError(f"{frame.annotations_path}: missing; a reference needs an annotated first frame")
    ann = frame.annotations
    prompt = SegmentationPrompt(box=ann.box) if ann.box is not None else SegmentationPrompt(points_xy=ann.keypoints_xy)
    cloud = first_frame_cloud(frame, track, seed, prompt)
    meta, kp = frame.meta, track.keypoints
    keypoints_3d, ok = lift_keypoints(ann.keypoints_xy, np.ones(len(ann.keypoints_xy), bool), frame.depth,
                                      meta.intrinsics, meta.depth_scale, meta.camera_to_base,
                                      kp.depth_window_radius, kp.depth_min_valid)
    index, _ = attach_to_cloud(keypoints_3d, ok, cloud.points, kp.max_attach_distance_m)
    if not cloud.valid or (index < 0).any():
        raise ProposalError(f"{frame.annotations_path}: keypoints {np.flatnonzero(index < 0).tolist()} have no "
                            f"bag cloud point within track.keypoints.max_attach_distance_m")
    if n_points is not None:
        kept = subsample_index(len(cloud.points), n_points, seed, frame.video_id, keep=index)
        cloud, index = take(cloud, kept), np.searchsorted(kept, index)
    return ReferenceObservation.from_encoder(encoder, cloud.points, index, _colours(encoder, frame, cloud))


def _summary(distances: np.ndarray, flags: np.ndarray | None, threshold_px: float) -> dict[str, float | int]:
    out: dict[str, float | int] = {"n_recordings": int(len(distances)), "n_keypoints": int(distances.size),
                                   "mean_px": round(float(distances.mean()), 3),
                                   "median_px": round(float(np.median(distances)), 3),
                                   "share_beyond_threshold": round(float(np.mean(distances > threshold_px)), 4)}
    if flags is not None:
        out["share_low_similarity"] = round(float(np.mean(flags)), 4)
    return out


def _scalar_summary(config: dict[str, Any], skip: tuple[str, ...] = ("architecture", "encoder")) -> dict[str, Any]:
    """The scalar entries of the bundle's config, one level deep (training counts, best epoch,
    reference video), for the metrics file; lists and the params section are left out."""
    out: dict[str, Any] = {}
    for key, value in config.items():
        if key in skip:
            continue
        if isinstance(value, dict):
            inner = {k: v for k, v in value.items() if isinstance(v, (str, int, float, bool))}
            if inner:
                out[key] = inner
        elif isinstance(value, (str, int, float, bool)):
            out[key] = value
    return out


def _measure_prompt(proposer: Proposer, frames: list[FirstFrame], move_threshold_px: float,
                    use_box: bool) -> dict[str, Any]:
    rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = []
    failed: list[tuple[str, str]] = []
    label = "box" if use_box else "whole image"
    for frame in tqdm(frames, desc=f"proposals ({label} prompt)", unit="recording"):
        box = frame.annotations.box if use_box and frame.annotations is not None else None
        cloud = first_frame_cloud(frame, proposer.track, proposer.seed, SegmentationPrompt(box=box) if box else None)
        try:
            proposal = propose(proposer, frame, cloud)
        except ProposalError as exc:
            log.warning("%s", exc)
            failed.append((frame.meta.deformation, frame.video_id))
            continue
        geometric = propose_geometric(proposer.reference, frame, cloud)
        rows.append((frame.meta.deformation, np.linalg.norm(proposal.keypoints_xy - frame.keypoints_true, axis=1),
                     np.linalg.norm(geometric - frame.keypoints_true, axis=1), proposal.low_similarity))
    if not rows:
        raise ProposalError("no recording gave a usable first-frame cloud to measure proposals on")
    result: dict[str, Any] = {"encoder_proposals": {}, "geometric_proposals": {},
                              "no_proposal": [video for _, video in failed]}
    for group in ["all"] + sorted({row[0] for row in rows}):
        chosen = [row for row in rows if group in ("all", row[0])]
        result["encoder_proposals"][group] = {
            **_summary(np.stack([r[1] for r in chosen]), np.stack([r[3] for r in chosen]), move_threshold_px),
            "n_no_proposal": sum(group in ("all", d) for d, _ in failed)}
        result["geometric_proposals"][group] = _summary(np.stack([r[2] for r in chosen]), None, move_threshold_px)
    return result


def measure_proposals(proposer: Proposer, frames: Iterable[FirstFrame], move_threshold_px: float) -> dict[str, Any]:
    """Proposal accuracy on first frames with ground truth (synthetic recordings).

    For the encoder's proposals and the geometric baseline: mean and median pixel distance
    to the true frame-0 keypoints and the share farther than ``move_threshold_px`` (the
    points a person would have to move), overall and per deformation state, once with the
    segmentation prompted by the whole image (nothing drawn yet) and once by the
    recording's saved box (recordings with one; None when none has). Recordings without
    ground truth are skipped; those without a usable cloud are counted (``n_no_proposal``)
    and listed (``no_proposal``).
    """
    chosen = [frame for frame in frames if frame.keypoints_true is not None]
    if not chosen:
        raise ProposalError("no recording with ground truth (gt/ground_truth.npz) to measure proposals on")
    boxed = [frame for frame in chosen if frame.annotations is not None and frame.annotations.box is not None]
    metadata = _scalar_summary(proposer.metadata)
    return {"encoder": proposer.source, "encoder_metadata": metadata, "move_threshold_px": float(move_threshold_px),
            "whole_image_prompt": _measure_prompt(proposer, chosen, move_threshold_px, use_box=False),
            "box_prompt": _measure_prompt(proposer, boxed, move_threshold_px, use_box=True) if boxed else None}
