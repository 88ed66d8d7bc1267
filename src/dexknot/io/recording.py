"""The folder recording format: one RGB-D video of one bag being deformed by hand.

A recording is a folder::

    meta.json          bag id, deformation label, fps, intrinsics, depth scale, camera_to_base
    rgb/000000.png     colour frames (8-bit RGB PNG or JPEG), or a single rgb.mp4
    depth/000000.png   depth frames, uint16 PNG in depth units (0 = no return)
    annotations.json   first-frame keypoints: 10 (u, v) pixels in the documented order
    gt/ground_truth.npz   optional, synthetic ground truth; read only by metric code

Every reader here validates as it goes and raises :class:`RecordingError`
naming the recording, the file or field, and what was expected. Frames are
streamed (:meth:`FolderRecording.frames`) so long videos need not fit in memory.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import sys
import tempfile
import threading
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dexknot.core.camera import Intrinsics
from dexknot.core.errors import DexKnotError
from dexknot.core.keypoints import N_KEYPOINTS
from dexknot.core.labels import DEFORMATION_LABELS
from dexknot.io.atomic import atomic_directory

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
DEFORMATIONS = DEFORMATION_LABELS
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
JPEG_SUFFIXES = (".jpg", ".jpeg")
_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
# libjpeg's warnings (jerror.h JWRN_*) that the image data itself is damaged: it decodes on, with wrong pixels.
_LIBJPEG_CORRUPTION = re.compile(r"^(?:Corrupt JPEG data|Premature end of JPEG file|Invalid SOS parameters"
                                 r"|Inconsistent progression sequence).*$", re.MULTILINE)
_FD2_LOCK = threading.Lock()
GROUND_TRUTH_FILE = "gt/ground_truth.npz"
_FRAME_NAME = re.compile(r"^(\d+)$")
META_KEYS = ("format_version", "bag_id", "deformation", "fps", "intrinsics", "depth_scale", "camera_to_base",
             "source")
INTRINSICS_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
ANNOTATION_KEYS = ("frame", "keypoints", "box", "proposal")
"""``proposal`` is the annotation tool's effort record (see :mod:`dexknot.annotate`), carried along."""
DEPTH_SCALE_RANGE = (1e-6, 1e-2)
"""Plausible metres per depth unit: librealsense's Depth Units option range (D435: 0.001 = millimetres)."""


class RecordingError(DexKnotError, ValueError):
    """A recording that does not match the format.

    Args:
        path: the recording (folder or file).
        field: the file or field at fault, e.g. ``meta.json:intrinsics.fx``.
        problem: what is wrong and what was expected.
    """

    def __init__(self, path: str | Path, field: str, problem: str):
        self.path = str(path)
        self.field = field
        self.problem = problem
        super().__init__(f"{path}: {field}: {problem}")


@dataclass(frozen=True)
class RecordingMeta:
    """Everything about a recording except its frames.

    ``camera_to_base`` is (4, 4) float64: OpenCV camera frame (x right, y down,
    z forward) to the robot base frame, metres. ``depth_scale`` is metres per
    depth unit (0.001 for millimetres, as the D435 writes).
    """

    bag_id: str
    deformation: str
    fps: float
    intrinsics: Intrinsics
    depth_scale: float
    camera_to_base: np.ndarray
    source: str = "unknown"

    def to_json(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "bag_id": self.bag_id,
            "deformation": self.deformation,
            "fps": float(self.fps),
            "intrinsics": asdict(self.intrinsics),
            "depth_scale": float(self.depth_scale),
            "camera_to_base": np.asarray(self.camera_to_base, dtype=float).tolist(),
            "source": self.source,
        }


@dataclass(frozen=True)
class Annotations:
    """First-frame annotation: ``keypoints_xy`` (10, 2) float64 pixels (u right, v down)."""

    keypoints_xy: np.ndarray
    frame: int = 0
    box: tuple[float, float, float, float] | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"frame": int(self.frame),
                               "keypoints": np.asarray(self.keypoints_xy, dtype=float).tolist()}
        if self.box is not None:
            out["box"] = [float(v) for v in self.box]
        return out


