"""Training data of the correspondence encoder: cloud pairs with keypoint indices, augmented.

A :class:`CorrespondencePair` is two clouds (N, 3) in metres with, per cloud, the point index
of each of the K = 10 keypoints and whether that keypoint is valid (tracked and lifted).
:class:`PairDataset` serves an in-memory list of them as tensors, each cloud augmented
independently (rotation about the vertical z axis, isotropic scaling, jitter, point
dropout), deterministically from (seed, epoch, index).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from dexknot.config.encoder import AugmentationConfig

__all__ = ["AugmentationConfig", "CorrespondencePair", "PairDataset", "augment_cloud", "synthetic_pairs",
           "synthetic_sheet"]


@dataclass(frozen=True)
class CorrespondencePair:
    """Two clouds of the same bag (or of two bags) with corresponding keypoints.

    Attributes:
        cloud1, cloud2: (N, 3) float32 metres (base frame, z up); both N equal within a dataset.
        kp_idx1, kp_idx2: (K,) int64 point index of keypoint i in each cloud.
        valid1, valid2: (K,) bool, keypoint i usable in that cloud.
        color1, color2: optional (N, 3) float32 RGB in [0, 1].
    """

    cloud1: np.ndarray
    kp_idx1: np.ndarray
    valid1: np.ndarray
    cloud2: np.ndarray
    kp_idx2: np.ndarray
    valid2: np.ndarray
    color1: np.ndarray | None = None
    color2: np.ndarray | None = None

    def validate(self, where: str = "pair") -> None:
        """Raise ValueError naming ``where`` and the field when shapes or values are wrong."""
        for side in ("1", "2"):
            cloud = np.asarray(getattr(self, "cloud" + side))
            kp, valid = np.asarray(getattr(self, "kp_idx" + side)), np.asarray(getattr(self, "valid" + side))
            if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
                raise ValueError(f"{where}: cloud{side} must be (N, 3) with N >= 1, got {cloud.shape}")
            if not np.isfinite(cloud).all():
                raise ValueError(f"{where}: cloud{side} has non-finite coordinates")
            if kp.ndim != 1 or valid.shape != kp.shape:
                raise ValueError(f"{where}: kp_idx{side} {kp.shape} and valid{side} {valid.shape} must be equal (K,)")
            if not np.issubdtype(kp.dtype, np.integer):
                raise ValueError(f"{where}: kp_idx{side} must be integer, got {kp.dtype}")
            if valid.dtype != np.bool_:
                raise ValueError(f"{where}: valid{side} must be bool, got {valid.dtype}")
            if ((kp < 0) | (kp >= len(cloud)))[valid].any():
                raise ValueError(f"{where}: kp_idx{side} has a valid index outside [0, {len(cloud)})")
            color = getattr(self, "color" + side)
            if color is not None and np.asarray(color).shape != cloud.shape:
                raise ValueError(f"{where}: color{side} must be (N, 3) like cloud{side}, got {np.asarray(color).shape}")
        if len(self.kp_idx1) != len(self.kp_idx2):
            raise ValueError(f"{where}: kp_idx1 has {len(self.kp_idx1)} keypoints, kp_idx2 {len(self.kp_idx2)}")
        if (self.color1 is None) != (self.color2 is None):
            raise ValueError(f"{where}: color1 and color2 must both be given or both be None")


def augment_cloud(cloud: np.ndarray, keypoint_idx: np.ndarray, config: AugmentationConfig,
                  rng: np.random.Generator, color: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """One augmented copy of a cloud; the keypoints keep their indices.

    Rotation about the vertical axis through the centroid, then scaling about the centroid,
    jitter, and point dropout: a random share of the points other than the keypoints is
    replaced by copies of random kept points, so N stays fixed (as in PointNet++'s input
    dropout) and the keypoint indices stay exact.
    Args:
        cloud: (N, 3) metres; keypoint_idx: (K,) indices never dropped; color: (N, 3) or None.
    Returns:
        (cloud (N, 3) float32, color (N, 3) float32 or None).
    """
    n = len(cloud)
    centre = cloud.mean(axis=0)
    angle = math.radians(config.max_rotation_deg) * rng.uniform(-1.0, 1.0)
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    scale = rng.uniform(config.scale_min, config.scale_max)
    out = (cloud - centre) @ rot.T * scale + centre
    if config.jitter_std > 0:
        out = out + np.clip(rng.normal(0.0, config.jitter_std, out.shape), -config.jitter_clip, config.jitter_clip)
    color_out = None if color is None else np.asarray(color, np.float32).copy()
    if config.max_dropout > 0:
        protected = np.zeros(n, bool)
        protected[keypoint_idx[(keypoint_idx >= 0) & (keypoint_idx < n)]] = True
        drop = (rng.random(n) < rng.uniform(0.0, config.max_dropout)) & ~protected
        kept = np.flatnonzero(~drop)
        source = kept[rng.integers(0, len(kept), int(drop.sum()))]
        out[drop] = out[source]
        if color_out is not None:
            color_out[drop] = color_out[source]
    return out.astype(np.float32), color_out


class PairDataset(Dataset):
    """Tensors of :class:`CorrespondencePair` items, augmented (or not) per cloud.

    Item: dict with cloud1, cloud2 (N, 3) float32; kp_idx1, kp_idx2 (K,) int64; valid
    (K,) bool = valid1 & valid2 (invalid keypoint indices are set to 0, and masked
    everywhere downstream); color1, color2 (N, 3) float32 when the pairs carry colour.
    Augmentation draws come from ``SeedSequence([seed, epoch, index])``: reproducible, and
    different each epoch once :meth:`set_epoch` is called (``EncoderModule`` does).
    """

    def __init__(self, pairs: Sequence[CorrespondencePair], augmentation: AugmentationConfig, seed: int,
                 source: str = "pairs") -> None:
        if len(pairs) == 0:
            raise ValueError(f"{source}: no pairs")
        for index, pair in enumerate(pairs):
            pair.validate(f"{source}[{index}]")
        n_points = {len(p.cloud1) for p in pairs} | {len(p.cloud2) for p in pairs}
        n_keys = {len(p.kp_idx1) for p in pairs}
        has_color = {p.color1 is not None for p in pairs}
        if len(n_points) != 1 or len(n_keys) != 1 or len(has_color) != 1:
            raise ValueError(f"{source}: every cloud needs the same N (found {sorted(n_points)}), the same K "
                             f"(found {sorted(n_keys)}) and colour on all or none")
        self.pairs = list(pairs)
        self.augmentation = augmentation
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        pair = self.pairs[index]
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, index]))
        valid = np.asarray(pair.valid1, bool) & np.asarray(pair.valid2, bool)
        item: dict[str, torch.Tensor] = {"valid": torch.from_numpy(valid)}
        for side in ("1", "2"):
            cloud = np.asarray(getattr(pair, "cloud" + side), np.float32)
            kp = np.where(valid, np.asarray(getattr(pair, "kp_idx" + side), np.int64), 0)
            color = getattr(pair, "color" + side)
            if self.augmentation.enabled:
                cloud, color = augment_cloud(cloud, kp[valid], self.augmentation, rng, color)
            item["cloud" + side] = torch.from_numpy(np.ascontiguousarray(cloud, np.float32))
            item["kp_idx" + side] = torch.from_numpy(kp)
            if color is not None:
                item["color" + side] = torch.from_numpy(np.ascontiguousarray(color, np.float32))
        return item


def synthetic_sheet(n_points: int, bend: float, twist: float, rng: np.random.Generator, length: float = 0.4,
                    width_narrow: float = 0.06, width_wide: float = 0.16, n_keypoints: int = 10) -> tuple[np.ndarray,
                                                                                                         np.ndarray]:
    """A deformed, asymmetric sheet (a trapezoid strip, narrow at one end) with known keypoints.

    For tests, benchmarks and smoke runs without recordings. The strip spans u in [0, 1]
    along x (``length`` m), v in [-1/2, 1/2] across it (width growing linearly from
    ``width_narrow`` to ``width_wide``), arched by ``bend`` (m of lift at mid-length) and
    twisted by ``twist`` (radians end to end). The K keypoints are fixed (u, v) sites on
    the strip; their points are the first K of the cloud, the rest are uniform random.
    Returns:
        cloud (n_points, 3) float32 metres, kp_idx (n_keypoints,) int64 (= arange(K)).
    """
    key_u = np.linspace(0.05, 0.95, n_keypoints)
    key_v = np.where(np.arange(n_keypoints) % 2 == 0, -0.35, 0.35)
    u = np.concatenate([key_u, rng.random(n_points - n_keypoints)])
    v = np.concatenate([key_v, rng.random(n_points - n_keypoints) - 0.5])
    width = width_narrow + (width_wide - width_narrow) * u
    angle = twist * (u - 0.5)
    x = length * u
    y = v * width * np.cos(angle)
    z = bend * np.sin(np.pi * u) + v * width * np.sin(angle)
    return np.stack([x, y, z], axis=1).astype(np.float32), np.arange(n_keypoints, dtype=np.int64)


def synthetic_pairs(n_pairs: int, n_points: int, seed: int, max_bend: float = 0.12, max_twist: float = 1.2,
                    max_rotation: float = math.pi, invalid_share: float = 0.0) -> list[CorrespondencePair]:
    """Pairs of independently deformed, rotated (about z) and shifted synthetic sheets, points shuffled.

    Each cloud has its own bend in [0, max_bend] m, twist in [-max_twist, max_twist] rad,
    rotation in [-max_rotation, max_rotation] rad and shift in [-0.5, 0.5] m per axis; a
    share ``invalid_share`` of keypoints is marked invalid at random (per cloud).
    """
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(n_pairs):
        sides = []
        for _ in range(2):
            cloud, kp = synthetic_sheet(n_points, rng.uniform(0, max_bend), rng.uniform(-max_twist, max_twist), rng)
            angle = rng.uniform(-max_rotation, max_rotation)
            rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
            cloud = (cloud @ rot.T + rng.uniform(-0.5, 0.5, 3)).astype(np.float32)
            perm = rng.permutation(n_points)
            inverse = np.argsort(perm)
            sides.append((cloud[perm], inverse[kp], rng.random(len(kp)) >= invalid_share))
        (c1, k1, v1), (c2, k2, v2) = sides
        pairs.append(CorrespondencePair(c1, k1, v1, c2, k2, v2))
    return pairs
