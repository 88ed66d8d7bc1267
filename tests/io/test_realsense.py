"""RealSense .db3 recordings: written with software_device + recorder, read back by playback."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from dexknot.core.camera import Intrinsics
from dexknot.io.realsense import read_realsense_recording, sidecar_paths, write_realsense_db3
from dexknot.io.recording import RecordingError

W, H, T, FPS = 640, 480, 10, 30
INTR = Intrinsics(fx=615.0, fy=615.5, cx=320.25, cy=239.75, width=W, height=H)
DEPTH_SCALE = 0.00025


def _pattern(n: int, height: int = H, width: int = W) -> tuple[np.ndarray, np.ndarray]:
    """Frames that differ per frame, per pixel and per channel; depth with a hole (0)."""
    v, u = np.mgrid[0:height, 0:width]
    rgb = np.stack([np.stack([(u + 7 * t) % 256, (2 * v + t) % 256, (u ^ v) % 256], -1) for t in range(n)])
    depth = np.stack([500 + u + 3 * v + 11 * t for t in range(n)])
    depth[:, height // 4: height // 3, width // 3: width // 2] = 0
    return rgb.astype(np.uint8), depth.astype(np.uint16)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray]:
    rgb, depth = _pattern(T)
    path = tmp_path_factory.mktemp("rs") / "take.db3"
    write_realsense_db3(path, rgb, depth, INTR, DEPTH_SCALE, FPS)
    return path, rgb, depth


def _copy(path: Path, tmp_path: Path) -> Path:
    out = tmp_path / path.name
    shutil.copy(path, out)
    return out


def _delete_messages(path: Path, topic_like: str, offset: int | None = None) -> None:
    """Remove recorded messages (all of the topic, or the one at ``offset`` in time order)."""
    with sqlite3.connect(path) as db:
        topics = [row[0] for row in db.execute("SELECT id FROM topics WHERE name LIKE ?", (topic_like,))]
        assert topics, topic_like
        marks = ",".join("?" * len(topics))
        if offset is None:
            db.execute(f"DELETE FROM messages WHERE topic_id IN ({marks})", topics)
        else:
            (mid,) = db.execute(f"SELECT id FROM messages WHERE topic_id IN ({marks}) ORDER BY timestamp "
                                "LIMIT 1 OFFSET ?", (*topics, offset)).fetchone()
            db.execute("DELETE FROM messages WHERE id = ?", (mid,))
    db.close()


def test_round_trip_is_exact(recording):
    path, rgb, depth = recording
    assert path.stat().st_size < 2_000_000
    assert not [p for p in path.parent.iterdir() if p != path]  # no temp file left beside it
    rgb_out, depth_out, streams = read_realsense_recording(path)
    assert rgb_out.dtype == np.uint8 and rgb_out.shape == (T, H, W, 3)
    assert depth_out.dtype == np.uint16 and depth_out.shape == (T, H, W)
    np.testing.assert_array_equal(rgb_out, rgb)
    np.testing.assert_array_equal(depth_out, depth)
    assert streams.intrinsics == INTR
    assert streams.depth_scale == DEPTH_SCALE
    assert streams.depth_scale_source == "depth_sensor"
    assert streams.fps == FPS
    assert streams.n_frames == T
    assert streams.timestamps_ms == pytest.approx([t * 1000 / FPS for t in range(T)], abs=1e-3)
    assert streams.registration == "already_registered"
    assert streams.color_format == "rgb8"


@pytest.mark.parametrize("color_format", ["bgr8", "rgba8", "bgra8"])
def test_colour_formats_come_back_as_rgb(tmp_path, color_format):
    intr = Intrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)
    rgb, depth = _pattern(3, 48, 64)
    path = tmp_path / "small.db3"
    write_realsense_db3(path, rgb, depth, intr, 0.001, 15, color_format=color_format)
    rgb_out, depth_out, streams = read_realsense_recording(path)
    assert streams.color_format == color_format
    np.testing.assert_array_equal(rgb_out, rgb)
    np.testing.assert_array_equal(depth_out, depth)


def test_depth_of_another_camera_is_aligned_to_colour(tmp_path):
    colour = Intrinsics(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120)
    half = Intrinsics(fx=60.0, fy=60.0, cx=39.5, cy=29.5, width=80, height=60)
    rgb = _pattern(2, 120, 160)[0]
    depth = np.full((2, 60, 80), 1000, np.uint16)
    depth[:, :, 40:] = 2000  # a step at the image centre: u = 80 in colour pixels
    path = tmp_path / "two_cameras.db3"
    write_realsense_db3(path, rgb, depth, colour, 0.001, 30, depth_intrinsics=half)
    rgb_out, depth_out, streams = read_realsense_recording(path)
    assert streams.registration == "rs.align"
    assert depth_out.shape == (2, 120, 160)
    np.testing.assert_array_equal(rgb_out, rgb)
    assert (depth_out[:, :, :78] == 1000).all() and (depth_out[:, :, 82:] == 2000).all()


def test_missing_file(tmp_path):
    with pytest.raises(RecordingError) as err:
        read_realsense_recording(tmp_path / "absent.db3")
    assert err.value.field == "file" and "absent.db3" in str(err.value)


@pytest.mark.parametrize("keep", [0.5, 0.99])
def test_truncated_file(recording, tmp_path, keep):
    path = _copy(recording[0], tmp_path)
    with open(path, "r+b") as handle:
        handle.truncate(int(path.stat().st_size * keep))
    with pytest.raises(RecordingError) as err:
        read_realsense_recording(path)
    assert err.value.field == "file"


def test_corrupt_frame_does_not_cut_the_recording_silently(recording, tmp_path):
    """A damaged image message ends librealsense's playback early without an error."""
    path = _copy(recording[0], tmp_path)
    with sqlite3.connect(path) as db:
        (mid, size), = db.execute("SELECT m.id, LENGTH(m.data) FROM messages m JOIN topics t ON t.id = m.topic_id "
                                  "WHERE t.name LIKE '%/Color_0/image/data/%' ORDER BY m.timestamp LIMIT 1 OFFSET 5")
        db.execute("UPDATE messages SET data = ? WHERE id = ?", (bytes(size), mid))
    db.close()
    with pytest.raises(RecordingError, match="delivered 5 of the 10 color frames"):
        read_realsense_recording(path)


