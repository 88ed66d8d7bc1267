"""The pairs stage on a real track store: usable frames, reproducible npz, exclusions, summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dexknot.correspondence.pairs_stage import (
    PAIRS_FILE,
    SUMMARY_FILE,
    PairsError,
    load_video_frames,
    read_pairs,
    run_pairs,
)
from dexknot.io.track_store import TrackStoreError, write_track_index, write_tracked_video

N_FRAMES, N_PC = 30, 16
# (video id, bag, deformation); frames 0..4 of every video are invalid, frame 5 has too few labels
VIDEOS = [("bag01_VC_001", "bag01", "VC"), ("bag01_TF_001", "bag01", "TF"), ("bag02_IF_001", "bag02", "IF"),
          ("bag02_HC_001", "bag02", "HC")]


def _track_store(root: Path) -> Path:
    entries = []
    for video_id, bag, deformation in VIDEOS:
        frame_valid = np.ones(N_FRAMES, bool)
        frame_valid[:5] = False
        keypoint_index = np.tile(np.arange(10, dtype=np.int32), (N_FRAMES, 1))
        keypoint_index[5, 3:] = -1  # 3 labelled keypoints
        arrays = {
            "mask": np.zeros((N_FRAMES, 4, 4), np.uint8),
            "tracks_2d": np.zeros((N_FRAMES, 10, 2), np.float32),
            "visible": np.ones((N_FRAMES, 10), bool),
            "keypoints_3d": np.zeros((N_FRAMES, 10, 3), np.float32),
            "keypoints_valid": np.ones((N_FRAMES, 10), bool),
            "keypoint_index": keypoint_index,
            "cloud": np.zeros((N_FRAMES, N_PC, 3), np.float32),
            "cloud_valid": np.ones(N_FRAMES, bool),
            "frame_valid": frame_valid,
        }
        write_tracked_video(root, video_id, {"bag_id": bag, "deformation": deformation}, arrays, 3)
        entries.append({"video_id": video_id, "bag_id": bag, "deformation": deformation, "n_frames": N_FRAMES,
                        "n_valid_frames": int(frame_valid.sum()), "path": f"videos/{video_id}.zarr"})
    write_track_index(root, entries, N_PC)
    return root


@pytest.fixture
def tracks(tmp_path: Path) -> Path:
    return _track_store(tmp_path / "tracks")


def test_usable_frames_need_track_validity_and_enough_labels(tracks: Path) -> None:
    videos = load_video_frames(tracks, min_valid_keypoints=6)
    assert [v.video_id for v in videos] == sorted(v[0] for v in VIDEOS)
    for v in videos:
        assert v.valid.shape == (N_FRAMES,) and not v.valid[:6].any() and v.valid[6:].all()
    assert load_video_frames(tracks, min_valid_keypoints=3)[0].valid[5]


def test_pairs_are_reproducible_and_join_usable_frames(tracks: Path, tmp_path: Path) -> None:
    summary = run_pairs(tracks, tmp_path / "a", p_m=0.05, seed=11, exclude_deformations=[], min_valid_keypoints=6)
    run_pairs(tracks, tmp_path / "b", p_m=0.05, seed=11, exclude_deformations=[], min_valid_keypoints=6)
    assert (tmp_path / "a" / PAIRS_FILE).read_bytes() == (tmp_path / "b" / PAIRS_FILE).read_bytes()
    other = run_pairs(tracks, tmp_path / "c", p_m=0.05, seed=12, exclude_deformations=[], min_valid_keypoints=6)
    pairs, pairs_c = read_pairs(tmp_path / "a" / PAIRS_FILE), read_pairs(tmp_path / "c" / PAIRS_FILE)
    assert not (len(pairs) == len(pairs_c) and np.array_equal(pairs.frame_a, pairs_c.frame_a)), "the seed matters"
    n_usable = len(VIDEOS) * (N_FRAMES - 6)
    assert pairs.n_frames == n_usable and pairs.n_possible == n_usable * (n_usable - 1) // 2
    assert len(pairs) == summary["count"] > 0 and other["count"] > 0
    # every pair joins two usable frames (frames 6.. of each video)
    assert pairs.frame_a.min() >= 6 and pairs.frame_b.min() >= 6
    with np.load(tmp_path / "a" / PAIRS_FILE) as data:
        assert float(data["p_m"]) == 0.05 and int(data["seed"]) == 11
    written = json.loads((tmp_path / "a" / SUMMARY_FILE).read_text())
    assert written["count"] == summary["count"] and written["exclude_deformations"] == []


def test_summary_counts_bags_cross_bag_share_and_mix(tracks: Path, tmp_path: Path) -> None:
    summary = run_pairs(tracks, tmp_path / "out", p_m=0.2, seed=0, exclude_deformations=[], min_valid_keypoints=6)
    pairs = read_pairs(tmp_path / "out" / PAIRS_FILE)
    bag_of = {video_id: bag for video_id, bag, _ in VIDEOS}
    bags_a = np.array([bag_of[pairs.video_ids[i]] for i in pairs.video_a])
    bags_b = np.array([bag_of[pairs.video_ids[i]] for i in pairs.video_b])
    assert summary["cross_bag_share"] == pytest.approx(np.mean(bags_a != bags_b))
    assert summary["pairs_per_bag"]["bag01"] == int(np.sum((bags_a == "bag01") | (bags_b == "bag01")))
    assert sum(summary["deformation_mix"].values()) == summary["count"]
    assert set(summary["deformation_mix"]) <= {"-".join(sorted((a, b))) for a in "VC TF IF HC".split()
                                               for b in "VC TF IF HC".split()}
    # with half of the frames' pairs crossing bags by construction, the share is near 0.5
    assert 0.4 < summary["cross_bag_share"] < 0.65


def test_excluded_deformations_leave_no_trace(tracks: Path, tmp_path: Path) -> None:
    summary = run_pairs(tracks, tmp_path / "out", p_m=0.2, seed=0, exclude_deformations=["TF", "IF"],
                        min_valid_keypoints=6)
    pairs = read_pairs(tmp_path / "out" / PAIRS_FILE)
    assert pairs.video_ids == ("bag01_VC_001", "bag02_HC_001")
    assert set(summary["deformation_share"]) == {"VC", "HC"}
    assert not any(label in key for key in summary["deformation_mix"] for label in ("TF", "IF"))
    assert json.loads((tmp_path / "out" / SUMMARY_FILE).read_text())["exclude_deformations"] == ["IF", "TF"]


def test_empty_pair_set_says_which_param_to_raise(tracks: Path, tmp_path: Path) -> None:
    with pytest.raises(PairsError, match=r"0 pairs drawn .* raise pairs.p_m"):
        run_pairs(tracks, tmp_path / "out", p_m=1e-9, seed=0, exclude_deformations=[], min_valid_keypoints=6)
    with pytest.raises(PairsError, match=r"only 0 usable frames .* after excluding"):
        run_pairs(tracks, tmp_path / "out", p_m=0.1, seed=0, exclude_deformations=["VC", "TF", "IF", "HC"],
                  min_valid_keypoints=6)
    assert not (tmp_path / "out" / PAIRS_FILE).exists()


def test_missing_track_store_names_the_stage(tmp_path: Path) -> None:
    with pytest.raises(TrackStoreError, match="run the track stage"):
        run_pairs(tmp_path / "nothing", tmp_path / "out", p_m=0.1, seed=0, exclude_deformations=[],
                  min_valid_keypoints=6)
