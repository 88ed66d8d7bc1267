"""Encoder data from the track store: subsampling, video split, reference choice, pair building."""

from __future__ import annotations

import numpy as np
import pytest

from dexknot.correspondence.pairs_stage import PAIRS_FILE, read_pairs
from dexknot.correspondence.track_pairs import (
    EncoderDataError,
    VideoInfo,
    choose_reference,
    evenly_spaced,
    load_track_frames,
    split_videos,
    subsample_cloud,
    training_pairs,
)
from tests.correspondence.track_fixture import write_pair_list, write_track_store


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    tracks = write_track_store(root / "tracks")
    return tracks, write_pair_list(tracks, root / "pairs")


def test_subsampling_keeps_the_keypoint_points_and_is_seeded():
    rng = np.random.default_rng(0)
    cloud = rng.random((50, 3)).astype(np.float32)
    idx = np.array([3, 40, -1, 7])
    color = rng.random((50, 3)).astype(np.float32)
    out, new_idx, out_color = subsample_cloud(cloud, idx, 20, np.random.default_rng(1), color)
    assert out.shape == (20, 3) and new_idx[2] == -1
    np.testing.assert_array_equal(out[new_idx[[0, 1, 3]]], cloud[idx[[0, 1, 3]]])
    np.testing.assert_array_equal(out_color[new_idx[[0, 1, 3]]], color[idx[[0, 1, 3]]])
    again, _, no_color = subsample_cloud(cloud, idx, 20, np.random.default_rng(1))
    assert no_color is None
    np.testing.assert_array_equal(out, again)
    with pytest.raises(EncoderDataError, match="encoder.model.n_points=60"):
        subsample_cloud(cloud, idx, 60, rng)


def test_frames_load_with_labels_and_requested_frames_are_checked(store):
    tracks, _ = store
    videos, frames = load_track_frames(tracks, 128, seed=0)
    assert [v.video_id for v in videos] == ["b1_TF", "b1_VC", "b2_TF", "b2_VC", "b3_TF", "b3_VC"]
    frame = frames[("b2_VC", 3)]
    assert frame.cloud.shape == (128, 3)
    labelled = frame.valid
    np.testing.assert_allclose(frame.cloud[frame.keypoint_idx[labelled]], frame.keypoints_3d[labelled], atol=1e-6)
    _, some = load_track_frames(tracks, 128, seed=0, frames={"b1_VC": [0, 2]})
    assert sorted(some) == [("b1_VC", 0), ("b1_VC", 2)]
    with pytest.raises(EncoderDataError, match="frames \\[9\\] are not usable"):
        load_track_frames(tracks, 128, seed=0, frames={"b1_VC": [9]})


def test_split_is_by_video_per_deformation_and_keeps_training_videos():
    videos = [VideoInfo(f"v{d}{i}", "b", d) for d in ("VC", "TF") for i in range(3)] + [VideoInfo("lone", "b", "IF")]
    train, held = split_videos(videos, 1, seed=0, keep_in_training=["vVC0"])
    assert len(held) == 2 and {h[:3] for h in held} == {"vVC", "vTF"} and "vVC0" not in held
    assert "lone" in train and set(train) | set(held) == {v.video_id for v in videos}
    assert split_videos(videos, 1, seed=0, keep_in_training=["vVC0"]) == (train, held)
    # Asking for more than a deformation has leaves it one training video.
    assert len(split_videos(videos, 5, seed=0)[1]) == 4


def test_reference_choice_defaults_and_errors(store):
    tracks, _ = store
    videos, frames = load_track_frames(tracks, 128, seed=0)
    chosen = choose_reference(videos, frames, "", "VC", -1, tracks)
    assert (chosen.video_id, chosen.frame) == ("b1_VC", 0) and chosen.valid.all()
    with pytest.raises(EncoderDataError, match="'nope' is not in the track store"):
        choose_reference(videos, frames, "nope", "VC", -1, tracks)
    with pytest.raises(EncoderDataError, match="reference_frame=17 of b1_VC is not a usable frame"):
        choose_reference(videos, frames, "b1_VC", "VC", 17, tracks)
    incomplete = next(t for (v, t), f in frames.items() if v == "b2_TF" and not f.valid.all())
    with pytest.raises(EncoderDataError, match="unlabelled; the reference needs all 10"):
        choose_reference(videos, frames, "b2_TF", "VC", incomplete, tracks)
    with pytest.raises(EncoderDataError, match="no HC video"):
        choose_reference(videos, frames, "", "HC", -1, tracks)


def test_training_pairs_only_join_training_videos_and_need_a_shared_keypoint(store):
    tracks, pairs_dir = store
    videos, frames = load_track_frames(tracks, 128, seed=0)
    pair_set = read_pairs(pairs_dir / PAIRS_FILE)
    train = ["b1_VC", "b1_TF", "b2_VC"]
    pairs = training_pairs(pair_set, frames, train, pairs_dir / PAIRS_FILE)
    n_frames = 3 * 6
    assert len(pairs) == n_frames * (n_frames - 1) // 2
    for pair in pairs:
        assert (pair.valid1 & pair.valid2).any() and pair.cloud1.shape == (128, 3)
    with pytest.raises(EncoderDataError, match="no valid training pair: .* touch a held-out or excluded video"):
        training_pairs(pair_set, frames, [], pairs_dir / PAIRS_FILE)


def test_evenly_spaced_keeps_the_ends():
    assert evenly_spaced([5, 1, 3], 10) == [1, 3, 5]
    assert evenly_spaced(list(range(10)), 3) == [0, 4, 9]
