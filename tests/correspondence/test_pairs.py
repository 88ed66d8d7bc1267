"""Pair sampling: binomial count, uniform distinct pairs, reproducibility, exclusions."""

from __future__ import annotations

import numpy as np
import pytest

from dexknot.correspondence.pairs import VideoFrames, decode_pair_index, sample_pairs, summarise_pairs


def _videos(n_frames: int = 60) -> list[VideoFrames]:
    out = []
    for i, (bag, deform) in enumerate([("b0", "VC"), ("b0", "HC"), ("b1", "DC"), ("b1", "TF"), ("b2", "IF"), ("b2", "VC")]):
        valid = np.ones(n_frames, bool)
        valid[::7] = False  # some invalid frames
        out.append(VideoFrames(f"v{i}", bag, deform, valid))
    return out


def test_decode_pair_index_is_the_inverse_of_the_triangular_numbering():
    n = 300
    i, j = np.triu_indices(n, k=1)
    k = j * (j - 1) // 2 + i
    di, dj = decode_pair_index(k)
    np.testing.assert_array_equal(di, i)
    np.testing.assert_array_equal(dj, j)
    big = np.array([2**61 + 12345, 10**17], np.int64)
    bi, bj = decode_pair_index(big)
    assert np.all(bj * (bj - 1) // 2 + bi == big) and np.all((0 <= bi) & (bi < bj))


def test_pairs_are_distinct_valid_and_ordered():
    videos = _videos()
    pairs = sample_pairs(videos, 0.05, seed=1)
    n_valid = sum(int(v.valid.sum()) for v in videos)
    assert pairs.n_frames == n_valid and pairs.n_possible == n_valid * (n_valid - 1) // 2
    a = np.stack([pairs.video_a, pairs.frame_a], 1)
    b = np.stack([pairs.video_b, pairs.frame_b], 1)
    assert not np.any(np.all(a == b, axis=1))
    assert np.all((pairs.video_a < pairs.video_b) | ((pairs.video_a == pairs.video_b) & (pairs.frame_a < pairs.frame_b)))
    keys = {(int(w), int(x), int(y), int(z)) for w, x, y, z in zip(pairs.video_a, pairs.frame_a, pairs.video_b, pairs.frame_b)}
    assert len(keys) == len(pairs)
    for vi, fi in ((pairs.video_a, pairs.frame_a), (pairs.video_b, pairs.frame_b)):
        assert all(videos[v].valid[f] for v, f in zip(vi, fi))


def test_count_matches_the_binomial_expectation():
    videos = _videos()
    p_m = 0.01
    counts = np.array([len(sample_pairs(videos, p_m, seed=s)) for s in range(200)])
    pairs = sample_pairs(videos, p_m, seed=0)
    m = pairs.n_possible
    mean, sd = m * p_m, np.sqrt(m * p_m * (1 - p_m))
    # mean of 200 draws: standard error sd / sqrt(200); 5 standard errors of tolerance
    assert abs(counts.mean() - mean) < 5 * sd / np.sqrt(200)
    assert 0.7 < counts.std() / sd < 1.3


def test_pairs_are_uniform_over_frames():
    videos = _videos(40)
    pairs = sample_pairs(videos, 0.3, seed=5)
    # each valid frame is in a pair with probability-share (N-1) p_m; compare per-video ends
    ends = np.bincount(np.concatenate([pairs.video_a, pairs.video_b]), minlength=len(videos))
    share = ends / ends.sum()
    np.testing.assert_allclose(share, np.full(len(videos), 1 / len(videos)), atol=0.02)


def test_reproducible_and_seed_dependent():
    videos = _videos()
    a, b = sample_pairs(videos, 0.02, seed=7), sample_pairs(videos, 0.02, seed=7)
    c = sample_pairs(videos, 0.02, seed=8)
    for field in ("video_a", "frame_a", "video_b", "frame_b"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert len(a) != len(c) or not np.array_equal(a.frame_a, c.frame_a)


def test_exclude_deformations_removes_those_videos():
    videos = _videos()
    pairs = sample_pairs(videos, 0.05, seed=2, exclude_deformations=["TF", "IF"])
    assert set(pairs.video_ids) == {"v0", "v1", "v2", "v5"}
    summary = summarise_pairs(pairs, videos, 0.05)
    assert not {"TF", "IF"} & set(summary["deformation_share"])
    assert all("TF" not in k and "IF" not in k for k in summary["deformation_mix"])


def test_summary_counts_add_up():
    videos = _videos()
    pairs = sample_pairs(videos, 0.05, seed=3)
    s = summarise_pairs(pairs, videos, 0.05)
    assert s["count"] == len(pairs) and s["expected_count"] == pytest.approx(pairs.n_possible * 0.05)
    assert sum(s["deformation_mix"].values()) == len(pairs)
    assert sum(s["deformation_share"].values()) == pytest.approx(1.0)
    cross = s["cross_bag_share"]
    assert sum(s["pairs_per_bag"].values()) == pytest.approx(len(pairs) * (1 + cross))
    # three equal bags: a random pair joins two different bags 2/3 of the time
    assert cross == pytest.approx(2 / 3, abs=0.05)


def test_bad_inputs():
    with pytest.raises(ValueError, match="p_m"):
        sample_pairs(_videos(), 0.0, seed=0)
    dup = _videos()[:2]
    dup[1] = VideoFrames("v0", "b", "VC", np.ones(3, bool))
    with pytest.raises(ValueError, match="unique"):
        sample_pairs(dup, 0.1, seed=0)
    empty = sample_pairs([VideoFrames("v", "b", "VC", np.zeros(5, bool))], 0.5, seed=0)
    assert len(empty) == 0 and summarise_pairs(empty, [VideoFrames("v", "b", "VC", np.zeros(5, bool))], 0.5)["count"] == 0
