"""InfoNCE over keypoints: value, gradient direction, negatives, masking."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch.nn import functional as F

from dexknot.correspondence.infonce import (
    InfoNCEConfig,
    info_nce,
    keypoint_info_nce,
    pair_info_nce,
    sample_negatives,
)


def test_info_nce_equals_hand_computed_value():
    anchor = torch.tensor([[1.0, 0.0]])
    positive = torch.tensor([[0.6, 0.8]])
    negatives = torch.tensor([[[0.0, 1.0], [-1.0, 0.0]]])
    tau = 0.5
    # logits: a.q = 0.6, a.n1 = 0, a.n2 = -1 -> divided by tau: 1.2, 0, -2
    expected = -math.log(math.exp(1.2) / (math.exp(1.2) + math.exp(0.0) + math.exp(-2.0)))
    loss = info_nce(anchor, positive, negatives, tau)
    assert loss.shape == (1,)
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_gradient_step_raises_positive_similarity():
    gen = torch.Generator().manual_seed(0)
    anchor = F.normalize(torch.randn(4, 8, generator=gen), dim=-1).requires_grad_()
    positive = F.normalize(torch.randn(4, 8, generator=gen), dim=-1)
    negatives = F.normalize(torch.randn(4, 6, 8, generator=gen), dim=-1)
    loss = info_nce(anchor, positive, negatives, 0.1).mean()
    loss.backward()
    before = (anchor * positive).sum(-1)
    stepped = F.normalize(anchor - 0.01 * anchor.grad, dim=-1)
    after = (stepped * positive).sum(-1)
    assert (after > before).all()
    assert info_nce(stepped, positive, negatives, 0.1).mean() < loss


def test_negatives_avoid_the_exclusion_ball_and_repeat_only_when_needed():
    gen = torch.Generator().manual_seed(1)
    xyz = torch.rand(3, 400, 3, generator=gen)
    positive = xyz[:, 0]
    idx = sample_negatives(xyz, positive, 50, exclusion_radius=0.3, generator=gen)
    assert idx.shape == (3, 50)
    dist = (xyz[torch.arange(3)[:, None], idx] - positive[:, None]).norm(dim=-1)
    assert (dist > 0.3).all()
    assert all(len(set(row.tolist())) == 50 for row in idx)
    few = sample_negatives(xyz[:, :20], positive, 50, exclusion_radius=0.3, generator=gen)
    assert few.shape == (3, 50)
    with pytest.raises(ValueError, match="exclusion_radius"):
        sample_negatives(xyz, positive, 5, exclusion_radius=10.0)


def _batch(seed: int, b: int = 2, n: int = 200, k: int = 10, d: int = 8):
    gen = torch.Generator().manual_seed(seed)
    feat1 = F.normalize(torch.randn(b, n, d, generator=gen), dim=-1)
    feat2 = F.normalize(torch.randn(b, n, d, generator=gen), dim=-1)
    xyz1, xyz2 = torch.rand(b, n, 3, generator=gen), torch.rand(b, n, 3, generator=gen)
    kp1 = torch.randint(0, n, (b, k), generator=gen)
    kp2 = torch.randint(0, n, (b, k), generator=gen)
    return feat1, feat2, xyz1, xyz2, kp1, kp2


def test_keypoint_loss_matches_manual_assembly():
    feat1, feat2, _, xyz2, kp1, kp2 = _batch(2, b=1, k=2)
    config = InfoNCEConfig(n_negatives=5, temperature=0.1, exclusion_radius=0.05)
    valid = torch.ones(1, 2, dtype=torch.bool)
    loss = keypoint_info_nce(feat1, feat2, xyz2, kp1, kp2, valid, config, torch.Generator().manual_seed(3))
    neg = sample_negatives(xyz2[[0, 0]], xyz2[0, kp2[0]], 5, 0.05, torch.Generator().manual_seed(3))
    expected = info_nce(feat1[0, kp1[0]], feat2[0, kp2[0]], feat2[0][neg], 0.1).mean()
    torch.testing.assert_close(loss, expected)


def test_invalid_keypoints_do_not_change_the_loss():
    feat1, feat2, xyz1, xyz2, kp1, kp2 = _batch(4)
    config = InfoNCEConfig(n_negatives=20, symmetric=True)
    valid = torch.ones(2, 10, dtype=torch.bool)
    valid[:, 7:] = False
    valid[0, 2] = False
    loss = pair_info_nce(feat1, feat2, xyz1, xyz2, kp1, kp2, valid, config, torch.Generator().manual_seed(5))
    # Other (junk) indices at the invalid keypoints, as a zero-filled input would have: the
    # same loss, bit for bit (the invalid entries are dropped before negatives are drawn).
    kp1_junk, kp2_junk = kp1.clone(), kp2.clone()
    kp1_junk[~valid] = 0
    kp2_junk[~valid] = 199
    junk = pair_info_nce(feat1, feat2, xyz1, xyz2, kp1_junk, kp2_junk, valid, config,
                         torch.Generator().manual_seed(5))
    assert torch.equal(loss, junk)
    # Feeding the invalid entries (as zero indices) instead of masking them changes the loss.
    unmasked = pair_info_nce(feat1, feat2, xyz1, xyz2, kp1_junk, kp2_junk, torch.ones_like(valid), config,
                             torch.Generator().manual_seed(5))
    assert not torch.isclose(unmasked, loss)
    # And it equals the loss of the valid columns alone when whole columns are invalid.
    cols = valid.clone()
    cols[0, 2] = True
    full = pair_info_nce(feat1, feat2, xyz1, xyz2, kp1, kp2, cols, config, torch.Generator().manual_seed(6))
    dropped = pair_info_nce(feat1, feat2, xyz1, xyz2, kp1[:, :7], kp2[:, :7], cols[:, :7], config,
                            torch.Generator().manual_seed(6))
    assert torch.equal(full, dropped)


def test_no_valid_keypoint_gives_zero_with_gradient():
    feat1, feat2, xyz1, xyz2, kp1, kp2 = _batch(7)
    feat1.requires_grad_()
    loss = pair_info_nce(feat1, feat2, xyz1, xyz2, kp1, kp2, torch.zeros(2, 10, dtype=torch.bool), InfoNCEConfig())
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(feat1.grad, torch.zeros_like(feat1))


def test_symmetric_loss_averages_both_directions():
    feat1, feat2, xyz1, xyz2, kp1, kp2 = _batch(8)
    valid = torch.ones(2, 10, dtype=torch.bool)
    base = InfoNCEConfig(n_negatives=30)
    sym = dataclasses.replace(base, symmetric=True)
    gen = torch.Generator().manual_seed(9)
    forward = keypoint_info_nce(feat1, feat2, xyz2, kp1, kp2, valid, base, gen)
    backward = keypoint_info_nce(feat2, feat1, xyz1, kp2, kp1, valid, base, gen)
    both = pair_info_nce(feat1, feat2, xyz1, xyz2, kp1, kp2, valid, sym, torch.Generator().manual_seed(9))
    torch.testing.assert_close(both, 0.5 * (forward + backward))


def test_perfect_features_give_low_loss():
    # Identical clouds and features: the positive is the anchor itself.
    _, feat2, _, xyz2, _, kp2 = _batch(10, d=64)
    valid = torch.ones(2, 10, dtype=torch.bool)
    config = InfoNCEConfig(n_negatives=30, temperature=0.05)
    perfect = keypoint_info_nce(feat2, feat2, xyz2, kp2, kp2, valid, config, torch.Generator().manual_seed(0))
    shuffled = keypoint_info_nce(feat2, feat2, xyz2, kp2.roll(1, dims=1), kp2, valid, config,
                                 torch.Generator().manual_seed(0))
    assert perfect < 0.1 < shuffled


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="temperature"):
        InfoNCEConfig(temperature=0.0)
    with pytest.raises(ValueError, match="n_negatives"):
        InfoNCEConfig(n_negatives=0)