@dataclass(frozen=True)
class Recording:
    """A recording held in memory: ``rgb`` (T, H, W, 3) uint8, ``depth`` (T, H, W) uint16."""

    meta: RecordingMeta
    rgb: np.ndarray
    depth: np.ndarray
    annotations: Annotations
    ground_truth: dict[str, np.ndarray] | None = None


# ---------------------------------------------------------------- validation


def _number(path: Path, field: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RecordingError(path, field, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise RecordingError(path, field, f"expected a positive number, got {value!r}")
    return float(value)


def check_known_keys(path: Path, data: Mapping, known: tuple[str, ...], where: str) -> None:
    """Refuse keys outside ``known`` (a misspelt key would otherwise be silently ignored)."""
    unknown = sorted(str(k) for k in data if k not in known)
    if unknown:
        raise RecordingError(path, where, f"unknown key(s) {unknown}; expected only {list(known)}")


def _require(path: Path, data: Mapping, key: str, where: str) -> Any:
    if key not in data:
        raise RecordingError(path, f"{where}{key}", "missing")
    return data[key]


def load_json(path: Path, recording: Path) -> Any:
    """Read a JSON file; missing or malformed files raise :class:`RecordingError`."""
    if not path.is_file():
        raise RecordingError(recording, path.name, "file missing")
    try:
        return json.loads(path.read_text(), object_pairs_hook=lambda pairs: _unique_keys(pairs, recording, path))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(recording, path.name, f"not valid JSON ({exc})") from exc


def _unique_keys(pairs: list[tuple[str, Any]], recording: Path, path: Path) -> dict[str, Any]:
    """A JSON object, refusing a key given twice (json keeps the last one silently)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise RecordingError(recording, path.name, f"key {key!r} appears twice; keep one")
        out[key] = value
    return out


def parse_intrinsics(data: Any, recording: Path, where: str = "meta.json:intrinsics.") -> Intrinsics:
    if not isinstance(data, Mapping):
        raise RecordingError(recording, where.rstrip("."), "expected an object with fx, fy, cx, cy, width, height")
    check_known_keys(recording, data, INTRINSICS_KEYS, where.rstrip("."))
    values = {k: _require(recording, data, k, where) for k in ("fx", "fy", "cx", "cy", "width", "height")}
    for key in ("fx", "fy", "width", "height"):
        _number(recording, where + key, values[key], positive=True)
    for key in ("cx", "cy"):
        _number(recording, where + key, values[key])
    for key in ("width", "height"):
        if int(values[key]) != values[key]:
            raise RecordingError(recording, where + key, f"expected an integer, got {values[key]!r}")
    return Intrinsics(fx=float(values["fx"]), fy=float(values["fy"]), cx=float(values["cx"]),
                      cy=float(values["cy"]), width=int(values["width"]), height=int(values["height"]))


def parse_camera_to_base(value: Any, recording: Path, max_rotation_error: float,
                         field: str = "meta.json:camera_to_base") -> np.ndarray:
    """A (4, 4) rigid transform; the rotation must be orthonormal with det +1."""
    try:
        matrix = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise RecordingError(recording, field, "expected a 4x4 list of numbers") from exc
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise RecordingError(recording, field, f"expected a finite 4x4 matrix, got shape {matrix.shape}")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise RecordingError(recording, field, f"last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if error > max_rotation_error or np.linalg.det(rotation) < 0:
        raise RecordingError(recording, field,
                             f"rotation part is not a proper rotation (orthonormality error {error:.2e}, "
                             f"allowed {max_rotation_error:.0e}; det must be +1)")
    return matrix


def parse_meta(data: Any, recording: Path, max_rotation_error: float = 1e-3,
               stream_values: Mapping[str, Any] | None = None, file: str = "meta.json") -> RecordingMeta:
    """Validate a ``meta.json`` object (``file`` is its name in messages, e.g. ``X.meta.json``).

    ``stream_values`` supplies fields that a container already carries (a
    RealSense file has intrinsics, fps and depth scale in its streams); those
    take precedence and need not appear in ``data``; a value in ``data`` that
    contradicts them is logged as a warning.
    """
    if not isinstance(data, Mapping):
        raise RecordingError(recording, file, "expected a JSON object")
    check_known_keys(recording, data, META_KEYS, file)
    where = f"{file}:"
    if stream_values:
        _warn_overridden(recording, data, stream_values, file)
    merged = {**data, **(stream_values or {})}
    version = merged.get("format_version", FORMAT_VERSION)
    if isinstance(version, bool) or version != FORMAT_VERSION:
        raise RecordingError(recording, f"{where}format_version", f"expected {FORMAT_VERSION}, got {version!r}")
    bag_id = _require(recording, merged, "bag_id", where)
    if not isinstance(bag_id, str) or not bag_id:
        raise RecordingError(recording, f"{where}bag_id", f"expected a non-empty string, got {bag_id!r}")
    deformation = _require(recording, merged, "deformation", where)
    if deformation not in DEFORMATIONS:
        raise RecordingError(recording, f"{where}deformation",
                             f"unknown deformation label {deformation!r}; expected one of {list(DEFORMATIONS)}")
    intrinsics = merged["intrinsics"] if isinstance(merged.get("intrinsics"), Intrinsics) else \
        parse_intrinsics(_require(recording, merged, "intrinsics", where), recording, f"{where}intrinsics.")
    depth_scale = _number(recording, f"{where}depth_scale", _require(recording, merged, "depth_scale", where),
                          positive=True)
    low, high = DEPTH_SCALE_RANGE
    if not low <= depth_scale <= high:
        raise RecordingError(recording, f"{where}depth_scale",
                             f"{depth_scale:g} metres per depth unit is outside the plausible [{low:g}, {high:g}] "
                             "(0.001 = millimetres; depth_scale is metres per unit, not units per metre)")
    source = merged.get("source", "unknown")
    if not isinstance(source, str):
        raise RecordingError(recording, f"{where}source", f"expected a string, got {source!r}")
    return RecordingMeta(
        bag_id=bag_id,
        deformation=deformation,
        fps=_number(recording, f"{where}fps", _require(recording, merged, "fps", where), positive=True),
        intrinsics=intrinsics,
        depth_scale=depth_scale,
        camera_to_base=parse_camera_to_base(_require(recording, merged, "camera_to_base", where),
                                            recording, max_rotation_error, field=f"{where}camera_to_base"),
        source=source,
    )


def _warn_overridden(recording: Path, data: Mapping, stream_values: Mapping[str, Any], file: str) -> None:
    """Log each sidecar value that the container's own value replaces and contradicts."""
    for key, stream_value in stream_values.items():
        if key not in data:
            continue
        given = data[key]
        if isinstance(stream_value, Intrinsics):
            same = isinstance(given, Mapping) and all(
                isinstance(given.get(k), (int, float)) and math.isclose(given[k], getattr(stream_value, k),
                                                                         rel_tol=1e-6)
                for k in INTRINSICS_KEYS)
            shown = asdict(stream_value)
        else:
            same = isinstance(given, (int, float)) and math.isclose(given, stream_value, rel_tol=1e-6)
            shown = stream_value
        if not same:
            log.warning("%s: %s:%s is %r but the recording's streams say %r; the streams' value is used",
                        recording, file, key, given, shown)


def parse_annotations(data: Any, recording: Path, intrinsics: Intrinsics, n_frames: int,
                      field: str = "annotations.json") -> Annotations:
    """Validate an annotation object: 10 keypoints inside the image, a valid frame index."""
    if not isinstance(data, Mapping):
        raise RecordingError(recording, field, "expected a JSON object with 'keypoints'")
    check_known_keys(recording, data, ANNOTATION_KEYS, field)
    frame = data.get("frame", 0)
    if isinstance(frame, bool) or not isinstance(frame, int) or not 0 <= frame < n_frames:
        raise RecordingError(recording, f"{field}:frame",
                             f"expected a frame index in [0, {n_frames}), got {frame!r}")
    try:
        keypoints = np.asarray(_require(recording, data, "keypoints", f"{field}:"), dtype=float)
    except (TypeError, ValueError) as exc:
        raise RecordingError(recording, f"{field}:keypoints", "expected a list of [u, v] numbers") from exc
    if keypoints.ndim != 2 or keypoints.shape[1] != 2:
        raise RecordingError(recording, f"{field}:keypoints",
                             f"expected {N_KEYPOINTS} [u, v] pairs, got an array of shape {keypoints.shape}")
    if keypoints.shape[0] != N_KEYPOINTS:
        raise RecordingError(recording, f"{field}:keypoints",
                             f"expected {N_KEYPOINTS} keypoints, got {keypoints.shape[0]}")
    inside = (np.isfinite(keypoints).all(axis=1) & (keypoints[:, 0] >= 0) & (keypoints[:, 0] < intrinsics.width)
              & (keypoints[:, 1] >= 0) & (keypoints[:, 1] < intrinsics.height))
    if not inside.all():
        bad = [int(i) for i in np.flatnonzero(~inside)]
        raise RecordingError(recording, f"{field}:keypoints",
                             f"keypoints {bad} lie outside the {intrinsics.width}x{intrinsics.height} image: "
                             f"{keypoints[bad].tolist()}")
    box = data.get("box")
    if box is not None:
        try:
            box_arr = np.asarray(box, dtype=float)
        except (TypeError, ValueError) as exc:
            raise RecordingError(recording, f"{field}:box", f"expected [u0, v0, u1, v1] numbers, got {box!r}") from exc
        if box_arr.shape != (4,) or not np.isfinite(box_arr).all() \
                or not (box_arr[0] < box_arr[2] and box_arr[1] < box_arr[3]):
            raise RecordingError(recording, f"{field}:box",
                                 f"expected finite [u0, v0, u1, v1] with u0<u1, v0<v1, got {box}")
        if box_arr[0] < 0 or box_arr[1] < 0 or box_arr[2] > intrinsics.width or box_arr[3] > intrinsics.height:
            raise RecordingError(recording, f"{field}:box",
                                 f"box {box_arr.tolist()} leaves the {intrinsics.width}x{intrinsics.height} image "
                                 f"(expected 0 <= u <= {intrinsics.width}, 0 <= v <= {intrinsics.height})")
        box = tuple(float(v) for v in box_arr)
    return Annotations(keypoints_xy=keypoints, frame=frame, box=box)


def check_jpeg_complete(data: bytes, recording: Path, field: str) -> None:
    """Refuse a JPEG that does not start with SOI and end with EOI.

    libjpeg decodes a truncated file with "Premature end of JPEG file" on stderr
    and the missing rows grey; OpenCV returns that image as if it were whole.
    """
    if not data.startswith(_JPEG_SOI):
        raise RecordingError(recording, field, "not a JPEG file (no start-of-image marker)")
    # Some encoders pad the file with zero bytes after the end-of-image marker.
    if not data.rstrip(b"\x00").endswith(_JPEG_EOI):
        raise RecordingError(recording, field, f"truncated JPEG: no end-of-image marker ({len(data)} bytes)")


@contextlib.contextmanager
def _fd2_captured() -> Iterator[list[str]]:
    """Collect what is written to file descriptor 2 meanwhile (C libraries' stderr); one string in the list on exit.

    The descriptor is process-wide: the lock keeps two captures apart, and what else was written to it in the
    window (another thread's log line) is for the caller to pass on.
    """
    captured: list[str] = []
    with _FD2_LOCK, tempfile.TemporaryFile() as sink:
        if sys.stderr is not None:
            sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            if sys.stderr is not None:
                sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            captured.append(sink.read().decode(errors="replace"))


def decode_jpeg(data: bytes, recording: Path, field: str) -> np.ndarray | None:
    """The BGR image of JPEG bytes as ``cv2.imdecode`` gives it (None: undecodable); refuses a damaged file.

    Refused (RecordingError naming ``field``): no start/end marker (:func:`check_jpeg_complete`), and damaged
    entropy-coded data with every marker intact. libjpeg decodes the latter to an image of the right size
    with wrong pixels and says so only as a warning on stderr ("Corrupt JPEG data: premature end of data
    segment", "... extraneous bytes before marker 0xd9", "... bad Huffman code"); OpenCV and Pillow both
    return that image as whole, and neither exposes the warning, so it is read from file descriptor 2.
    """
    check_jpeg_complete(data, recording, field)
    with _fd2_captured() as captured:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    text = captured[0]
    corruption = _LIBJPEG_CORRUPTION.search(text)
    rest = _LIBJPEG_CORRUPTION.sub("", text).strip()
    if rest:
        os.write(2, (rest + "\n").encode())
    if corruption is not None:
        raise RecordingError(recording, field, f"corrupt JPEG data: libjpeg decodes it with wrong pixels "
                                               f"({corruption.group(0).strip()})")
    return bgr


def check_rgb_frame(image: np.ndarray | None, recording: Path, field: str, intrinsics: Intrinsics) -> np.ndarray:
    """An (H, W, 3) uint8 RGB frame of the declared size."""
    expected = (intrinsics.height, intrinsics.width, 3)
    if image is None:
        raise RecordingError(recording, field, "unreadable or truncated image")
    if image.dtype != np.uint8:
        raise RecordingError(recording, field, f"expected 8-bit colour, got dtype {image.dtype}")
    if image.shape != expected:
        raise RecordingError(recording, field, f"expected shape {expected} (H, W, 3), got {image.shape}")
    return image


def check_depth_frame(depth: np.ndarray | None, recording: Path, field: str, intrinsics: Intrinsics) -> np.ndarray:
    """An (H, W) uint16 depth frame of the declared size (aligned to colour)."""
    expected = (intrinsics.height, intrinsics.width)
    if depth is None:
        raise RecordingError(recording, field, "unreadable or truncated image")
    if depth.dtype != np.uint16:
        raise RecordingError(recording, field, f"expected uint16 depth, got dtype {depth.dtype}")
    if depth.shape != expected:
        raise RecordingError(recording, field, f"expected shape {expected} (H, W), got {depth.shape}")
    return depth


# ------------------------------------------------------------------- reading


def _frame_files(recording: Path, folder: str, suffixes: tuple[str, ...]) -> list[Path]:
    directory = recording / folder
    files = [p for p in directory.iterdir() if p.suffix.lower() in suffixes] if directory.is_dir() else []
    indices = []
    for file in files:
        match = _FRAME_NAME.match(file.stem)
        if match is None:
            raise RecordingError(recording, f"{folder}/{file.name}", "frame files must be named by index, e.g. 000000.png")
        indices.append(int(match.group(1)))
    if len(set(indices)) != len(indices):
        raise RecordingError(recording, f"{folder}/", "two frame files share an index (e.g. 000001.png and 000001.jpg)")
    return [file for _, file in sorted(zip(indices, files))]


def _missing_indices(files: list[Path], n_frames: int) -> list[int]:
    present = {int(f.stem) for f in files}
    return [i for i in range(n_frames) if i not in present]


class FolderRecording:
    """A validated folder recording whose frames are read on demand.

    Opening checks ``meta.json``, ``annotations.json`` and the frame lists
    (counts, names); :meth:`frames` checks each frame as it is decoded. With
    ``require_annotations=False`` a recording not yet annotated opens with
    ``annotations`` None (the annotation tool reads those).
    """

    def __init__(self, path: str | Path, max_rotation_error: float = 1e-3, require_annotations: bool = True):
        self.path = Path(path)
        if not self.path.is_dir():
            raise RecordingError(self.path, "(folder)", "recording folder not found")
        self.video_id = self.path.name
        self.meta = parse_meta(load_json(self.path / "meta.json", self.path), self.path, max_rotation_error)
        self._video = self.path / "rgb.mp4"
        self._rgb_files = _frame_files(self.path, "rgb", RGB_SUFFIXES)
        if self._video.is_file() and self._rgb_files:
            raise RecordingError(self.path, "rgb", "both rgb/ frames and rgb.mp4 exist; keep one")
        self._depth_files = _frame_files(self.path, "depth", (".png",))
        if not self._depth_files:
            raise RecordingError(self.path, "depth/", "no depth frames (expected depth/000000.png ...)")
        if self._video.is_file():
            self.n_frames = self._count_video_frames()
        elif self._rgb_files:
            self.n_frames = len(self._rgb_files)
            missing = _missing_indices(self._rgb_files, self.n_frames)
            if missing:
                raise RecordingError(self.path, "rgb/", f"frame indices not contiguous from 0; missing {missing[:10]}")
        else:
            raise RecordingError(self.path, "rgb", "no colour frames (expected rgb/000000.png ... or rgb.mp4)")
        if len(self._depth_files) != self.n_frames:
            missing = _missing_indices(self._depth_files, self.n_frames)
            raise RecordingError(
                self.path, "depth/",
                f"frame-count mismatch: {self.n_frames} colour frames but {len(self._depth_files)} depth frames"
                + (f"; missing depth frames {missing[:10]}" if missing else ""))
        missing = _missing_indices(self._depth_files, self.n_frames)
        if missing:
            raise RecordingError(self.path, "depth/", f"missing depth frames {missing[:10]}")
        self.annotations_path = self.path / "annotations.json"
        self.annotations: Annotations | None = None
        if require_annotations or self.annotations_path.exists():
            self.annotations = parse_annotations(load_json(self.annotations_path, self.path), self.path,
                                                 self.meta.intrinsics, self.n_frames)

    def _count_video_frames(self) -> int:
        capture = cv2.VideoCapture(str(self._video))
        try:
            if not capture.isOpened():
                raise RecordingError(self.path, "rgb.mp4", "unreadable video (cannot be opened)")
            declared = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
            decoded = 0
            while capture.grab():
                decoded += 1
        finally:
            capture.release()
        if decoded == 0:
            raise RecordingError(self.path, "rgb.mp4", "unreadable video (no frame decodes)")
        if declared > 0 and decoded < declared:
            raise RecordingError(self.path, "rgb.mp4", f"truncated video: header declares {declared} frames, "
                                                       f"{decoded} decode")
        return decoded

    def _rgb_frames(self) -> Iterator[np.ndarray]:
        intr = self.meta.intrinsics
        if self._video.is_file():
            capture = cv2.VideoCapture(str(self._video))
            try:
                for index in range(self.n_frames):
                    ok, bgr = capture.read()
                    frame = check_rgb_frame(bgr if ok else None, self.path, f"rgb.mp4:frame {index}", intr)
                    yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            finally:
                capture.release()
            return
        for file in self._rgb_files:
            field = f"rgb/{file.name}"
            if file.suffix.lower() in JPEG_SUFFIXES:
                bgr = decode_jpeg(file.read_bytes(), self.path, field)
            else:
                bgr = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
            if bgr is not None and bgr.ndim != 3:
                raise RecordingError(self.path, field, f"expected a 3-channel colour image, got shape {bgr.shape}")
            yield cv2.cvtColor(check_rgb_frame(bgr, self.path, field, intr), cv2.COLOR_BGR2RGB)

    def frames(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(rgb (H, W, 3) uint8, depth (H, W) uint16)`` per frame, validated."""
        intr = self.meta.intrinsics
        for rgb, depth_file in zip(self._rgb_frames(), self._depth_files):
            depth = cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED)
            yield rgb, check_depth_frame(depth, self.path, f"depth/{depth_file.name}", intr)

    def ground_truth(self) -> dict[str, np.ndarray] | None:
        """The synthetic ground truth arrays, or None for a real recording."""
        file = self.path / GROUND_TRUTH_FILE
        if not file.is_file():
            return None
        try:
            with np.load(file, allow_pickle=False) as data:
                arrays = {key: data[key] for key in data.files}
        except (OSError, ValueError) as exc:
            raise RecordingError(self.path, GROUND_TRUTH_FILE, f"unreadable npz ({exc})") from exc
        for key, array in arrays.items():
            if array.ndim == 0 or array.shape[0] != self.n_frames:
                raise RecordingError(self.path, f"{GROUND_TRUTH_FILE}:{key}",
                                     f"expected a leading frame axis of {self.n_frames}, got shape {array.shape}")
        return arrays


def read_folder_recording(path: str | Path, max_rotation_error: float = 1e-3) -> Recording:
    """Read and validate a whole folder recording into memory."""
    source = FolderRecording(path, max_rotation_error)
    rgb, depth = zip(*source.frames())
    return Recording(meta=source.meta, rgb=np.stack(rgb), depth=np.stack(depth),
                     annotations=source.annotations, ground_truth=source.ground_truth())


# ------------------------------------------------------------------- writing


def write_npz(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """A compressed ``.npz`` that is byte-identical for identical arrays.

    ``np.savez_compressed`` stamps each member with the current time; here every
    member gets a fixed timestamp so the same data always hashes the same.
    """
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for key in sorted(arrays):
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asarray(arrays[key]), allow_pickle=False)


def write_folder_recording(path: str | Path, meta: RecordingMeta, rgb: np.ndarray, depth: np.ndarray,
                           annotations: Annotations, ground_truth: Mapping[str, np.ndarray] | None = None,
                           png_compression: int = 1) -> Path:
    """Write a folder recording atomically (temp folder, then rename onto ``path``).

    Args:
        rgb: (T, H, W, 3) uint8 RGB.
        depth: (T, H, W) uint16 in units of ``meta.depth_scale`` metres, 0 = no return.
        ground_truth: synthetic ground truth arrays with a leading T axis (see module docstring).
        png_compression: zlib level 0-9 of the PNG frames (1 is fast and about as small).
    """
    path = Path(path)
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    intr = meta.intrinsics
    if rgb.dtype != np.uint8 or rgb.shape[1:] != (intr.height, intr.width, 3):
        raise ValueError(f"rgb must be (T, {intr.height}, {intr.width}, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.dtype != np.uint16 or depth.shape != rgb.shape[:3]:
        raise ValueError(f"depth must be {rgb.shape[:3]} uint16, got {depth.shape} {depth.dtype}")
    with atomic_directory(path) as tmp:
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
        png = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        for index, (colour, dep) in enumerate(zip(rgb, depth)):
            cv2.imwrite(str(tmp / "rgb" / f"{index:06d}.png"), cv2.cvtColor(colour, cv2.COLOR_RGB2BGR), png)
            cv2.imwrite(str(tmp / "depth" / f"{index:06d}.png"), dep, png)
        (tmp / "meta.json").write_text(json.dumps(meta.to_json(), indent=2) + "\n")
        (tmp / "annotations.json").write_text(json.dumps(annotations.to_json(), indent=2) + "\n")
        if ground_truth:
            (tmp / "gt").mkdir()
            write_npz(tmp / GROUND_TRUTH_FILE, ground_truth)
    log.debug("wrote recording %s (%d frames)", path, len(rgb))
    return path
