"""RealSense recordings (``.db3`` ROS 2, ``.bag`` ROS 1) read and written with pyrealsense2.

Reading plays the file back with librealsense (``rs.config.enable_device_from_file``,
no repeat, not real-time), pairs colour and depth frames with the pipeline's syncer
and registers depth to the colour camera with ``rs.align(rs.stream.color)``.

Facts found with pyrealsense2 2.59.1 (the tests check them):

- Depth scale: the recorder stores the depth sensor's ``Depth Units`` option in the
  file (topic ``/device_0/sensor_0/option/Depth_Units/value``) and playback exposes
  it again as the sensor option, so ``depth_sensor.get_depth_scale()`` returns it.
  Without that option, playback no longer marks the sensor as a depth sensor, and
  the scale comes from the first depth frame (``depth_frame.get_units()``, read from
  the per-frame metadata topic, e.g. ``depth_units=0.000250``: printed with 6
  decimals only). The option is float32; we return the shortest decimal that rounds
  to that float32 (``0.0005`` rather than ``0.0005000000237``), and the same for the
  intrinsics.
- Playback does not report a damaged file: a ``.db3`` cut short by 1 % plays back
  with its last frame silently missing. ``.db3`` files are SQLite databases, so
  they are checked first (size against the page count in the header, ``PRAGMA
  quick_check``, 0.2 s for 280 MB) and the frames recorded per stream (rows of its
  ``.../image/data/...`` topic) are compared with the frames playback delivered.
- ``rs.align`` is not the identity when depth already shares the colour camera
  (same intrinsics, identity extrinsics): its footprint rasterisation leaves holes
  and one-pixel shifts on about 5 % of the pixels. Such recordings (for example the
  ones :func:`write_realsense_db3` writes by default), and those with identical
  intrinsics but no depth-to-colour extrinsics at all (librealsense: "Requested
  extrinsics are not available!"), are therefore returned as recorded, and
  ``RealSenseStreams.registration`` says which path was taken. When alignment runs
  on same-size streams and changes more than :data:`ALIGNMENT_WARN_SHARE` of the
  valid depth pixels, a warning says so.
- The recorder only writes ROS 2 ``.db3``; a ``.bag`` name is refused with "Output
  file must have .db3 extension". The ROS 1 reader is still in the wheel (a broken
  ``.bag`` fails with "Failed to create ros reader: Error reading version line"), so
  ``.bag`` files go through the same playback; no real ``.bag`` was at hand to test.
- ``pipeline.start`` starts the sensors one after the other and a running playback
  drops the frames of sensors not started yet: the first 1 to 4 of 10 frame sets
  were lost, real-time or not. The playback is therefore set to non-real-time and
  paused before the start, and resumed from a second thread (see
  :func:`_resume_in_background`).
- Playback end: after the last frame the playback status turns ``stopped`` and
  ``try_wait_for_frames`` times out; a timeout while the status is still ``playing``
  means the file stalls (truncated or corrupt) and is an error.

Sidecars: a recording ``X.db3`` (or ``X.bag``) has ``X.meta.json`` (``bag_id``,
``deformation``, ``camera_to_base``, optional ``source``; intrinsics, fps and depth
scale come from the streams) and ``X.annotations.json`` (the annotation format of
folder recordings) beside it; see :func:`sidecar_paths`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sqlite3
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyrealsense2 as rs

from dexknot.core.camera import Intrinsics
from dexknot.io.recording import (Annotations, RecordingError, RecordingMeta, check_depth_frame, check_rgb_frame,
    load_json, parse_annotations, parse_meta)

log = logging.getLogger(__name__)

RECORDING_SUFFIXES = (".db3", ".bag")
"""File suffixes of RealSense recordings (ROS 2 and ROS 1)."""

COLOR_FORMATS = ("rgb8", "bgr8", "rgba8", "bgra8")
"""Colour pixel formats the reader converts to RGB (and the writer can record)."""

# Channel order that turns each supported colour format into RGB.
_TO_RGB = {
    rs.format.rgb8: (3, [0, 1, 2]),
    rs.format.bgr8: (3, [2, 1, 0]),
    rs.format.rgba8: (4, [0, 1, 2]),
    rs.format.bgra8: (4, [2, 1, 0]),
}
ALIGNMENT_WARN_SHARE = 0.01
"""Share of valid depth pixels that ``rs.align`` may change before a warning (same-size streams)."""
_SQLITE_MAGIC = b"SQLite format 3\x00"
_META_SUFFIX = ".meta.json"
_ANNOTATIONS_SUFFIX = ".annotations.json"


@dataclass(frozen=True)
class RealSenseStreams:
    """What a recording says about its streams (everything but the pixels).

    Attributes:
        intrinsics: colour camera intrinsics (pixels); the returned depth is registered to it.
        depth_scale: metres per depth unit.
        fps: colour stream frame rate (frames/s) from its stream profile.
        n_frames: number of colour/depth frame pairs returned.
        timestamps_ms: (n_frames,) colour frame timestamps (ms, device clock of the recording).
        color_format: the recorded colour pixel format, e.g. ``"rgb8"``.
        distortion: colour distortion model name and its 5 coefficients; the pipeline
            assumes pinhole, so non-zero coefficients are logged as a warning.
        depth_scale_source: ``"depth_sensor"`` (Depth Units option) or ``"frame_metadata"``.
        registration: ``"rs.align"`` or ``"already_registered"`` (depth recorded in the colour camera).
    """

    intrinsics: Intrinsics
    depth_scale: float
    fps: float
    n_frames: int
    timestamps_ms: tuple[float, ...]
    color_format: str
    distortion: tuple[str, tuple[float, ...]]
    depth_scale_source: str
    registration: str


def sidecar_paths(path: str | Path) -> tuple[Path, Path]:
    """``(X.meta.json, X.annotations.json)`` beside a recording ``X.db3`` or ``X.bag``."""
    path = Path(path)
    if path.suffix.lower() not in RECORDING_SUFFIXES:
        raise RecordingError(path, "file name", f"expected a RealSense recording ending in {RECORDING_SUFFIXES}")
    stem = path.with_suffix("")
    return stem.with_name(stem.name + _META_SUFFIX), stem.with_name(stem.name + _ANNOTATIONS_SUFFIX)


class RealSenseRecording:
    """A RealSense file with its sidecars, validated, as a source for ingest.

    Opening plays the whole file back once (frames are held in memory, about 1.5 MB
    per 640x480 frame pair) and validates ``X.meta.json`` (intrinsics, fps and depth
    scale come from the streams and override the sidecar) and ``X.annotations.json``.
    The video id is the file name without its suffix. With ``require_annotations=False``
    a file without ``X.annotations.json`` opens with ``annotations`` None.
    """

    def __init__(self, path: str | Path, max_rotation_error: float = 1e-3, require_annotations: bool = True):
        self.path = Path(path)
        meta_file, annotations_file = sidecar_paths(self.path)
        if not self.path.is_file():
            raise RecordingError(self.path, "(file)", "RealSense recording not found")
        self.video_id = self.path.stem
        sidecar_meta = load_json(meta_file, self.path)
        self._rgb, self._depth, self.streams = read_realsense_recording(self.path)
        self.n_frames = self.streams.n_frames
        stream_values = {"intrinsics": self.streams.intrinsics, "fps": self.streams.fps,
                         "depth_scale": self.streams.depth_scale}
        if isinstance(sidecar_meta, dict):
            sidecar_meta = {"source": "realsense", **sidecar_meta}
        self.meta: RecordingMeta = parse_meta(sidecar_meta, self.path, max_rotation_error, stream_values,
                                              file=meta_file.name)
        self.annotations_path = annotations_file
        self.annotations: Annotations | None = None
        if require_annotations or annotations_file.exists():
            self.annotations = parse_annotations(load_json(annotations_file, self.path), self.path,
                                                 self.meta.intrinsics, self.n_frames, field=annotations_file.name)

    def frames(self):
        """Yield ``(rgb (H, W, 3) uint8, depth (H, W) uint16)`` per frame, validated."""
        intr = self.meta.intrinsics
        for index, (rgb, depth) in enumerate(zip(self._rgb, self._depth)):
            yield (check_rgb_frame(rgb, self.path, f"color frame {index}", intr),
                   check_depth_frame(depth, self.path, f"depth frame {index}", intr))

    def ground_truth(self) -> None:
        """A real recording has no ground truth."""
        return None


def _float32_decimal(value: float) -> float:
    """The shortest decimal that rounds to the same float32 (librealsense stores float32)."""
    return float(np.format_float_positional(np.float32(value), unique=True, trim="-"))


def _intrinsics_key(intr: rs.intrinsics) -> tuple:
    return (intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy, intr.model, tuple(intr.coeffs))


def _is_registered(path: Path, depth: rs.video_stream_profile, color: rs.video_stream_profile) -> bool:
    """True when depth is recorded in the colour camera: same intrinsics, identity or no extrinsics.

    A recording without depth-to-colour extrinsics but with identical intrinsics
    is one whose depth was registered before recording (``rs.align`` would only
    punch holes into it: about 3.5 % of the pixels zeroed, 2.4 % shifted).
    """
    if _intrinsics_key(depth.get_intrinsics()) != _intrinsics_key(color.get_intrinsics()):
        return False
    try:
        ext = depth.get_extrinsics_to(color)
    except RuntimeError:
        log.warning("%s: no depth-to-colour extrinsics recorded; depth and colour intrinsics are identical, so "
                    "depth is taken as already registered to colour (not aligned)", path)
        return True
    return list(ext.rotation) == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] and not any(ext.translation)


def _to_rgb(frame: rs.video_frame, fmt: rs.format) -> np.ndarray:
    channels, order = _TO_RGB[fmt]
    data = np.asanyarray(frame.get_data())
    return np.ascontiguousarray(data.reshape(frame.get_height(), frame.get_width(), channels)[:, :, order])


def _start_playback(path: Path) -> tuple[rs.pipeline, rs.pipeline_profile]:
    if not path.is_file():
        raise RecordingError(path, "file", "does not exist or is not a file")
    if path.suffix.lower() not in RECORDING_SUFFIXES:
        raise RecordingError(path, "file", f"expected a RealSense recording ending in {RECORDING_SUFFIXES}")
    config = rs.config()
    config.enable_device_from_file(str(path), repeat_playback=False)
    pipeline = rs.pipeline()
    try:
        # Resolving gives the playback device before any sensor runs: non-real-time
        # (wait for the consumer instead of dropping frames) and paused, as
        # pipeline.start starts the sensors one by one and a running playback would
        # drop the first frames of the sensors started last.
        playback = config.resolve(rs.pipeline_wrapper(pipeline)).get_device().as_playback()
        playback.set_real_time(False)
        playback.pause()
        profile = pipeline.start(config)
    except RuntimeError as exc:
        raise RecordingError(path, "file", f"librealsense cannot play it back (unreadable or truncated): {exc}") from exc
    return pipeline, profile


def _resume_in_background(playback: rs.playback) -> threading.Thread:
    """Resume a paused playback from another thread.

    ``resume()`` waits for the playback thread to go idle; non-real-time playback
    blocks that thread until the consumer takes frames, so resuming from the
    consuming thread stalls for librealsense's 10 s flush timeout (seen in about one
    start in ten).
    """
    thread = threading.Thread(target=playback.resume, name="realsense-resume", daemon=True)
    thread.start()
    return thread


def _db3_frame_counts(path: Path) -> dict[str, int]:
    """Frames recorded per image topic of a ``.db3``, after checking the SQLite file is whole.

    Returns ``{topic name: message count}`` for the ``.../image/data/...`` topics.
    """
    size = path.stat().st_size
    if size == 0:
        raise RecordingError(path, "file", "empty file (0 bytes): the recording was not written")
    with open(path, "rb") as handle:
        header = handle.read(len(_SQLITE_MAGIC))
    if header != _SQLITE_MAGIC:
        raise RecordingError(path, "file", f"not a ROS 2 .db3 recording: no SQLite header ({size} bytes)")
    try:
        # immutable: no journal or lock files are created beside a read-only recording.
        uri = f"{path.resolve().as_uri()}?mode=ro&immutable=1"
        with contextlib.closing(sqlite3.connect(uri, uri=True)) as db:
            pages = db.execute("PRAGMA page_count").fetchone()[0] * db.execute("PRAGMA page_size").fetchone()[0]
            if pages > size:
                raise RecordingError(path, "file", f"truncated: {size} bytes, its SQLite header declares {pages}")
            check = [row[0] for row in db.execute("PRAGMA quick_check").fetchall()]
            if check != ["ok"]:
                # The report can run to many lines: the first problem and the count say enough.
                raise RecordingError(path, "file", f"corrupt SQLite database: {check[0].strip()} "
                                     f"({len(check)} problem(s) reported by PRAGMA quick_check)")
            tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if not {"topics", "messages"} <= tables:
                raise RecordingError(path, "file", f"an SQLite file but not a ROS 2 recording (no topics and "
                                     f"messages tables; tables: {sorted(tables)})")
            rows = db.execute("SELECT t.name, COUNT(m.id) FROM topics t LEFT JOIN messages m ON m.topic_id = t.id "
                              "WHERE t.name LIKE '%/image/data/%' GROUP BY t.name").fetchall()
    except sqlite3.DatabaseError as exc:
        problem = "truncated or corrupt" if "malformed" in str(exc) else "unreadable"
        raise RecordingError(path, "file", f"{problem} ROS 2 SQLite recording (sqlite: {exc})") from exc
    return dict(rows)


def _recorded_frames(counts: dict[str, int], stream: rs.video_stream_profile) -> int | None:
    """Frames recorded for ``stream`` (its topic ``.../<Name>_<index>/image/data/...``), None if unknown."""
    marker = f"/{stream.stream_name()}_{stream.stream_index()}/image/data/"
    found = [n for topic, n in counts.items() if marker in topic]
    return found[0] if len(found) == 1 else None


def _stream(path: Path, profile: rs.pipeline_profile, kind: rs.stream, name: str) -> rs.video_stream_profile:
    for stream in profile.get_streams():
        if stream.stream_type() == kind:
            return stream.as_video_stream_profile()
    found = sorted(str(s.stream_type()) for s in profile.get_streams())
    raise RecordingError(path, f"{name} stream", f"the recording has no {name} stream (streams: {found})")


def read_realsense_recording(
    path: str | Path, *, frame_timeout_ms: int = 1000, poll_ms: int = 100, max_unpaired_frames: int = 0,
) -> tuple[np.ndarray, np.ndarray, RealSenseStreams]:
    """Read every frame of a RealSense recording, depth registered to colour.

    Args:
        path: ``.db3`` (ROS 2) or ``.bag`` (ROS 1) recording.
        frame_timeout_ms: longest wait for the next frame set (ms) while the file still
            plays; a wait this long is an error (stalled: truncated or corrupt file).
        poll_ms: frames are awaited in slices this long (ms); once playback has reached
            the end of the file, the first slice without a frame ends the reading.
        max_unpaired_frames: colour or depth frames without a partner that are dropped
            (logged) before the recording is refused as a frame-count mismatch.

    Returns:
        ``rgb`` (T, H, W, 3) uint8 RGB, ``depth`` (T, H, W) uint16 in depth units
        (0 = no return) in the colour camera's pixels, and the :class:`RealSenseStreams`.
        All frames are held in memory: about 1.5 MB per 640x480 frame pair.

    Raises:
        RecordingError: file missing, unreadable, truncated or stalling; no colour or no
            depth stream; unsupported pixel format; zero frames; colour/depth count mismatch.
    """
    path = Path(path)
    counts = _db3_frame_counts(path) if path.suffix.lower() == ".db3" and path.is_file() else {}
    pipeline, profile = _start_playback(path)
    try:
        color_profile = _stream(path, profile, rs.stream.color, "color")
        depth_profile = _stream(path, profile, rs.stream.depth, "depth")
        color_format = color_profile.format()
        if color_format not in _TO_RGB:
            raise RecordingError(path, "color stream", f"format {color_format} is not one of {COLOR_FORMATS}")
        if depth_profile.format() != rs.format.z16:
            raise RecordingError(path, "depth stream", f"format {depth_profile.format()} is not z16")
        registered = _is_registered(path, depth_profile, color_profile)
        align = None if registered else rs.align(rs.stream.color)
        playback = profile.get_device().as_playback()
        depth_scale, scale_source = _sensor_depth_scale(profile)
        resumer = _resume_in_background(playback)

        rgb: list[np.ndarray] = []
        depth: list[np.ndarray] = []
        stamps: list[float] = []
        seen: tuple[set[int], set[int]] = (set(), set())  # colour, depth frame numbers
        stalled_ms = 0
        alignment_changes = [0, 0]  # valid depth pixels changed by rs.align, valid depth pixels (same-size streams)
        while True:
            # Checked before the wait: a slice that began after the end of the file and
            # brought nothing means every frame has been delivered.
            at_end = playback.current_status() == rs.playback_status.stopped
            ok, frames = pipeline.try_wait_for_frames(poll_ms)
            if not ok:
                if at_end:
                    break
                stalled_ms += poll_ms
                if stalled_ms >= frame_timeout_ms:
                    raise RecordingError(path, "frames", f"no frame for {stalled_ms} ms while the file still "
                                         f"plays, after {len(rgb)} frames (truncated or corrupt file)")
                continue
            stalled_ms = 0
            color_frame, depth_frame = frames.get_color_frame(), frames.get_depth_frame()
            numbers = (color_frame.get_frame_number() if color_frame else None,
                       depth_frame.get_frame_number() if depth_frame else None)
            if any(n is not None and seen[i] and n < max(seen[i]) for i, n in enumerate(numbers)):
                # Playback started over (repeat): everything after this is a copy.
                log.warning("%s: frame numbers %s after %s: playback repeats, stopping",
                            path, numbers, [max(s) for s in seen])
                break
            # The pipeline completes a frame set with the last frame of a stream that
            # has none: a number seen before is that stream's missing frame.
            fresh = [n is not None and n not in seen[i] for i, n in enumerate(numbers)]
            for i, n in enumerate(numbers):
                if n is not None:
                    seen[i].add(n)
            if not all(fresh):
                continue
            if depth_scale is None:
                depth_scale, scale_source = depth_frame.as_depth_frame().get_units(), "frame_metadata"
            if align is not None:
                raw = np.asanyarray(depth_frame.get_data())
                aligned = align.process(frames)
                color_frame, depth_frame = aligned.get_color_frame(), aligned.get_depth_frame()
                if raw.shape == (depth_frame.get_height(), depth_frame.get_width()):
                    valid = raw != 0
                    alignment_changes[0] += int((np.asanyarray(depth_frame.get_data()) != raw)[valid].sum())
                    alignment_changes[1] += int(valid.sum())
            rgb.append(_to_rgb(color_frame, color_format))
            # Copy: librealsense reuses frame memory once the frame is released.
            depth.append(np.array(depth_frame.get_data(), dtype=np.uint16, copy=True))
            stamps.append(color_frame.get_timestamp())
        resumer.join()
    finally:
        pipeline.stop()

    unpaired = {"color": len(seen[0]) - len(rgb), "depth": len(seen[1]) - len(rgb)}
    if not rgb:
        raise RecordingError(path, "frames", f"no colour+depth frame pair in the recording (unpaired: {unpaired})")
    if sum(unpaired.values()) > max_unpaired_frames:
        raise RecordingError(path, "frames", f"colour/depth frame-count mismatch: {len(rgb)} pairs, "
                             f"{unpaired['color']} colour and {unpaired['depth']} depth frames without a partner "
                             f"(at most {max_unpaired_frames} allowed)")
    if any(unpaired.values()):
        log.warning("%s: dropped unpaired frames %s", path, unpaired)
    for name, stream in (("color", color_profile), ("depth", depth_profile)):
        recorded, delivered = _recorded_frames(counts, stream), len(rgb) + unpaired[name]
        if recorded is not None and delivered != recorded:
            raise RecordingError(path, "frames", f"playback delivered {delivered} of the {recorded} {name} frames "
                                 "in the file (truncated or corrupt file)")
    changed, valid = alignment_changes
    if valid and changed > ALIGNMENT_WARN_SHARE * valid:
        log.warning("%s: rs.align changed %.1f %% of the valid depth pixels (same-size depth and colour streams "
                    "with different intrinsics or extrinsics); check that the recording's calibration is right",
                    path, 100.0 * changed / valid)
    if not depth_scale or depth_scale <= 0:
        raise RecordingError(path, "depth scale", f"depth units {depth_scale} from {scale_source}: expected > 0")

    intr = color_profile.get_intrinsics()
    coeffs = tuple(float(c) for c in intr.coeffs)
    if any(coeffs):
        log.warning("%s: colour distortion %s %s is ignored (pinhole assumed)", path, intr.model, coeffs)
    streams = RealSenseStreams(
        intrinsics=Intrinsics(fx=_float32_decimal(intr.fx), fy=_float32_decimal(intr.fy),
                              cx=_float32_decimal(intr.ppx), cy=_float32_decimal(intr.ppy),
                              width=int(intr.width), height=int(intr.height)),
        depth_scale=_float32_decimal(depth_scale),
        fps=float(color_profile.fps()),
        n_frames=len(rgb),
        timestamps_ms=tuple(stamps),
        color_format=str(color_format).removeprefix("format."),
        distortion=(str(intr.model).removeprefix("distortion."), coeffs),
        depth_scale_source=scale_source,
        registration="already_registered" if registered else "rs.align",
    )
    return np.stack(rgb), np.stack(depth), streams


def _sensor_depth_scale(profile: rs.pipeline_profile) -> tuple[float | None, str]:
    """Depth Units of the played-back depth sensor, or ``(None, "")`` when it has none."""
    for sensor in profile.get_device().query_sensors():
        if sensor.is_depth_sensor() and sensor.supports(rs.option.depth_units):
            return float(sensor.as_depth_sensor().get_depth_scale()), "depth_sensor"
    return None, ""


def _video_stream(kind: rs.stream, uid: int, intr: Intrinsics, fps: int, fmt: rs.format, bpp: int) -> rs.video_stream:
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = kind, 0, uid
    stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = intr.width, intr.height, fps, bpp, fmt
    rs_intr = rs.intrinsics()
    rs_intr.width, rs_intr.height = intr.width, intr.height
    rs_intr.fx, rs_intr.fy, rs_intr.ppx, rs_intr.ppy = intr.fx, intr.fy, intr.cx, intr.cy
    rs_intr.model, rs_intr.coeffs = rs.distortion.none, [0.0] * 5
    stream.intrinsics = rs_intr
    return stream


def _check_writer_input(path: Path, rgb: np.ndarray, depth: np.ndarray | None, intrinsics: Intrinsics,
                        depth_intrinsics: Intrinsics, depth_scale: float, fps: float, color_format: str) -> None:
    if path.suffix != ".db3":
        raise ValueError(f"{path}: librealsense records only ROS 2 .db3 files (it refuses other names)")
    if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[1:] != (intrinsics.height, intrinsics.width, 3):
        raise ValueError(f"{path}: rgb is {rgb.dtype} {rgb.shape}, expected uint8 "
                         f"(T, {intrinsics.height}, {intrinsics.width}, 3)")
    expected = (rgb.shape[0], depth_intrinsics.height, depth_intrinsics.width)
    if depth is not None and (depth.dtype != np.uint16 or depth.shape != expected):
        raise ValueError(f"{path}: depth is {depth.dtype} {depth.shape}, expected uint16 {expected}")
    if rgb.shape[0] == 0:
        raise ValueError(f"{path}: no frames to write")
    if not depth_scale > 0:
        raise ValueError(f"{path}: depth_scale {depth_scale}, expected > 0 (metres per depth unit)")
    if not (fps > 0 and float(fps).is_integer()):
        raise ValueError(f"{path}: fps {fps}, expected a positive whole number (librealsense stream profiles)")
    if color_format not in COLOR_FORMATS:
        raise ValueError(f"{path}: color_format {color_format!r}, expected one of {COLOR_FORMATS}")


def write_realsense_db3(
    path: str | Path, rgb: np.ndarray, depth: np.ndarray | None, intrinsics: Intrinsics, depth_scale: float,
    fps: float, *, depth_intrinsics: Intrinsics | None = None, color_format: str = "rgb8",
) -> None:
    """Write colour + depth frames as a RealSense ROS 2 recording (software_device + recorder).

    Frame ``t`` gets frame number ``t`` and timestamp ``t * 1000 / fps`` ms on both
    streams; depth-to-colour extrinsics are the identity. The file is written beside
    ``path`` under a temporary name and renamed when complete.

    Args:
        path: output ``.db3`` file.
        rgb: (T, H, W, 3) uint8 RGB, H, W = intrinsics height, width.
        depth: (T, Hd, Wd) uint16 depth units, Hd, Wd from ``depth_intrinsics``; ``None``
            writes a colour-only recording (which the reader refuses: no depth stream).
        intrinsics: colour camera intrinsics (pixels), recorded without distortion.
        depth_scale: metres per depth unit (recorded as the depth sensor's Depth Units).
        fps: frame rate (frames/s) of both streams; a whole number.
        depth_intrinsics: depth camera intrinsics; default ``intrinsics`` (depth already
            registered to colour, which the reader then returns unchanged).
        color_format: recorded colour pixel format, one of :data:`COLOR_FORMATS`.

    Raises:
        ValueError: arrays, intrinsics, scale, fps or format do not match the above.
    """
    path = Path(path)
    rgb = np.asarray(rgb)
    depth = None if depth is None else np.asarray(depth)
    depth_intrinsics = depth_intrinsics or intrinsics
    _check_writer_input(path, rgb, depth, intrinsics, depth_intrinsics, depth_scale, fps, color_format)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp.db3", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()  # the recorder creates the file itself
    try:
        _record(tmp, rgb, depth, intrinsics, depth_intrinsics, depth_scale, int(fps), color_format)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _color_pixels(rgb: np.ndarray, fmt: rs.format) -> np.ndarray:
    """(H, W, 3) RGB as the pixels of colour format ``fmt`` (alpha 255)."""
    channels, order = _TO_RGB[fmt]
    pixels = np.full((*rgb.shape[:2], channels), np.iinfo(np.uint8).max, np.uint8)
    pixels[:, :, order] = rgb
    return pixels


def _record(path: Path, rgb: np.ndarray, depth: np.ndarray | None, intrinsics: Intrinsics,
            depth_intrinsics: Intrinsics, depth_scale: float, fps: int, color_format: str) -> None:
    device = rs.software_device()
    fmt = getattr(rs.format, color_format)
    color_sensor = device.add_sensor("Color")
    color_profile = color_sensor.add_video_stream(
        _video_stream(rs.stream.color, 1, intrinsics, fps, fmt, _TO_RGB[fmt][0]))
    streams = [(color_sensor, color_profile, lambda t: _color_pixels(rgb[t], fmt))]
    if depth is not None:
        depth_sensor = device.add_sensor("Depth")
        depth_profile = depth_sensor.add_video_stream(
            _video_stream(rs.stream.depth, 0, depth_intrinsics, fps, rs.format.z16, depth.itemsize))
        depth_sensor.add_read_only_option(rs.option.depth_units, float(depth_scale))
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0]
        depth_profile.register_extrinsics_to(color_profile, identity)
        streams.insert(0, (depth_sensor, depth_profile, lambda t: np.ascontiguousarray(depth[t])))
    device.create_matcher(rs.matchers.dlr_c)
    recorder = rs.recorder(str(path), device)
    for sensor, stream_profile, _ in streams:
        sensor.open(stream_profile)
        sensor.start(lambda frame: None)  # the recorder taps the sensors; nobody consumes live
    for t in range(rgb.shape[0]):
        for sensor, stream_profile, pixels_of in streams:
            pixels = pixels_of(t)
            frame = rs.software_video_frame()
            frame.pixels = pixels  # copied by pyrealsense2
            frame.bpp = pixels.itemsize * (pixels.shape[2] if pixels.ndim == 3 else 1)
            frame.stride = frame.bpp * pixels.shape[1]
            frame.timestamp = t * 1000.0 / fps
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = t
            frame.profile = stream_profile.as_video_stream_profile()
            sensor.on_video_frame(frame)
    for sensor, _, _ in streams:
        sensor.stop()
        sensor.close()
    # The recorder finishes the file when it is destroyed.
    del recorder
