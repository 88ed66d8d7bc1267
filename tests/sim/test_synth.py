import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from dexknot.io.recording import read_folder_recording
from dexknot.sim.catalog import CatalogError
from dexknot.sim.preview import make_previews
from dexknot.sim.synth import run_synth

from .conftest import small_params


def _tree_hash(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_outputs(tmp_path):
    params = small_params(bags=["bag02"], deformations=["IF"], frames_per_video=3)
    run_synth(params, tmp_path / "a", seed=5, progress=False)
    run_synth(params, tmp_path / "b", seed=5, progress=False)
    first, second = _tree_hash(tmp_path / "a"), _tree_hash(tmp_path / "b")
    assert first == second and len(first) > 5
    run_synth(params, tmp_path / "c", seed=6, progress=False)
    assert _tree_hash(tmp_path / "c") != first


@pytest.mark.slow
def test_parallel_equals_serial(tmp_path):
    params = small_params(bags=["bag01", "bag05"], deformations=["VC", "TF"], frames_per_video=3)
    run_synth(params, tmp_path / "serial", seed=1, progress=False)
    run_synth(dataclasses.replace(params, workers=2), tmp_path / "parallel", seed=1, progress=False)
    assert _tree_hash(tmp_path / "serial") == _tree_hash(tmp_path / "parallel")


def test_recording_reads_back_and_previews(tmp_path):
    params = small_params(bags=["bag04"], deformations=["TF", "VC"], frames_per_video=3, annotation_noise_px=2.0)
    summary = run_synth(params, tmp_path, seed=0, progress=False)
    assert summary["n_videos"] == 2 and summary["n_failed"] == 0
    saved = json.loads((tmp_path / "synth_summary.json").read_text())
    assert saved["n_frames"] == 6 and "timing" not in saved
    rec = read_folder_recording(tmp_path / "recordings" / "bag04_TF_001")
    assert rec.meta.bag_id == "bag04" and rec.meta.deformation == "TF" and rec.meta.source.startswith("synthetic")
    assert rec.rgb.shape == (3, 480, 640, 3) and rec.depth.dtype == np.uint16
    gt = rec.ground_truth
    assert gt["keypoints_3d"].shape == (3, 10, 3) and gt["visible"].shape == (3, 10)
    noise = np.abs(rec.annotations.keypoints_xy - gt["keypoints_2d"][0])
    assert 0 < noise.mean() < 6
    figures = make_previews(tmp_path / "recordings", tmp_path / "figures")
    assert Path(figures["contact_sheet"]).stat().st_size > 10_000
    assert Path(figures["gif"]).read_bytes()[:3] == b"GIF"


def test_unstable_video_is_reported_not_written(tmp_path):
    params = small_params(bags=["bag01"], deformations=["VC"], frames_per_video=2, max_handle_stretch=0.0,
                          max_retries=1)
    summary = run_synth(params, tmp_path, seed=0, progress=False)
    assert summary["failed"] == ["bag01_VC_001"] and summary["n_videos"] == 0
    assert len(summary["videos"][0]["unstable"]) == 2
    assert not (tmp_path / "recordings" / "bag01_VC_001").exists()


def test_unknown_bag_is_refused(tmp_path):
    with pytest.raises(CatalogError, match="bag77"):
        run_synth(small_params(bags=["bag77"]), tmp_path, seed=0, progress=False)
