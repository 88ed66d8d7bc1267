"""Keypoint identification on a new cloud from one annotated reference observation.

Learned (DexKnot): keypoint i of a new cloud is the point j maximising F(p_j) . F(p_key_i^ref),
with F the unit-feature encoder. Geometric baseline (for reports): align the new cloud to the
reference by centroid and principal axes and take the point nearest to each reference keypoint.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dexknot.core.errors import DexKnotError
from dexknot.correspondence.pointnet2 import PointNet2Encoder
from dexknot.io.atomic import atomic_write_bytes

REFERENCE_FORMAT = "dexknot.reference_observation.v1"


class KeypointReferenceError(DexKnotError, ValueError):
    """A reference observation file or array that does not match the expected format."""


@torch.inference_mode()
def encode_cloud(encoder: PointNet2Encoder, cloud: np.ndarray, color: np.ndarray | None = None) -> np.ndarray:
    """Unit features (N, d) float32 of one cloud (N, 3) (metres) with the encoder in eval mode."""
    was_training = encoder.training
    encoder.eval()
    device = next(encoder.parameters()).device
    xyz = torch.as_tensor(np.asarray(cloud, np.float32), device=device)[None]
    rgb = None if color is None else torch.as_tensor(np.asarray(color, np.float32), device=device)[None]
    feats = encoder(xyz, rgb)[0].float().cpu().numpy()
    encoder.train(was_training)
    return feats


@dataclass(frozen=True)
class ReferenceObservation:
    """The annotated reference O_ref.

    Attributes:
        cloud: (N, 3) float32 metres.
        keypoint_idx: (K,) int64 point index of each keypoint in ``cloud``.
        keypoint_features: (K, d) float32 unit features of those points.
        features: optional (N, d) float32 features of every point (kept for inspection).
    """

    cloud: np.ndarray
    keypoint_idx: np.ndarray
    keypoint_features: np.ndarray
    features: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate("ReferenceObservation")

    def validate(self, where: str) -> None:
        cloud, idx, kf = np.asarray(self.cloud), np.asarray(self.keypoint_idx), np.asarray(self.keypoint_features)
        if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0 or not np.isfinite(cloud).all():
            raise KeypointReferenceError(f"{where}: field 'cloud' must be finite (N, 3) with N >= 1, got {cloud.shape}")
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer) or ((idx < 0) | (idx >= len(cloud))).any():
            raise KeypointReferenceError(f"{where}: field 'keypoint_idx' must be (K,) integers in [0, {len(cloud)}), "
                                 f"got shape {idx.shape} dtype {idx.dtype}")
        if kf.ndim != 2 or kf.shape[0] != len(idx) or not np.isfinite(kf).all():
            raise KeypointReferenceError(f"{where}: field 'keypoint_features' must be finite (K={len(idx)}, d), "
                                 f"got {kf.shape}")
        if self.features is not None:
            f = np.asarray(self.features)
            if f.shape != (len(cloud), kf.shape[1]):
                raise KeypointReferenceError(f"{where}: field 'features' must be (N={len(cloud)}, d={kf.shape[1]}), "
                                     f"got {f.shape}")

    @classmethod
    def from_encoder(cls, encoder: PointNet2Encoder, cloud: np.ndarray, keypoint_idx: np.ndarray,
                     color: np.ndarray | None = None, keep_all_features: bool = False) -> ReferenceObservation:
        """Encode the reference cloud and keep its keypoint features (and all features if asked)."""
        feats = encode_cloud(encoder, cloud, color)
        idx = np.asarray(keypoint_idx, np.int64)
        return cls(np.asarray(cloud, np.float32), idx, feats[idx], feats if keep_all_features else None)

    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` atomically (no pickled objects)."""
        arrays = {"format": np.array(REFERENCE_FORMAT), "cloud": np.asarray(self.cloud, np.float32),
                  "keypoint_idx": np.asarray(self.keypoint_idx, np.int64),
                  "keypoint_features": np.asarray(self.keypoint_features, np.float32)}
        if self.features is not None:
            arrays["features"] = np.asarray(self.features, np.float32)
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        atomic_write_bytes(path, buffer.getvalue())
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> ReferenceObservation:
        """Read a file written by :meth:`save`; :class:`KeypointReferenceError` names the file and field."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise KeypointReferenceError(f"{path}: not a readable reference observation npz ({exc})") from exc
        if str(arrays.get("format", "")) != REFERENCE_FORMAT:
            raise KeypointReferenceError(f"{path}: field 'format' is {arrays.get('format')!r}, expected {REFERENCE_FORMAT!r}")
        for name in ("cloud", "keypoint_idx", "keypoint_features"):
            if name not in arrays:
                raise KeypointReferenceError(f"{path}: field {name!r} is missing")
        try:
            return cls(arrays["cloud"], arrays["keypoint_idx"], arrays["keypoint_features"], arrays.get("features"))
        except KeypointReferenceError as exc:
            raise KeypointReferenceError(f"{path}: {exc}") from exc


@dataclass(frozen=True)
class Identification:
    """Keypoints found on a cloud.

    Attributes:
        positions: (K, 3) float32, the chosen points (metres, the cloud's frame).
        similarity: (K,) float32, the feature dot product (learned; in [-1, 1]) or minus the
            alignment residual distance in metres (geometric baseline).
        point_index: (K,) int64 index into the cloud.
        reliable: (K,) bool, similarity >= the threshold given.
    """

    positions: np.ndarray
    similarity: np.ndarray
    point_index: np.ndarray
    reliable: np.ndarray


def identify_keypoints(encoder: PointNet2Encoder, reference: ReferenceObservation, cloud: np.ndarray,
                       similarity_threshold: float, color: np.ndarray | None = None,
                       candidates: np.ndarray | None = None) -> Identification:
    """Keypoint i = argmax_j F(p_j) . f_i^ref over the points of ``cloud`` (N, 3) metres.

    ``candidates``: optional (K, N) bool, the points keypoint i may be found at (a local search,
    e.g. near where it was last seen); a keypoint without any candidate searches the whole cloud.
    A keypoint whose best similarity is below ``similarity_threshold`` is marked unreliable
    (still returned, so the caller decides: skip, re-track, or fall back).
    """
    cloud = np.asarray(cloud, np.float32)
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise ValueError(f"identify_keypoints: cloud must be (N, 3), got {cloud.shape}")
    feats = encode_cloud(encoder, cloud, color)
    if feats.shape[1] != reference.keypoint_features.shape[1]:
        raise KeypointReferenceError(f"identify_keypoints: encoder gives d={feats.shape[1]} but the reference keypoint "
                             f"features have d={reference.keypoint_features.shape[1]}")
    scores = np.asarray(reference.keypoint_features, np.float32) @ feats.T
    if candidates is not None:
        allowed = np.asarray(candidates, bool)
        if allowed.shape != scores.shape:
            raise ValueError(f"identify_keypoints: candidates must be (K, N) = {scores.shape}, got {allowed.shape}")
        allowed = allowed | ~allowed.any(axis=1, keepdims=True)
        scores = np.where(allowed, scores, -np.inf)
    index = scores.argmax(axis=1)
    similarity = scores[np.arange(len(index)), index].astype(np.float32)
    return Identification(cloud[index], similarity, index.astype(np.int64), similarity >= similarity_threshold)


def project_keypoints(positions_base: np.ndarray, camera_to_base: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pixels (K, 2) (u right, v down) of base-frame points (K, 3), pinhole without distortion.

    ``camera_to_base`` (4, 4) uses the OpenCV camera convention; ``intrinsics`` is the 3x3
    matrix K. Points at or behind the camera plane (z <= 0) give NaN.
    """
    points = np.asarray(positions_base, np.float64)
    transform = np.asarray(camera_to_base, np.float64)
    k = np.asarray(intrinsics, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or transform.shape != (4, 4) or k.shape != (3, 3):
        raise ValueError(f"project_keypoints: need positions (K, 3), camera_to_base (4, 4), K (3, 3); got "
                         f"{points.shape}, {transform.shape}, {k.shape}")
    base_to_camera = np.linalg.inv(transform)
    cam = points @ base_to_camera[:3, :3].T + base_to_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = cam @ k.T
        uv = pix[:, :2] / pix[:, 2:3]
    uv[cam[:, 2] <= 0] = np.nan
    return uv


def principal_frame(cloud: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and right-handed principal axes (3, 3) (rows, by decreasing variance) of a cloud.

    The sign of each of the first two axes is chosen so the third moment (skewness) of the
    points' projections on it is positive; the third axis is their cross product. Ambiguous
    when a cloud is symmetric along an axis (skewness near 0) or two variances are equal.
    """
    pts = np.asarray(cloud, np.float64)
    centre = pts.mean(axis=0)
    offsets = pts - centre
    _, vectors = np.linalg.eigh(offsets.T @ offsets / len(pts))
    axes = vectors[:, ::-1].T.copy()
    for row in range(2):
        if np.mean((offsets @ axes[row]) ** 3) < 0:
            axes[row] = -axes[row]
    axes[2] = np.cross(axes[0], axes[1])
    return centre, axes


def identify_keypoints_geometric(reference_cloud: np.ndarray, reference_keypoint_idx: np.ndarray,
                                 cloud: np.ndarray) -> Identification:
    """Baseline: map the reference keypoints into ``cloud`` by centroid + principal-axes alignment,
    then take the nearest point of ``cloud`` to each. Exact for a rigidly moved copy of a cloud
    with distinct variances and skewed axes; ``similarity`` is minus the nearest distance (m),
    and every keypoint is marked reliable.
    """
    ref = np.asarray(reference_cloud, np.float64)
    new = np.asarray(cloud, np.float64)
    ref_centre, ref_axes = principal_frame(ref)
    new_centre, new_axes = principal_frame(new)
    rotation = new_axes.T @ ref_axes
    keys = ref[np.asarray(reference_keypoint_idx, np.int64)]
    mapped = (keys - ref_centre) @ rotation.T + new_centre
    dist = np.linalg.norm(new[None] - mapped[:, None], axis=-1)
    index = dist.argmin(axis=1)
    nearest = dist[np.arange(len(index)), index]
    return Identification(new[index].astype(np.float32), (-nearest).astype(np.float32), index.astype(np.int64),
                          np.ones(len(index), bool))
