"""InfoNCE over keypoint correspondences between two clouds (DexKnot / UniGarmentManip).

For keypoint i of cloud 1 (the anchor a = F1(p_i)), the positive is keypoint i of cloud 2
(q = F2(p'_i)) and the negatives are m random other points n_1..n_m of cloud 2, drawn
uniformly without replacement among the points farther than ``exclusion_radius`` from the
positive (so near-duplicates of the positive are not pushed away). With unit features and
temperature tau:

    loss_i = -log( exp(a.q / tau) / (exp(a.q / tau) + sum_j exp(a.n_j / tau)) )

The loss is the mean over the valid (pair, keypoint) entries; invalid ones (keypoint not
tracked in either cloud) are dropped before anything is computed or sampled, so they
change neither the value nor the random draws of the valid entries.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor
from torch.nn import functional as F

from dexknot.config.encoder import InfoNCEConfig

__all__ = ["InfoNCEConfig", "info_nce", "keypoint_info_nce", "pair_info_nce", "sample_negatives"]

log = logging.getLogger(__name__)


def info_nce(anchor: Tensor, positive: Tensor, negatives: Tensor, temperature: float) -> Tensor:
    """Per-anchor InfoNCE.

    Args:
        anchor: (M, d); positive: (M, d); negatives: (M, m, d); features as given (unit norm
        expected, not enforced). temperature: tau > 0.
    Returns:
        (M,) losses -log softmax([a.q, a.n_1, ..., a.n_m] / tau)[0].
    """
    pos = (anchor * positive).sum(-1, keepdim=True)
    neg = torch.einsum("md,mkd->mk", anchor, negatives)
    logits = torch.cat([pos, neg], dim=1) / temperature
    return -F.log_softmax(logits, dim=1)[:, 0]


def sample_negatives(xyz: Tensor, positive_xyz: Tensor, n_negatives: int, exclusion_radius: float,
                     generator: torch.Generator | None = None) -> Tensor:
    """Indices of negatives for each positive, uniformly among points beyond ``exclusion_radius``.

    Args:
        xyz: (M, N, 3) the cloud each positive lives in (one row per anchor);
        positive_xyz: (M, 3).
    Returns:
        (M, n_negatives) int64 indices into N; without replacement when every row has at
        least ``n_negatives`` eligible points, otherwise with replacement (logged).
    Raises:
        ValueError if a row has no eligible point at all.
    """
    far = (xyz - positive_xyz[:, None]).square().sum(-1) > exclusion_radius ** 2
    eligible = far.sum(dim=1)
    if bool((eligible == 0).any()):
        raise ValueError(f"InfoNCE: no point of cloud 2 lies farther than exclusion_radius={exclusion_radius} "
                         "from a positive keypoint; lower exclusion_radius")
    replacement = bool((eligible < n_negatives).any())
    if replacement:
        log.debug("InfoNCE: only %d eligible negatives for m=%d; sampling with replacement",
                  int(eligible.min()), n_negatives)
    return torch.multinomial(far.float(), n_negatives, replacement=replacement, generator=generator)


def keypoint_info_nce(feat1: Tensor, feat2: Tensor, xyz2: Tensor, kp_idx1: Tensor, kp_idx2: Tensor, valid: Tensor,
                      config: InfoNCEConfig, generator: torch.Generator | None = None) -> Tensor:
    """Mean InfoNCE of cloud-1 keypoints (anchors) against cloud 2, one direction.

    Args:
        feat1, feat2: (B, N, d) per-point features of the clouds of B pairs.
        xyz2: (B, N, 3) cloud 2 points (for the exclusion radius, same units as it).
        kp_idx1, kp_idx2: (B, K) int64 keypoint point indices; valid: (B, K) bool.
        generator: for the negative draws (seeded training).
    Returns:
        scalar loss; exactly 0 (still differentiable) when no entry is valid.
    """
    b, n, _ = feat1.shape
    if kp_idx1.shape != valid.shape or kp_idx2.shape != valid.shape or valid.shape[0] != b:
        raise ValueError(f"InfoNCE: kp_idx1 {tuple(kp_idx1.shape)}, kp_idx2 {tuple(kp_idx2.shape)} and valid "
                         f"{tuple(valid.shape)} must all be (B={b}, K)")
    pair, key = torch.nonzero(valid.bool(), as_tuple=True)
    if pair.numel() == 0:
        return (feat1.sum() + feat2.sum()) * 0.0
    i1, i2 = kp_idx1[pair, key], kp_idx2[pair, key]
    anchor = feat1[pair, i1]
    positive = feat2[pair, i2]
    neg_idx = sample_negatives(xyz2[pair], xyz2[pair, i2], config.n_negatives, config.exclusion_radius, generator)
    negatives = feat2[pair[:, None], neg_idx]
    return info_nce(anchor, positive, negatives, config.temperature).mean()


def pair_info_nce(feat1: Tensor, feat2: Tensor, xyz1: Tensor, xyz2: Tensor, kp_idx1: Tensor, kp_idx2: Tensor,
                  valid: Tensor, config: InfoNCEConfig, generator: torch.Generator | None = None) -> Tensor:
    """The training loss: 1->2, or the mean of 1->2 and 2->1 when ``config.symmetric``. Shapes as
    :func:`keypoint_info_nce`; ``valid`` should be valid1 & valid2."""
    loss = keypoint_info_nce(feat1, feat2, xyz2, kp_idx1, kp_idx2, valid, config, generator)
    if config.symmetric:
        loss = 0.5 * (loss + keypoint_info_nce(feat2, feat1, xyz1, kp_idx2, kp_idx1, valid, config, generator))
    return loss