def test_not_a_recording(tmp_path):
    path = tmp_path / "noise.db3"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(RecordingError, match="noise.db3"):
        read_realsense_recording(path)


def test_colour_only_file_has_no_depth(tmp_path):
    path = tmp_path / "colour_only.db3"
    write_realsense_db3(path, _pattern(2)[0], None, INTR, DEPTH_SCALE, FPS)
    with pytest.raises(RecordingError) as err:
        read_realsense_recording(path)
    assert err.value.field == "depth stream"


def test_zero_frames(recording, tmp_path):
    path = _copy(recording[0], tmp_path)
    _delete_messages(path, "%/image/%")
    with pytest.raises(RecordingError, match="no colour"):
        read_realsense_recording(path)


def test_missing_colour_frame_is_a_count_mismatch(recording, tmp_path):
    path = _copy(recording[0], tmp_path)
    _delete_messages(path, "%/Color_0/image/data/%", offset=5)
    with pytest.raises(RecordingError, match="mismatch"):
        read_realsense_recording(path)
    rgb, depth, streams = read_realsense_recording(path, max_unpaired_frames=1)
    kept = [t for t in range(T) if t != 5]
    np.testing.assert_array_equal(rgb, recording[1][kept])
    np.testing.assert_array_equal(depth, recording[2][kept])


