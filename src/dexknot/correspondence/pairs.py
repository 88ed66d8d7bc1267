"""Frame-pair sampling for the correspondence encoder (stage ``pairs``).

Every unordered pair of two distinct valid frames, across all videos (same video or not),
is kept independently with probability ``p_m``. The N^2 pairs are never enumerated: the
number kept is drawn from Binomial(M, p_m) with M = N (N - 1) / 2, and that many distinct
pair indices are drawn uniformly from [0, M) (which, given the count, is exactly the
distribution of independent Bernoulli selection) and decoded by index arithmetic:
pair index k <-> (i, j), i < j, k = j (j - 1) / 2 + i.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VideoFrames:
    """What the sampler needs to know about one tracked video.

    Attributes:
        video_id: unique name of the video; bag_id: the bag; deformation: its label
        ("VC", "HC", "DC", "TF", "IF"); valid: (T,) bool, frames usable for training
        (e.g. a valid cloud and enough valid keypoints).
    """

    video_id: str
    bag_id: str
    deformation: str
    valid: np.ndarray


@dataclass(frozen=True)
class PairSet:
    """Sampled pairs; row r pairs frame ``frame_a[r]`` of ``videos[video_a[r]]`` with
    frame ``frame_b[r]`` of ``videos[video_b[r]]``. (video_a, frame_a) precedes (video_b,
    frame_b) in the global frame order; rows are sorted by pair index (deterministic).

    Attributes:
        video_ids: (V,) the videos after exclusion, indexed by video_a / video_b.
        video_a, frame_a, video_b, frame_b: (K,) int64.
        n_frames: N, the number of valid frames sampled from.
        n_possible: M = N (N - 1) / 2.
    """

    video_ids: tuple[str, ...]
    video_a: np.ndarray
    frame_a: np.ndarray
    video_b: np.ndarray
    frame_b: np.ndarray
    n_frames: int
    n_possible: int

    def __len__(self) -> int:
        return len(self.video_a)


def decode_pair_index(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) with 0 <= i < j of unordered pair indices k = j (j - 1) / 2 + i; int64 arrays.

    Exact for k < 2^62: a float square root gives j to within one, then integer checks fix it.
    """
    k = np.asarray(k, dtype=np.int64)
    j = ((1.0 + np.sqrt(1.0 + 8.0 * k.astype(np.float64))) / 2.0).astype(np.int64)
    # Correct a float rounding off by one in either direction.
    j = np.where(j * (j - 1) // 2 > k, j - 1, j)
    j = np.where((j + 1) * j // 2 <= k, j + 1, j)
    i = k - j * (j - 1) // 2
    return i, j


def sample_pairs(
    videos: Sequence[VideoFrames],
    p_m: float,
    seed: int,
    exclude_deformations: Sequence[str] = (),
) -> PairSet:
    """Keep each unordered pair of distinct valid frames with probability ``p_m``.

    Args:
        videos: the tracked videos; their valid frames are concatenated in this order.
        p_m: keep probability of a pair, 0 < p_m <= 1 (paper: 0.001).
        seed: seed of the numpy Generator; same inputs and seed give the same pairs.
        exclude_deformations: videos with these deformation labels are removed before
            sampling (the "w/o TF/IF" ablation).

    Returns:
        a :class:`PairSet`.
    """
    if not 0.0 < p_m <= 1.0:
        raise ValueError(f"pairs.p_m: expected 0 < p_m <= 1, got {p_m}")
    excluded = set(exclude_deformations)
    kept = [v for v in videos if v.deformation not in excluded]
    if len({v.video_id for v in kept}) != len(kept):
        raise ValueError("pairs: video ids must be unique")
    frame_video = []
    frame_index = []
    for vi, v in enumerate(kept):
        valid = np.asarray(v.valid, dtype=bool).reshape(-1)
        idx = np.flatnonzero(valid)
        frame_video.append(np.full(len(idx), vi, np.int64))
        frame_index.append(idx.astype(np.int64))
    fv = np.concatenate(frame_video) if frame_video else np.zeros(0, np.int64)
    fi = np.concatenate(frame_index) if frame_index else np.zeros(0, np.int64)
    n = len(fv)
    m = n * (n - 1) // 2
    rng = np.random.default_rng(seed)
    count = int(rng.binomial(m, p_m)) if m > 0 else 0
    # Generator.choice without replacement draws k of M in O(k) memory for k << M.
    ks = np.sort(rng.choice(m, size=count, replace=False)) if count else np.zeros(0, np.int64)
    i, j = decode_pair_index(ks)
    log.info("sampled %d of %d possible pairs over %d valid frames (p_m=%g)", count, m, n, p_m)
    return PairSet(
        video_ids=tuple(v.video_id for v in kept),
        video_a=fv[i],
        frame_a=fi[i],
        video_b=fv[j],
        frame_b=fi[j],
        n_frames=n,
        n_possible=m,
    )


def summarise_pairs(pairs: PairSet, videos: Sequence[VideoFrames], p_m: float) -> dict:
    """JSON-ready summary of a :class:`PairSet`.

    Keys: ``count``, ``expected_count`` (M p_m), ``n_frames``, ``n_possible``,
    ``pairs_per_bag`` (pairs touching each bag, a same-bag pair counted once),
    ``cross_bag_share`` (fraction of pairs joining two different bags, 0 when empty),
    ``same_video_share``, ``deformation_mix`` (count per unordered deformation pair
    "A-B", labels sorted) and ``deformation_share`` (share of pair ends per label).
    """
    by_id = {v.video_id: v for v in videos}
    missing = [vid for vid in pairs.video_ids if vid not in by_id]
    if missing:
        raise ValueError(f"pairs summary: videos {missing} of the pair set are not in the given videos")
    bags = np.array([by_id[vid].bag_id for vid in pairs.video_ids], dtype=object)
    defs = np.array([by_id[vid].deformation for vid in pairs.video_ids], dtype=object)
    k = len(pairs)
    bag_a, bag_b = bags[pairs.video_a], bags[pairs.video_b]
    def_a, def_b = defs[pairs.video_a], defs[pairs.video_b]
    per_bag: Counter[str] = Counter()
    for a, b in zip(bag_a, bag_b):
        per_bag[a] += 1
        if b != a:
            per_bag[b] += 1
    mix = Counter("-".join(sorted((a, b))) for a, b in zip(def_a, def_b))
    ends = Counter(list(def_a) + list(def_b))
    return {
        "count": k,
        "expected_count": pairs.n_possible * p_m,
        "n_frames": pairs.n_frames,
        "n_possible": pairs.n_possible,
        "pairs_per_bag": dict(sorted(per_bag.items())),
        "cross_bag_share": float(np.mean(bag_a != bag_b)) if k else 0.0,
        "same_video_share": float(np.mean(pairs.video_a == pairs.video_b)) if k else 0.0,
        "deformation_mix": dict(sorted(mix.items())),
        "deformation_share": {d: c / (2 * k) for d, c in sorted(ends.items())} if k else {},
    }
