"""The folder recording format: round trip and every documented bad-input case."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from dexknot.io.recording import FolderRecording, RecordingError, read_folder_recording
from tests.conftest import make_recording


def test_round_trip_is_exact(recording: Path) -> None:
    loaded = read_folder_recording(recording)
    rng = np.random.default_rng(0)
    expected_rgb = rng.integers(0, 256, size=(4, 48, 64, 3), dtype=np.uint8)
    assert loaded.rgb.shape == (4, 48, 64, 3)
    np.testing.assert_array_equal(loaded.rgb, expected_rgb)
    assert loaded.depth.dtype == np.uint16
    assert loaded.meta.deformation == "VC"
    assert loaded.annotations.keypoints_xy.shape == (10, 2)
    assert set(loaded.ground_truth) == {"keypoints_2d", "visible"}


def test_writing_is_byte_identical(tmp_path: Path) -> None:
    first = make_recording(tmp_path / "a")
    second = make_recording(tmp_path / "b")
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert files
    for rel in files:
        assert (first / rel).read_bytes() == (second / rel).read_bytes(), rel


def _edit_json(path: Path, **changes) -> None:
    data = json.loads(path.read_text())
    for key, value in changes.items():
        target = data
        *parents, leaf = key.split(".")
        for parent in parents:
            target = target[parent]
        if value is None:
            del target[leaf]
        else:
            target[leaf] = value
    path.write_text(json.dumps(data))


def _truncated_jpeg(recording: Path, index: int) -> None:
    """Replace a PNG colour frame by a JPEG cut to 60 % of its bytes (libjpeg still decodes it)."""
    png = recording / "rgb" / f"{index:06d}.png"
    ok, data = cv2.imencode(".jpg", cv2.imread(str(png)))
    assert ok and cv2.imread(str(png)) is not None
    png.unlink()
    (recording / "rgb" / f"{index:06d}.jpg").write_bytes(data.tobytes()[: int(data.size * 0.6)])



def _corrupt_jpeg_scan(recording: Path, index: int, fill: str) -> None:
    """Replace a PNG colour frame by a JPEG whose entropy-coded data is damaged, every marker intact.

    ``fill``: "zeros" overwrites the middle third of the scan with zero bytes, "noise" 40 bytes with random ones.
    Either decodes in OpenCV to an image of the right size, with a libjpeg warning only (here: extraneous
    bytes before the end marker; a damaged scan can as well end early, "premature end of data segment").
    """
    png = recording / "rgb" / f"{index:06d}.png"
    ok, encoded = cv2.imencode(".jpg", cv2.imread(str(png)))
    data = bytearray(encoded.tobytes())
    sos = data.index(b"\xff\xda")
    start, end = sos + 2 + int.from_bytes(data[sos + 2:sos + 4], "big"), len(data) - 2
    third = (end - start) // 3
    if fill == "zeros":
        data[start + third:start + 2 * third] = bytes(third)
    else:
        data[start + third:start + third + 40] = np.random.default_rng(0).integers(0, 255, 40, np.uint8).tobytes()
    assert ok and data.endswith(b"\xff\xd9") and data.count(b"\xff\xda") == 1
    assert cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_UNCHANGED).shape == (48, 64, 3)
    png.unlink()
    (recording / "rgb" / f"{index:06d}.jpg").write_bytes(bytes(data))

@pytest.mark.parametrize(("edit", "field", "words"), [
    (lambda r: (r / "depth" / "000002.png").unlink(), "depth/", "frame-count mismatch"),
    (lambda r: shutil.rmtree(r / "depth"), "depth/", "no depth frames"),
    (lambda r: cv2.imwrite(str(r / "depth" / "000001.png"), np.zeros((48, 64), np.uint8)), "depth/000001.png",
     "uint16"),
    (lambda r: cv2.imwrite(str(r / "depth" / "000001.png"), np.zeros((40, 64), np.uint16)), "depth/000001.png",
     "shape"),
    (lambda r: _edit_json(r / "meta.json", **{"intrinsics.fx": -5}), "meta.json:intrinsics.fx", "positive"),
    (lambda r: _edit_json(r / "meta.json", intrinsics=None), "meta.json:intrinsics", "missing"),
    (lambda r: _edit_json(r / "meta.json", deformation="XX"), "meta.json:deformation", "unknown deformation"),
    (lambda r: _edit_json(r / "annotations.json", keypoints=[[1, 1]] * 9), "annotations.json:keypoints",
     "expected 10 keypoints"),
    (lambda r: _edit_json(r / "annotations.json", keypoints=[[1, 1]] * 9 + [[500, 10]]),
     "annotations.json:keypoints", "outside"),
    (lambda r: (r / "rgb" / "000003.png").write_bytes((r / "rgb" / "000003.png").read_bytes()[:100]),
     "rgb/000003.png", "unreadable or truncated"),
    (lambda r: (r / "meta.json").write_text("{not json"), "meta.json", "not valid JSON"),
    # Issue 21.2: a truncated JPEG decoded with grey rows and exit 0.
    (lambda r: _truncated_jpeg(r, 1), "rgb/000001.jpg", "truncated JPEG"),
    # A damaged scan with its markers intact decoded with wrong pixels and exit 0.
    (lambda r: _corrupt_jpeg_scan(r, 2, "zeros"), "rgb/000002.jpg", "corrupt JPEG data"),
    (lambda r: _corrupt_jpeg_scan(r, 0, "noise"), "rgb/000000.jpg", "corrupt JPEG data"),
    (lambda r: (r / "depth" / "000002.png").write_bytes((r / "depth" / "000002.png").read_bytes()[:-20]),
     "depth/000002.png", "unreadable or truncated"),
    # Issue 21.5 and 21.6: meaning checked, by name.
    (lambda r: _edit_json(r / "meta.json", format_version="one"), "meta.json:format_version", "expected 1"),
    (lambda r: _edit_json(r / "meta.json", deformaton="TF"), "meta.json", "unknown key(s) ['deformaton']"),
    (lambda r: _edit_json(r / "meta.json", **{"intrinsics.ppx": 3.0}), "meta.json:intrinsics", "['ppx']"),
    (lambda r: _edit_json(r / "meta.json", depth_scale=1000), "meta.json:depth_scale", "not units per metre"),
    (lambda r: (r / "meta.json").write_text((r / "meta.json").read_text().replace('"fps"', '"fps": 5, "fps"')),
     "meta.json", "key 'fps' appears twice"),
    (lambda r: _edit_json(r / "annotations.json", box=[10, 10, 70, 40]), "annotations.json:box",
     "leaves the 64x48 image"),
    (lambda r: _edit_json(r / "annotations.json", box=[0, 0, float("inf"), 40]), "annotations.json:box", "finite"),
    (lambda r: _edit_json(r / "annotations.json", keypoint=[]), "annotations.json", "unknown key(s)"),
    (lambda r: _edit_json(r / "meta.json", camera_to_base=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     "meta.json:camera_to_base", "not a proper rotation"),
])
def test_bad_input_names_file_field_and_problem(recording: Path, edit, field: str, words: str) -> None:
    edit(recording)
    with pytest.raises(RecordingError) as info:
        source = FolderRecording(recording)
        list(source.frames())
    assert info.value.field == field
    assert words in info.value.problem
    assert str(recording) in str(info.value)


def test_mp4_colour_is_read_and_truncation_detected(recording: Path) -> None:
    frames = read_folder_recording(recording).rgb
    writer = cv2.VideoWriter(str(recording / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 48))
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    shutil.rmtree(recording / "rgb")
    assert read_folder_recording(recording).rgb.shape == (4, 48, 64, 3)
    data = (recording / "rgb.mp4").read_bytes()
    (recording / "rgb.mp4").write_bytes(data[: len(data) // 3])
    with pytest.raises(RecordingError) as info:
        FolderRecording(recording)
    assert info.value.field == "rgb.mp4"


def test_whole_jpeg_frame_decodes_as_opencv_reads_it(recording: Path) -> None:
    png = recording / "rgb" / "000001.png"
    ok, data = cv2.imencode(".jpg", cv2.imread(str(png)))
    png.unlink()
    jpeg = recording / "rgb" / "000001.jpg"
    jpeg.write_bytes(data.tobytes() + b"\x00\x00")  # zero padding after the end marker is allowed
    frames = [rgb for rgb, _ in FolderRecording(recording).frames()]
    np.testing.assert_array_equal(frames[1], cv2.cvtColor(cv2.imread(str(jpeg)), cv2.COLOR_BGR2RGB))
