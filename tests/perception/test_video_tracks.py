"""The track stage's work on short videos recorded with the simulated bag world.

The videos go through the real chain: sim -> folder recording -> ingest -> track.
They are small (4 frames, 320 x 240) and the clouds have 256 points, to stay fast.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import dexknot.sim  # noqa: F401  (selects MUJOCO_GL=egl before mujoco is imported)
from dexknot.config import SynthHandParams, SynthParams, SynthWorldParams, TrackParams
from dexknot.io.ingest import ingest_recordings
from dexknot.io.recording import Annotations, write_folder_recording
from dexknot.io.store import IngestedVideo
from dexknot.io.track_store import TrackedVideo, read_track_index
from dexknot.perception.backends import BackendUnavailableError
from dexknot.perception.tracking_metrics import TAPVID_THRESHOLDS
from dexknot.perception.video_tracks import TrackError, track_ingested_video, track_videos
from dexknot.sim.catalog import load_catalog
from dexknot.sim.manual_video import VideoResult
from dexknot.sim.synth import simulate_with_retries
from tests.conftest import REPO_ROOT

N_FRAMES, WIDTH, HEIGHT = 4, 320, 240


def _track_params(**changes) -> TrackParams:
    """The track defaults with small clouds (the tiny images hold a few thousand bag pixels)."""
    cloud = dataclasses.replace(TrackParams().cloud, n_points=256, max_points_before_filter=1024, min_points=64)
    return dataclasses.replace(TrackParams(cloud=cloud, workers=1), **changes)


@pytest.fixture(scope="module")
def sim_videos() -> dict[str, VideoResult]:
    """A VC video with hands and a TF video, simulated once for the module."""
    world = SynthWorldParams(fx=307.5, fy=307.5)
    params = SynthParams(catalog=str(REPO_ROOT / "configs" / "bags.yaml"), frames_per_video=N_FRAMES, width=WIDTH,
                         height=HEIGHT, workers=1, world=world)
    catalog = load_catalog(params.catalog)
    return {"bag01_VC_001": simulate_with_retries(catalog.bags["bag01"], "VC", params, 3, "bag01_VC_001", True)[0],
            "bag02_TF_001": simulate_with_retries(catalog.bags["bag02"], "TF",
                                                  dataclasses.replace(params, hand=SynthHandParams(render=False)),
                                                  3, "bag02_TF_001", True)[0]}


def _ingest(tmp_path: Path, videos: dict[str, VideoResult]) -> list[Path]:
    recordings = []
    for video_id, v in videos.items():
        recordings.append(write_folder_recording(tmp_path / "raw" / video_id, v.meta, v.rgb, v.depth, v.annotations,
                                                 v.ground_truth))
    ingest_recordings(recordings, tmp_path / "ingested", workers=1, progress=False)
    return [tmp_path / "ingested" / "videos" / f"{video_id}.zarr" for video_id in videos]


def test_store_has_the_documented_shapes_and_consistent_validity(tmp_path, sim_videos):
    paths = _ingest(tmp_path, sim_videos)
    params = _track_params(cloud_colour=True)
    report = track_videos(paths, tmp_path / "tracks", params, seed=5, progress=False)
    index = read_track_index(tmp_path / "tracks")
    assert [e["video_id"] for e in index] == sorted(sim_videos)
    for entry, v in zip(index, report.videos):
        video = TrackedVideo.open(tmp_path / "tracks" / entry["path"])
        n = params.cloud.n_points
        shapes = {name: video[name].shape for name in ("mask", "tracks_2d", "visible", "keypoints_3d",
                                                       "keypoints_valid", "keypoint_index", "cloud", "cloud_rgb",
                                                       "cloud_valid", "frame_valid")}
        assert shapes == {"mask": (N_FRAMES, HEIGHT, WIDTH), "tracks_2d": (N_FRAMES, 10, 2),
                          "visible": (N_FRAMES, 10), "keypoints_3d": (N_FRAMES, 10, 3),
                          "keypoints_valid": (N_FRAMES, 10), "keypoint_index": (N_FRAMES, 10),
                          "cloud": (N_FRAMES, n, 3), "cloud_rgb": (N_FRAMES, n, 3), "cloud_valid": (N_FRAMES,),
                          "frame_valid": (N_FRAMES,)}
        kp_valid, kp3d = video["keypoints_valid"][...], video["keypoints_3d"][...]
        index_ = video["keypoint_index"][...]
        assert np.all(np.isnan(kp3d[~kp_valid])) and np.all(np.isfinite(kp3d[kp_valid]))
        assert np.all(kp_valid <= video["visible"][...]), "a valid 3-D keypoint is a visible one"
        assert np.all((index_ == -1) | ((index_ >= 0) & (index_ < n)))
        assert np.all(index_[~kp_valid] == -1)
        frame_valid = video["frame_valid"][...]
        assert np.array_equal(frame_valid, video["cloud_valid"][...] & ((index_ >= 0).sum(1) >= params.min_valid_keypoints))
        assert frame_valid.sum() == entry["n_valid_frames"] == v["n_valid_frames"] > 0
        cloud = video["cloud"][...]
        ws_min, ws_max = np.array(params.cloud.workspace_min), np.array(params.cloud.workspace_max)
        assert np.all((cloud[frame_valid] >= ws_min) & (cloud[frame_valid] <= ws_max))
        assert video["cloud_rgb"][...][frame_valid].max() > 0
        # labelled keypoints sit on their cloud point (within the attach distance)
        t, k = np.nonzero(index_ >= 0)
        gap = np.linalg.norm(cloud[t, index_[t, k]] - kp3d[t, k], axis=1)
        assert gap.max() <= params.keypoints.max_attach_distance_m + 1e-6
        np.testing.assert_allclose(video["tracks_2d"][0], sim_videos[entry["video_id"]].annotations.keypoints_xy,
                                   atol=1e-4)
    # tracking quality is measured against the synthetic ground truth
    for v in report.videos:
        q = v["quality"]
        assert {f"delta_{x}" for x in TAPVID_THRESHOLDS} <= set(q)
        assert q["delta_avg"] > 50.0 and q["kp3d_median_mm"] < 20.0, q
        assert len(q["error_px_per_frame"]) == N_FRAMES and q["error_px_per_frame"][0] < 1e-3
    stats = report.stats()
    assert stats["videos"] == 2 and stats["frames"] == 2 * N_FRAMES and stats["frames_per_second"] > 0


def test_output_does_not_depend_on_worker_count(tmp_path, sim_videos):
    paths = _ingest(tmp_path, sim_videos)
    track_videos(paths, tmp_path / "one", _track_params(workers=1), seed=5, progress=False)
    track_videos(paths, tmp_path / "two", _track_params(workers=2), seed=5, progress=False)
    for video_id in sim_videos:
        a = TrackedVideo.open(tmp_path / "one" / "videos" / f"{video_id}.zarr")
        b = TrackedVideo.open(tmp_path / "two" / "videos" / f"{video_id}.zarr")
        for name in ("tracks_2d", "visible", "cloud", "keypoint_index", "frame_valid"):
            np.testing.assert_array_equal(a[name][...], b[name][...], err_msg=name)
    assert (tmp_path / "one" / "index.json").read_bytes() == (tmp_path / "two" / "index.json").read_bytes()


def test_annotation_on_missing_depth_is_warned_and_not_lifted(tmp_path, sim_videos):
    v = sim_videos["bag02_TF_001"]
    depth = v.depth.copy()
    u, w = np.rint(v.annotations.keypoints_xy[0]).astype(int)
    depth[0, w - 4 : w + 5, u - 4 : u + 5] = 0  # no return around keypoint 0 in the annotated frame
    path = write_folder_recording(tmp_path / "raw" / "holed", v.meta, v.rgb, depth, v.annotations, v.ground_truth)
    ingest_recordings([path], tmp_path / "ingested", workers=1, progress=False)
    result = track_ingested_video(IngestedVideo.open(tmp_path / "ingested" / "videos" / "holed.zarr"),
                                  _track_params(), seed=0)
    assert any("annotated keypoints [0] at frame 0 fall on missing depth" in w for w in result.warnings), result.warnings
    assert not result.arrays["keypoints_valid"][0, 0] and result.arrays["keypoint_index"][0, 0] == -1
    assert result.arrays["keypoints_valid"][0, 1:].sum() >= 6


def test_annotation_on_a_later_frame_is_tracked_both_ways(tmp_path, sim_videos):
    v = sim_videos["bag02_TF_001"]
    gt = v.ground_truth
    later = Annotations(keypoints_xy=gt["keypoints_2d"][2].astype(np.float64), frame=2, box=v.annotations.box)
    path = write_folder_recording(tmp_path / "raw" / "late", v.meta, v.rgb, v.depth, later, gt)
    ingest_recordings([path], tmp_path / "ingested", workers=1, progress=False)
    result = track_ingested_video(IngestedVideo.open(tmp_path / "ingested" / "videos" / "late.zarr"),
                                  _track_params(), seed=0)
    tracks = result.arrays["tracks_2d"]
    np.testing.assert_allclose(tracks[2], gt["keypoints_2d"][2], atol=1e-4)
    err = np.linalg.norm(tracks - gt["keypoints_2d"], axis=2)
    both = result.arrays["visible"] & gt["visible"]
    assert both[[0, 1, 3]].sum() >= 15, "frames before and after the annotation are tracked"
    assert np.median(err[both]) < 3.0


def test_unusable_share_fails_naming_the_videos(tmp_path, sim_videos):
    v = sim_videos["bag01_VC_001"]
    blind = write_folder_recording(tmp_path / "raw" / "bag09_VC_001", v.meta, v.rgb, np.zeros_like(v.depth),
                                   v.annotations, v.ground_truth)
    good = write_folder_recording(tmp_path / "raw" / "bag01_VC_001", v.meta, v.rgb, v.depth, v.annotations,
                                  v.ground_truth)
    ingest_recordings([blind, good], tmp_path / "ingested", workers=1, progress=False)
    paths = sorted((tmp_path / "ingested" / "videos").glob("*.zarr"))
    with pytest.raises(TrackError, match=r"1 of 2 videos are unusable.*\n  bag09_VC_001: unusable: .*empty bag mask"):
        track_videos(paths, tmp_path / "tracks", _track_params(max_unusable_video_share=0.2), seed=0, progress=False)
    report = track_videos(paths, tmp_path / "tracks", _track_params(max_unusable_video_share=0.5), seed=0,
                          progress=False)
    status = {e["video_id"]: e["status"] for e in report.videos}
    assert status == {"bag01_VC_001": "ok", "bag09_VC_001": "unusable"}
    blind_entry = next(e for e in report.videos if e["video_id"] == "bag09_VC_001")
    assert any("missing depth" in w for w in blind_entry["warnings"])
    assert any("no valid frame" in w for w in blind_entry["warnings"])
    flags = TrackedVideo.open(tmp_path / "tracks" / "videos" / "bag09_VC_001.zarr")["frame_valid"][...]
    assert not flags.any(), "the bad frames are kept in the store, flagged invalid"


def test_missing_learned_backend_stops_before_any_video(tmp_path, sim_videos):
    paths = _ingest(tmp_path, {"bag02_TF_001": sim_videos["bag02_TF_001"]})
    params = _track_params()
    params = dataclasses.replace(params, tracker=dataclasses.replace(params.tracker, backend="tapir"))
    with pytest.raises(BackendUnavailableError, match="track.tracker.tapir.checkpoint"):
        track_videos(paths, tmp_path / "tracks", params, seed=0, progress=False)
    assert not (tmp_path / "tracks").exists()


def test_no_videos_is_an_error(tmp_path):
    with pytest.raises(TrackError, match="run the ingest stage"):
        track_videos([], tmp_path / "tracks", _track_params(), seed=0, progress=False)
