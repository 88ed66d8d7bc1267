"""Recordings to annotate: folders and RealSense files, with or without annotations yet."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dexknot.annotate.recordings import RecordingSet
from dexknot.core.camera import Intrinsics
from dexknot.io.realsense import write_realsense_db3
from dexknot.io.recording import RecordingError

from .conftest import KEYPOINTS


def test_a_realsense_file_without_annotations_opens_and_saves_its_sidecar(tmp_path):
    root = tmp_path / "recordings"
    root.mkdir()
    intrinsics = Intrinsics(fx=100.0, fy=100.0, cx=80.0, cy=60.0, width=160, height=120)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 120, 160, 3), dtype=np.uint8)
    depth = np.full((2, 120, 160), 900, np.uint16)
    write_realsense_db3(root / "take_TF.db3", rgb, depth, intrinsics, 0.001, 30)
    (root / "take_TF.meta.json").write_text(json.dumps({"bag_id": "bag03", "deformation": "TF",
                                                        "camera_to_base": np.eye(4).tolist()}))
    recordings = RecordingSet(root)
    assert recordings.ids == ["take_TF"] and not recordings.is_annotated("take_TF")
    frame = recordings.get("take_TF")
    assert frame.annotations is None and frame.n_frames == 2 and frame.meta.deformation == "TF"
    np.testing.assert_array_equal(frame.depth, depth[0])
    recordings.save("take_TF", {"keypoints": KEYPOINTS.tolist()}, None, 5.0)
    saved = json.loads((root / "take_TF.annotations.json").read_text())
    np.testing.assert_allclose(saved["keypoints"], KEYPOINTS)
    assert recordings.is_annotated("take_TF")


def test_a_broken_annotation_file_names_the_file(recordings_dir):
    (recordings_dir / "bag01_VC_001" / "annotations.json").write_text('{"keypoints": [[1, 2]]}')
    with pytest.raises(RecordingError, match=r"annotations.json:keypoints.*expected 10 keypoints"):
        RecordingSet(recordings_dir).get("bag01_VC_001")
