"""Ingest: canonical store written from folder recordings; bad input fails or is skipped, never corrupting."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dexknot.io.ingest import IngestError, discover_recordings, ingest_recordings
from dexknot.io.recording import RecordingError, read_folder_recording
from dexknot.io.store import IngestedVideo, read_index, video_path
from tests.conftest import make_recording


def _ingest(recordings_dir: Path, out: Path, **kwargs):
    return ingest_recordings(discover_recordings(recordings_dir), out, workers=2, progress=False, **kwargs)


def test_store_holds_exact_frames_meta_and_ground_truth(tmp_path: Path) -> None:
    rec = make_recording(tmp_path / "recs" / "bag01_VC_000", n_frames=5)
    make_recording(tmp_path / "recs" / "bag01_TF_000", n_frames=3, seed=1, deformation="TF")
    report = _ingest(tmp_path / "recs", tmp_path / "store", frames_per_chunk=2)
    assert report.metrics()["videos_ingested"] == 2 and report.metrics()["frames_ingested"] == 8
    index = read_index(tmp_path / "store")
    assert [e["video_id"] for e in index] == ["bag01_TF_000", "bag01_VC_000"]
    assert [e["deformation"] for e in index] == ["TF", "VC"]
    video = IngestedVideo.open(video_path(tmp_path / "store", "bag01_VC_000"))
    original = read_folder_recording(rec)
    np.testing.assert_array_equal(video.rgb[...], original.rgb)
    np.testing.assert_array_equal(video.depth[...], original.depth)
    np.testing.assert_allclose(video.depth_metres(0), original.depth[0] * 1e-3, rtol=1e-6)
    np.testing.assert_array_equal(video.annotations.keypoints_xy, original.annotations.keypoints_xy)
    assert video.meta.to_json() == original.meta.to_json()
    np.testing.assert_array_equal(video.ground_truth()["visible"], original.ground_truth["visible"])


def test_bad_recording_fails_run_and_leaves_store_intact(tmp_path: Path) -> None:
    make_recording(tmp_path / "recs" / "a_good")
    _ingest(tmp_path / "recs", tmp_path / "store")
    before = {p: p.read_bytes() for p in (tmp_path / "store").rglob("*") if p.is_file()}
    # A second version of the same video whose depth is missing a frame.
    bad = make_recording(tmp_path / "recs" / "a_good", seed=5)
    (bad / "depth" / "000001.png").unlink()
    make_recording(tmp_path / "recs" / "b_other", seed=2)
    with pytest.raises(IngestError) as info:
        _ingest(tmp_path / "recs", tmp_path / "store")
    assert "a_good" in str(info.value) and "depth/" in str(info.value) and "mismatch" in str(info.value)
    after = {p: p.read_bytes() for p in (tmp_path / "store").rglob("*") if p.is_file()
             if "b_other" not in str(p)}
    assert after == before
    assert not list((tmp_path / "store" / "videos").glob(".*tmp"))


def test_skip_mode_reports_reason(tmp_path: Path) -> None:
    make_recording(tmp_path / "recs" / "good")
    bad = make_recording(tmp_path / "recs" / "bad")
    data = json.loads((bad / "meta.json").read_text())
    data["deformation"] = "ZZ"
    (bad / "meta.json").write_text(json.dumps(data))
    report = _ingest(tmp_path / "recs", tmp_path / "store", on_error="skip")
    assert [e["video_id"] for e in report.ingested] == ["good"]
    assert report.skipped[0]["field"] == "meta.json:deformation"
    assert "ZZ" in report.skipped[0]["problem"]
    assert [e["video_id"] for e in read_index(tmp_path / "store")] == ["good"]


def test_empty_or_missing_input_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(IngestError, match="no recordings found"):
        discover_recordings(tmp_path / "empty")
    with pytest.raises(IngestError, match="not found"):
        discover_recordings(tmp_path / "nowhere")
    (tmp_path / "empty" / "notes").mkdir()
    with pytest.raises(IngestError, match="no meta.json"):
        discover_recordings(tmp_path / "empty")


def test_synthetic_recording_passes_ingest_unchanged(tmp_path: Path) -> None:
    from dexknot.sim.synth import run_synth
    from tests.sim.conftest import small_params

    run_synth(small_params(bags=["bag03"], deformations=["TF"], frames_per_video=3), tmp_path / "raw", seed=3,
              progress=False)
    recordings = discover_recordings(tmp_path / "raw" / "recordings")
    report = ingest_recordings(recordings, tmp_path / "store", workers=1, progress=False)
    assert report.skipped == [] and len(report.ingested) == 1
    original = read_folder_recording(recordings[0])
    video = IngestedVideo.open(video_path(tmp_path / "store", report.ingested[0]["video_id"]))
    np.testing.assert_array_equal(video.rgb[...], original.rgb)
    np.testing.assert_array_equal(video.depth[...], original.depth)
    assert video.meta.to_json() == original.meta.to_json()
    truth = video.ground_truth()
    assert set(truth) == set(original.ground_truth)
    for key, array in original.ground_truth.items():
        np.testing.assert_array_equal(truth[key], array)


def _write_realsense_recording(directory: Path, name: str, n_frames: int = 10) -> tuple[Path, np.ndarray, np.ndarray]:
    """A real ``.db3`` written by pyrealsense2's software device and recorder, with its sidecars."""
    from dexknot.core.camera import Intrinsics
    from dexknot.io.realsense import sidecar_paths, write_realsense_db3

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, size=(n_frames, 480, 640, 3), dtype=np.uint8)
    depth = rng.integers(300, 2000, size=(n_frames, 480, 640), dtype=np.uint16)
    path = directory / f"{name}.db3"
    directory.mkdir(parents=True, exist_ok=True)
    write_realsense_db3(path, rgb, depth, Intrinsics(615.0, 615.0, 320.0, 240.0, 640, 480), 0.001, 30)
    meta_file, annotations_file = sidecar_paths(path)
    meta_file.write_text(json.dumps({"bag_id": "tote", "deformation": "HC", "camera_to_base": np.eye(4).tolist()}))
    keypoints = np.stack([np.linspace(100, 540, 10), np.full(10, 240.0)], axis=1)
    annotations_file.write_text(json.dumps({"frame": 0, "keypoints": keypoints.tolist()}))
    return path, rgb, depth


