"""Ingest: canonical store written from folder recordings; bad input fails or is skipped, never corrupting."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dexknot.ingest import IngestError, discover_recordings, ingest_recordings
from dexknot.io.recording import read_folder_recording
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