def test_depth_scale_from_frame_metadata_without_the_option(recording, tmp_path):
    path = _copy(recording[0], tmp_path)
    _delete_messages(path, "%/option/Depth_Units/%")
    _, depth, streams = read_realsense_recording(path)
    assert streams.depth_scale_source == "frame_metadata"
    assert streams.depth_scale == DEPTH_SCALE
    np.testing.assert_array_equal(depth, recording[2])


def test_writer_refuses_bad_input(tmp_path):
    rgb, depth = _pattern(2)
    with pytest.raises(ValueError, match=r"\.db3"):
        write_realsense_db3(tmp_path / "x.bag", rgb, depth, INTR, DEPTH_SCALE, FPS)
    with pytest.raises(ValueError, match="depth is"):
        write_realsense_db3(tmp_path / "x.db3", rgb, depth[:, :-1], INTR, DEPTH_SCALE, FPS)
    with pytest.raises(ValueError, match="fps"):
        write_realsense_db3(tmp_path / "x.db3", rgb, depth, INTR, DEPTH_SCALE, 29.97)
    assert not list(tmp_path.iterdir())


def test_sidecar_paths(tmp_path):
    assert sidecar_paths(tmp_path / "bag3_TF.db3") == (tmp_path / "bag3_TF.meta.json",
                                                       tmp_path / "bag3_TF.annotations.json")
    assert sidecar_paths(Path("a/take.bag")) == (Path("a/take.meta.json"), Path("a/take.annotations.json"))
    with pytest.raises(RecordingError):
        sidecar_paths(tmp_path / "take.mp4")


def test_registered_depth_without_extrinsics_is_not_aligned(recording, tmp_path, caplog):
    """Issue 21.3: without depth-to-colour extrinsics rs.align zeroed about 3.5 % of the depth pixels."""
    path = _copy(recording[0], tmp_path)
    _delete_messages(path, "%tf%")
    rgb, depth, streams = read_realsense_recording(path)
    assert streams.registration == "already_registered"
    np.testing.assert_array_equal(depth, recording[2])
    np.testing.assert_array_equal(rgb, recording[1])
    assert "no depth-to-colour extrinsics" in caplog.text


def test_alignment_that_changes_much_depth_is_warned_about(tmp_path, caplog):
    rgb, depth = _pattern(2)
    other = Intrinsics(fx=INTR.fx * 1.05, fy=INTR.fy * 1.05, cx=INTR.cx, cy=INTR.cy, width=W, height=H)
    path = tmp_path / "recalibrated.db3"
    write_realsense_db3(path, rgb, depth, INTR, DEPTH_SCALE, FPS, depth_intrinsics=other)
    _, _, streams = read_realsense_recording(path)
    assert streams.registration == "rs.align"
    assert "rs.align changed" in caplog.text and "valid depth pixels" in caplog.text


@pytest.mark.parametrize(("content", "words"), [
    (b"", r"empty file \(0 bytes\)"),
    (b"hello", "no SQLite header"),
])
def test_empty_or_foreign_db3_is_named(tmp_path, content, words):
    """Issue 21.7: a 0-byte .db3 said "no such table: topics"."""
    path = tmp_path / "bad.db3"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=words):
        read_realsense_recording(path)


def test_sqlite_without_ros_tables_is_named(tmp_path):
    path = tmp_path / "other.db3"
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE notes (x)")
    db.close()
    with pytest.raises(RecordingError, match="not a ROS 2 recording"):
        read_realsense_recording(path)


def test_corrupt_db3_report_is_one_line(recording, tmp_path):
    """Issue 21.7: a corrupt .db3 printed a 20-line PRAGMA report."""
    path = _copy(recording[0], tmp_path)
    data = bytearray(path.read_bytes())
    page = 4096
    for start in range(2 * page, len(data) - page, 7 * page):
        data[start + 8: start + 40] = b"\xee" * 32  # damage b-tree page headers
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError) as err:
        read_realsense_recording(path)
    assert err.value.field == "file" and "\n" not in str(err.value)
    assert "corrupt" in err.value.problem