def test_realsense_db3_recording_is_ingested_with_stream_intrinsics(tmp_path: Path) -> None:
    _, rgb, depth = _write_realsense_recording(tmp_path / "recs", "take01")
    make_recording(tmp_path / "recs" / "bag01_VC_000")
    report = _ingest(tmp_path / "recs", tmp_path / "store")
    assert report.metrics()["videos_ingested"] == 2
    entry = {e["video_id"]: e for e in read_index(tmp_path / "store")}["take01"]
    assert (entry["bag_id"], entry["deformation"], entry["n_frames"], entry["fps"]) == ("tote", "HC", 10, 30.0)
    video = IngestedVideo.open(video_path(tmp_path / "store", "take01"))
    np.testing.assert_array_equal(video.rgb[...], rgb)
    np.testing.assert_array_equal(video.depth[...], depth)
    intr = video.meta.intrinsics
    assert (intr.fx, intr.cx, intr.width, intr.height, video.meta.depth_scale) == (615.0, 320.0, 640, 480, 0.001)
    assert video.ground_truth() is None


def test_realsense_recording_without_annotations_is_named(tmp_path: Path) -> None:
    from dexknot.io.realsense import sidecar_paths

    path, _, _ = _write_realsense_recording(tmp_path / "recs", "take02", n_frames=3)
    sidecar_paths(path)[1].unlink()
    with pytest.raises(IngestError, match=r"take02\.db3.*take02\.annotations\.json.*file missing"):
        _ingest(tmp_path / "recs", tmp_path / "store")
    assert not (tmp_path / "store" / "index.json").exists()


def test_realsense_sidecar_contradicting_the_streams(tmp_path: Path, caplog) -> None:
    """Issue 21.6 and 21.7: sidecar values the streams override are warned about; errors name X.meta.json."""
    from dexknot.io.realsense import RealSenseRecording, sidecar_paths

    path, _, _ = _write_realsense_recording(tmp_path / "recs", "take03", n_frames=2)
    meta_file = sidecar_paths(path)[0]
    meta = json.loads(meta_file.read_text())
    meta_file.write_text(json.dumps({**meta, "fps": 15, "depth_scale": 0.001}))
    assert RealSenseRecording(path).meta.fps == 30.0
    assert "take03.meta.json:fps is 15 but the recording's streams say 30.0" in caplog.text
    assert "depth_scale" not in caplog.text  # an agreeing value is not worth a warning
    meta_file.write_text(json.dumps({**meta, "deformation": "ZZ"}))
    with pytest.raises(RecordingError) as info:
        RealSenseRecording(path)
    assert info.value.field == "take03.meta.json:deformation"
