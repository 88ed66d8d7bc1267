"""The track store: layout checks on write, atomic groups, index and read access."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dexknot.io.track_store import (
    ARRAYS,
    TrackedVideo,
    TrackStoreError,
    read_track_index,
    video_path,
    write_track_index,
    write_tracked_video,
)

T, H, W, N_PC = 3, 12, 16, 32


def _arrays(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "mask": (rng.random((T, H, W)) > 0.5).astype(np.uint8),
        "tracks_2d": rng.uniform(0, W, (T, 10, 2)).astype(np.float32),
        "visible": rng.random((T, 10)) > 0.3,
        "keypoints_3d": rng.normal(size=(T, 10, 3)).astype(np.float32),
        "keypoints_valid": rng.random((T, 10)) > 0.3,
        "keypoint_index": rng.integers(-1, N_PC, (T, 10)).astype(np.int32),
        "cloud": rng.normal(size=(T, N_PC, 3)).astype(np.float32),
        "cloud_valid": np.array([True, False, True]),
        "frame_valid": np.array([True, False, False]),
    }


def test_written_video_reads_back_identically(tmp_path: Path) -> None:
    arrays = _arrays()
    path = write_tracked_video(tmp_path, "bag01_VC_001", {"bag_id": "bag01", "deformation": "VC", "n_points": N_PC},
                               arrays, compression_level=3)
    assert path == video_path(tmp_path, "bag01_VC_001")
    video = TrackedVideo.open(path)
    assert (video.video_id, video.bag_id, video.deformation, video.n_frames) == ("bag01_VC_001", "bag01", "VC", T)
    for name in ARRAYS:
        np.testing.assert_array_equal(video[name][...], arrays[name])
    assert video["mask"].chunks == (1, H, W) and video["cloud"].chunks == (1, N_PC, 3)
    with pytest.raises(KeyError, match="cloud_rgb"):
        video["cloud_rgb"]
    with pytest.raises(KeyError, match="not a track array"):
        video["rgb"]
    assert not list(tmp_path.glob("videos/.*")), "no temp folder left behind"


def test_optional_cloud_colour_is_stored_when_given(tmp_path: Path) -> None:
    arrays = {**_arrays(), "cloud_rgb": np.full((T, N_PC, 3), 7, np.uint8)}
    video = TrackedVideo.open(write_tracked_video(tmp_path, "v", {"bag_id": "b", "deformation": "HC"}, arrays, 3))
    assert video["cloud_rgb"].shape == (T, N_PC, 3) and int(video["cloud_rgb"][1, 0, 2]) == 7


@pytest.mark.parametrize("name, bad", [("visible", np.zeros((T, 10), np.uint8)),
                                       ("cloud", np.zeros((T + 1, N_PC, 3), np.float32)),
                                       ("keypoint_index", np.zeros((T, 10, 1), np.int32))])
def test_wrong_dtype_or_shape_is_refused_by_name(tmp_path: Path, name: str, bad: np.ndarray) -> None:
    with pytest.raises(TrackStoreError, match=name):
        write_tracked_video(tmp_path, "v", {"bag_id": "b", "deformation": "VC"}, {**_arrays(), name: bad}, 3)
    assert not video_path(tmp_path, "v").exists()


def test_missing_array_is_refused(tmp_path: Path) -> None:
    arrays = _arrays()
    del arrays["frame_valid"]
    with pytest.raises(TrackStoreError, match="frame_valid"):
        write_tracked_video(tmp_path, "v", {"bag_id": "b", "deformation": "VC"}, arrays, 3)


def test_index_is_sorted_and_versioned(tmp_path: Path) -> None:
    write_track_index(tmp_path, [{"video_id": "b", "path": "videos/b.zarr"}, {"video_id": "a", "path": "videos/a.zarr"}],
                      n_points=N_PC)
    assert [e["video_id"] for e in read_track_index(tmp_path)] == ["a", "b"]
    data = json.loads((tmp_path / "index.json").read_text())
    assert data["n_points"] == N_PC
    data["store_version"] = 99
    (tmp_path / "index.json").write_text(json.dumps(data))
    with pytest.raises(TrackStoreError, match="store_version"):
        read_track_index(tmp_path)


def test_missing_index_says_which_stage_to_run(tmp_path: Path) -> None:
    with pytest.raises(TrackStoreError, match="run the track stage"):
        read_track_index(tmp_path)


def test_opening_a_non_track_group_fails_clearly(tmp_path: Path) -> None:
    with pytest.raises(TrackStoreError, match="not a readable track group|store_version"):
        TrackedVideo.open(tmp_path / "missing.zarr")


def test_damaged_index_is_named(tmp_path: Path) -> None:
    """Issue 21.5: a damaged index.json raised a JSONDecodeError naming no file."""
    (tmp_path / "index.json").write_text('{"store_version": 1, "vid')
    with pytest.raises(TrackStoreError, match=r"index\.json: damaged track index"):
        read_track_index(tmp_path)
