"""The demonstration episode format: one HDF5 file per episode, ALOHA-style.

A lab with its own teleoperation data writes one file per episode in this layout (the
simulated expert writes exactly the same files)::

    /observations/qpos               (T, 26) float   joint state s_t, radians, order of dexknot.core.joints
    /action                          (T, 26) float   commanded joint positions a_t, radians, same order
    /observations/images/head_rgb    (T, H, W, 3) uint8   head camera colour
    /observations/images/head_depth  (T, H, W) uint16     depth aligned to colour, units of depth_scale (mm)
    /timestamps                      (T,) float      seconds from the episode start, strictly increasing
    /ground_truth/keypoints_3d       (T, 10, 3) float    optional, synthetic data only: true keypoints,
                                                         metres, robot base frame; read only by metric code

Root attributes: ``format_version`` (1), ``fps``, ``bag_id``, ``deformation`` (VC, HC, DC,
TF or IF), ``success`` (bool), ``source`` (free text), ``camera_to_base`` ((4, 4) float,
OpenCV camera frame to robot base frame, metres), the head camera intrinsics
``intrinsics_fx``, ``intrinsics_fy``, ``intrinsics_cx``, ``intrinsics_cy`` (pixels),
``intrinsics_width``, ``intrinsics_height`` (pixels) and ``depth_scale`` (metres per
depth unit, 0.001 = millimetres as the D435 writes).

:func:`read_demo_episode` (everything in memory) and :class:`DemoEpisodeFile` (images read
frame by frame) validate the file and raise :class:`DemoEpisodeError` naming the file,
the dataset or attribute and what was expected.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from dexknot.core.camera import Intrinsics
from dexknot.core.joints import JOINT_LIMITS, JOINT_NAMES, N_JOINTS
from dexknot.core.keypoints import N_KEYPOINTS
from dexknot.core.labels import DEFORMATION_LABELS
from dexknot.io.recording import RecordingError, parse_camera_to_base

FORMAT_VERSION = 1
QPOS = "observations/qpos"
ACTION = "action"
HEAD_RGB = "observations/images/head_rgb"
HEAD_DEPTH = "observations/images/head_depth"
TIMESTAMPS = "timestamps"
GROUND_TRUTH = "ground_truth"
GT_KEYPOINTS_3D = "ground_truth/keypoints_3d"
_INTRINSICS_ATTRS = ("fx", "fy", "cx", "cy", "width", "height")


class DemoEpisodeError(RecordingError):
    """A demonstration file that does not match the format (file, dataset or attribute, problem)."""


@dataclass(frozen=True)
class DemoEpisodeMeta:
    """Everything about an episode except its arrays.

    ``camera_to_base`` is (4, 4) float64, OpenCV camera frame to robot base frame, metres;
    ``depth_scale`` metres per depth unit.
    """

    bag_id: str
    deformation: str
    success: bool
    fps: float
    intrinsics: Intrinsics
    depth_scale: float
    camera_to_base: np.ndarray
    source: str = "unknown"


@dataclass(frozen=True)
class DemoEpisode:
    """One episode in memory.

    Attributes:
        qpos: (T, 26) float64 joint state, radians.
        action: (T, 26) float64 commanded joint positions, radians.
        head_rgb: (T, H, W, 3) uint8.
        head_depth: (T, H, W) uint16, units of ``meta.depth_scale`` metres, 0 = no return.
        timestamps: (T,) float64 seconds.
        keypoints_3d_gt: (T, 10, 3) float64 metres, base frame; synthetic data only, else None.
    """

    meta: DemoEpisodeMeta
    qpos: np.ndarray
    action: np.ndarray
    head_rgb: np.ndarray
    head_depth: np.ndarray
    timestamps: np.ndarray
    keypoints_3d_gt: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        return int(self.qpos.shape[0])


# ------------------------------------------------------------------- writing


def write_demo_episode(path: str | Path, episode: DemoEpisode, compression_level: int = 4,
                       limit_tolerance: float = 0.0) -> Path:
    """Write ``episode`` to ``path`` atomically (temp file beside it, then rename).

    Image datasets are chunked one frame per chunk and gzip-compressed at
    ``compression_level`` (0-9); object timestamps are off so the same episode always
    gives the same bytes. The episode is validated first (joints within the limits widened
    by ``limit_tolerance`` radians), so the writer never produces a file the importer
    rejects at the same tolerance.
    """
    path = Path(path)
    validate_demo_episode(episode, path, limit_tolerance)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w", track_order=False) as out:
            _write_contents(out, episode, compression_level)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def _write_contents(out: h5py.File, episode: DemoEpisode, compression_level: int) -> None:
    meta = episode.meta
    _, height, width = episode.head_depth.shape
    plain = {"track_times": False}
    images = {"track_times": False, "compression": "gzip", "compression_opts": int(compression_level),
              "shuffle": True}
    out.create_dataset(QPOS, data=np.asarray(episode.qpos, dtype=np.float64), **plain)
    out.create_dataset(ACTION, data=np.asarray(episode.action, dtype=np.float64), **plain)
    out.create_dataset(TIMESTAMPS, data=np.asarray(episode.timestamps, dtype=np.float64), **plain)
    out.create_dataset(HEAD_RGB, data=episode.head_rgb, chunks=(1, height, width, 3), **images)
    out.create_dataset(HEAD_DEPTH, data=episode.head_depth, chunks=(1, height, width), **images)
    if episode.keypoints_3d_gt is not None:
        out.create_dataset(GT_KEYPOINTS_3D, data=np.asarray(episode.keypoints_3d_gt, dtype=np.float64), **plain)
    out[QPOS].attrs["joint_names"] = np.array(JOINT_NAMES, dtype=h5py.string_dtype())
    attrs = out.attrs
    attrs["format_version"] = FORMAT_VERSION
    attrs["fps"] = float(meta.fps)
    attrs["bag_id"] = meta.bag_id
    attrs["deformation"] = meta.deformation
    attrs["success"] = bool(meta.success)
    attrs["source"] = meta.source
    attrs["camera_to_base"] = np.asarray(meta.camera_to_base, dtype=np.float64)
    for key in _INTRINSICS_ATTRS:
        attrs[f"intrinsics_{key}"] = getattr(meta.intrinsics, key)
    attrs["depth_scale"] = float(meta.depth_scale)


# ---------------------------------------------------------------- validation


def _check_joints(path: Path, dataset: str, values: np.ndarray, n_steps: int, limit_tolerance: float) -> np.ndarray:
    if values.dtype.kind != "f":
        raise DemoEpisodeError(path, dataset, f"expected a float dataset, got dtype {values.dtype}")
    if values.shape != (n_steps, N_JOINTS):
        raise DemoEpisodeError(path, dataset, f"expected shape ({n_steps}, {N_JOINTS}) (T, joints), got {values.shape}")
    finite = np.isfinite(values)
    if not finite.all():
        step, joint = (int(i) for i in np.argwhere(~finite)[0])
        raise DemoEpisodeError(path, dataset, f"non-finite joint value at step {step}, joint {JOINT_NAMES[joint]} "
                                              f"({int((~finite).sum())} non-finite entries)")
    low = JOINT_LIMITS[:, 0] - limit_tolerance
    high = JOINT_LIMITS[:, 1] + limit_tolerance
    outside = (values < low) | (values > high)
    if outside.any():
        step, joint = (int(i) for i in np.argwhere(outside)[0])
        raise DemoEpisodeError(
            path, dataset,
            f"joint {JOINT_NAMES[joint]} at step {step} is {values[step, joint]:.4f} rad, outside its limits "
            f"[{JOINT_LIMITS[joint, 0]}, {JOINT_LIMITS[joint, 1]}] (tolerance {limit_tolerance}); "
            f"{int(outside.sum())} entries out of range")
    return values.astype(np.float64, copy=False)


def _check_image_shape(path: Path, dataset: str, dtype: np.dtype, shape: tuple[int, ...],
                       expected_dtype: type, expected_shape: tuple[int, ...], axes: str) -> None:
    if dtype != expected_dtype:
        raise DemoEpisodeError(path, dataset, f"expected dtype {np.dtype(expected_dtype).name}, got {dtype}")
    if tuple(shape) != expected_shape:
        raise DemoEpisodeError(path, dataset, f"expected shape {expected_shape} {axes}, got {tuple(shape)}")


def _check_timestamps(path: Path, values: np.ndarray, n_steps: int) -> np.ndarray:
    field = f"/{TIMESTAMPS}"
    if values.dtype.kind not in "fiu":
        raise DemoEpisodeError(path, field, f"expected a numeric dataset of seconds, got dtype {values.dtype}")
    if values.shape != (n_steps,):
        raise DemoEpisodeError(path, field, f"expected shape ({n_steps},) (T,), got {values.shape}")
    values = values.astype(np.float64)
    if not np.isfinite(values).all():
        raise DemoEpisodeError(path, field, "non-finite timestamp")
    if n_steps > 1 and not (np.diff(values) > 0).all():
        step = int(np.flatnonzero(np.diff(values) <= 0)[0]) + 1
        raise DemoEpisodeError(path, field, f"timestamps must increase strictly; step {step} does not")
    return values


def _check_keypoints_gt(path: Path, values: np.ndarray, n_steps: int) -> np.ndarray:
    expected = (n_steps, N_KEYPOINTS, 3)
    if values.dtype.kind != "f" or values.shape != expected:
        raise DemoEpisodeError(path, f"/{GT_KEYPOINTS_3D}",
                               f"expected float shape {expected} (T, keypoints, xyz), "
                               f"got {values.dtype} {values.shape}")
    return values.astype(np.float64, copy=False)


def _camera_to_base(path: Path, value: Any, max_rotation_error: float) -> np.ndarray:
    try:
        return parse_camera_to_base(value, path, max_rotation_error, field="attrs:camera_to_base")
    except RecordingError as exc:
        raise DemoEpisodeError(path, exc.field, exc.problem) from exc


def _check_meta(path: Path, meta: DemoEpisodeMeta, max_rotation_error: float) -> None:
    if not isinstance(meta.bag_id, str) or not meta.bag_id:
        raise DemoEpisodeError(path, "attrs:bag_id", f"expected a non-empty string, got {meta.bag_id!r}")
    if meta.deformation not in DEFORMATION_LABELS:
        raise DemoEpisodeError(path, "attrs:deformation", f"unknown deformation label {meta.deformation!r}; "
                                                          f"expected one of {list(DEFORMATION_LABELS)}")
    for name, value in (("fps", meta.fps), ("depth_scale", meta.depth_scale), ("intrinsics_fx", meta.intrinsics.fx),
                        ("intrinsics_fy", meta.intrinsics.fy), ("intrinsics_width", meta.intrinsics.width),
                        ("intrinsics_height", meta.intrinsics.height)):
        if not (math.isfinite(value) and value > 0):
            raise DemoEpisodeError(path, f"attrs:{name}", f"expected a positive number, got {_plain(value)!r}")
    _camera_to_base(path, meta.camera_to_base, max_rotation_error)


def validate_demo_episode(episode: DemoEpisode, path: str | Path = "(in memory)",
                          limit_tolerance: float = 0.0, max_rotation_error: float = 1e-3) -> None:
    """Check an in-memory episode against the format; raises :class:`DemoEpisodeError`."""
    path = Path(path)
    _check_meta(path, episode.meta, max_rotation_error)
    qpos = np.asarray(episode.qpos)
    n_steps = qpos.shape[0] if qpos.ndim else 0
    if n_steps == 0:
        raise DemoEpisodeError(path, f"/{QPOS}", f"expected at least one step, got shape {qpos.shape}")
    _check_joints(path, f"/{QPOS}", qpos, n_steps, limit_tolerance)
    _check_joints(path, f"/{ACTION}", np.asarray(episode.action), n_steps, limit_tolerance)
    intr = episode.meta.intrinsics
    rgb = np.asarray(episode.head_rgb)
    depth = np.asarray(episode.head_depth)
    _check_image_shape(path, f"/{HEAD_RGB}", rgb.dtype, rgb.shape, np.uint8, (n_steps, intr.height, intr.width, 3),
                       "(T, H, W, 3)")
    _check_image_shape(path, f"/{HEAD_DEPTH}", depth.dtype, depth.shape, np.uint16, (n_steps, intr.height, intr.width),
                       "(T, H, W)")
    _check_timestamps(path, np.asarray(episode.timestamps), n_steps)
    if episode.keypoints_3d_gt is not None:
        _check_keypoints_gt(path, np.asarray(episode.keypoints_3d_gt), n_steps)


# ------------------------------------------------------------------- reading


def _plain(value: Any) -> Any:
    """A numpy scalar as the Python number it holds, so messages read ``2``, not ``np.int64(2)``."""
    return value.item() if isinstance(value, np.generic) else value


def _attr(path: Path, attrs: h5py.AttributeManager, key: str) -> Any:
    if key not in attrs:
        raise DemoEpisodeError(path, f"attrs:{key}", "missing attribute")
    value = attrs[key]
    return value.decode() if isinstance(value, bytes) else value


def _number_attr(path: Path, attrs: h5py.AttributeManager, key: str) -> float:
    value = _attr(path, attrs, key)
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise DemoEpisodeError(path, f"attrs:{key}", f"expected a number, got {_plain(value)!r}") from exc
    if not (math.isfinite(number) and number > 0) and key not in ("intrinsics_cx", "intrinsics_cy"):
        raise DemoEpisodeError(path, f"attrs:{key}", f"expected a positive number, got {_plain(value)!r}")
    return number


def _read_meta(path: Path, attrs: h5py.AttributeManager, max_rotation_error: float) -> DemoEpisodeMeta:
    version = _attr(path, attrs, "format_version")
    if isinstance(version, (bool, np.bool_)) or not isinstance(version, (int, np.integer)) \
            or int(version) != FORMAT_VERSION:
        raise DemoEpisodeError(path, "attrs:format_version", f"expected {FORMAT_VERSION}, got {_plain(version)!r}")
    intr = {key: _number_attr(path, attrs, f"intrinsics_{key}") for key in _INTRINSICS_ATTRS}
    for key in ("width", "height"):
        if intr[key] != int(intr[key]):
            raise DemoEpisodeError(path, f"attrs:intrinsics_{key}", f"expected an integer, got {intr[key]!r}")
    success = _attr(path, attrs, "success")
    if not isinstance(success, (bool, np.bool_)):
        raise DemoEpisodeError(path, "attrs:success", f"expected a boolean, got {_plain(success)!r}")
    camera_to_base = _camera_to_base(path, _attr(path, attrs, "camera_to_base"), max_rotation_error)
    meta = DemoEpisodeMeta(
        bag_id=str(_attr(path, attrs, "bag_id")),
        deformation=str(_attr(path, attrs, "deformation")),
        success=bool(success),
        fps=_number_attr(path, attrs, "fps"),
        intrinsics=Intrinsics(fx=intr["fx"], fy=intr["fy"], cx=intr["cx"], cy=intr["cy"],
                              width=int(intr["width"]), height=int(intr["height"])),
        depth_scale=_number_attr(path, attrs, "depth_scale"),
        camera_to_base=camera_to_base,
        source=str(attrs.get("source", "unknown")),
    )
    _check_meta(path, meta, max_rotation_error)
    return meta


def _dataset(path: Path, handle: h5py.File, name: str) -> h5py.Dataset:
    if name not in handle:
        raise DemoEpisodeError(path, f"/{name}", "missing dataset")
    node = handle[name]
    if not isinstance(node, h5py.Dataset):
        raise DemoEpisodeError(path, f"/{name}", "expected a dataset, found a group")
    return node


def _read_chunk(path: Path, name: str, dataset: h5py.Dataset, selection: Any) -> np.ndarray:
    """``dataset[selection]``; a damaged (e.g. corrupt gzip) chunk raises :class:`DemoEpisodeError`."""
    try:
        return dataset[selection]
    except OSError as exc:
        where = "the whole dataset" if selection == () else f"step {selection}"
        raise DemoEpisodeError(path, f"/{name}", f"damaged data, cannot be decoded at {where} ({exc})") from exc


def _check_joint_names(path: Path, attrs: h5py.AttributeManager) -> None:
    """When the file names its joints, they must be :data:`JOINT_NAMES` in that order."""
    if "joint_names" not in attrs:
        return
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in np.atleast_1d(attrs["joint_names"])]
    if names != list(JOINT_NAMES):
        if sorted(names) == sorted(JOINT_NAMES):
            first = next(i for i, (a, b) in enumerate(zip(names, JOINT_NAMES)) if a != b)
            problem = (f"the joints are in another order: column {first} is {names[first]!r}, expected "
                       f"{JOINT_NAMES[first]!r} (reorder the qpos and action columns to dexknot.core.joints)")
        else:
            problem = (f"expected the {N_JOINTS} names of dexknot.core.joints; "
                       f"unknown {sorted(set(names) - set(JOINT_NAMES))}, missing {sorted(set(JOINT_NAMES) - set(names))}")
        raise DemoEpisodeError(path, f"/{QPOS}:joint_names", problem)


class DemoEpisodeFile:
    """An open, validated episode file; joints and timestamps in memory, images per frame.

    Opening validates every dataset's presence, dtype and shape, the attributes, the joint
    values (finite, within limits widened by ``limit_tolerance`` radians) and the
    timestamps. Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path: str | Path, limit_tolerance: float = 0.0, max_rotation_error: float = 1e-3):
        self.path = Path(path)
        if not self.path.is_file():
            raise DemoEpisodeError(self.path, "(file)", "demonstration file not found")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise DemoEpisodeError(self.path, "(file)", f"not a readable HDF5 file ({exc})") from exc
        try:
            self._open(limit_tolerance, max_rotation_error)
        except BaseException:
            self._file.close()
            raise

    def _open(self, limit_tolerance: float, max_rotation_error: float) -> None:
        path, handle = self.path, self._file
        self.meta = _read_meta(path, handle.attrs, max_rotation_error)
        qpos = _dataset(path, handle, QPOS)[()]
        n_steps = qpos.shape[0] if qpos.ndim else 0
        if n_steps == 0:
            raise DemoEpisodeError(path, f"/{QPOS}", f"expected at least one step, got shape {qpos.shape}")
        self.n_steps = int(n_steps)
        self.qpos = _check_joints(path, f"/{QPOS}", qpos, n_steps, limit_tolerance)
        _check_joint_names(path, _dataset(path, handle, QPOS).attrs)
        action = _dataset(path, handle, ACTION)[()]
        if action.ndim >= 1 and action.shape[0] != n_steps:
            raise DemoEpisodeError(path, f"/{ACTION}", f"length mismatch: {action.shape[0]} actions for "
                                                       f"{n_steps} qpos steps")
        self.action = _check_joints(path, f"/{ACTION}", action, n_steps, limit_tolerance)
        intr = self.meta.intrinsics
        self._rgb = _dataset(path, handle, HEAD_RGB)
        self._depth = _dataset(path, handle, HEAD_DEPTH)
        for name, node, dtype, frame_shape, axes in (
                (HEAD_RGB, self._rgb, np.uint8, (intr.height, intr.width, 3), "(T, H, W, 3)"),
                (HEAD_DEPTH, self._depth, np.uint16, (intr.height, intr.width), "(T, H, W)")):
            if node.ndim >= 1 and node.shape[0] != n_steps:
                raise DemoEpisodeError(path, f"/{name}", f"length mismatch: {node.shape[0]} frames for "
                                                         f"{n_steps} qpos steps")
            _check_image_shape(path, f"/{name}", node.dtype, node.shape, dtype, (n_steps, *frame_shape), axes)
        self.timestamps = _check_timestamps(path, _dataset(path, handle, TIMESTAMPS)[()], n_steps)
        self.keypoints_3d_gt = None
        if GT_KEYPOINTS_3D in handle:
            self.keypoints_3d_gt = _check_keypoints_gt(path, _dataset(path, handle, GT_KEYPOINTS_3D)[()], n_steps)

    def rgb(self, step: int) -> np.ndarray:
        """(H, W, 3) uint8 head colour frame at ``step``."""
        return _read_chunk(self.path, HEAD_RGB, self._rgb, step)

    def depth(self, step: int) -> np.ndarray:
        """(H, W) uint16 head depth frame at ``step`` (units of ``meta.depth_scale``)."""
        return _read_chunk(self.path, HEAD_DEPTH, self._depth, step)

    def read(self) -> DemoEpisode:
        """The whole episode in memory."""
        return DemoEpisode(meta=self.meta, qpos=self.qpos, action=self.action,
                           head_rgb=_read_chunk(self.path, HEAD_RGB, self._rgb, ()),
                           head_depth=_read_chunk(self.path, HEAD_DEPTH, self._depth, ()),
                           timestamps=self.timestamps, keypoints_3d_gt=self.keypoints_3d_gt)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> DemoEpisodeFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_demo_episode(path: str | Path, limit_tolerance: float = 0.0, max_rotation_error: float = 1e-3) -> DemoEpisode:
    """Read and validate a whole episode file into memory (see :class:`DemoEpisodeFile`)."""
    with DemoEpisodeFile(path, limit_tolerance, max_rotation_error) as episode:
        return episode.read()
