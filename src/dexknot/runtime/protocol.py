"""The openpi websocket policy protocol's wire format: msgpack with numpy arrays, and our observation schema.

Arrays travel as maps ``{"__ndarray__": True, "data": bytes, "dtype": dtype.str, "shape": [...]}``
and numpy scalars as ``{"__npgeneric__": True, "data": value, "dtype": dtype.str}``; the keys are
msgpack binary strings, as the public ``openpi-client`` writes and expects them (text keys are
accepted too). Decoding builds arrays from plain bytes only (numeric and bool dtypes), never
objects, so a frame cannot run code. Before anything is built, :func:`check_structure` walks the
frame's msgpack headers (payloads are skipped, not read) and refuses a frame with more than
``MAX_OBJECTS`` values or nesting deeper than ``MAX_DEPTH``: an observation has about 40 values
and depth 3, while 16 MiB of empty maps would otherwise become 16.7 M Python dicts (1.2 GB, 15 s).

Observation (one binary frame, a map):
    ``state``          (26,) float, joint angles in radians (:mod:`dexknot.core.joints` order)
    ``episode_start``  bool; keypoints are identified on this frame, then tracked
    ``rgb``            (H, W, 3) uint8 head camera image
    ``depth``          (H, W) uint16 depth units aligned to the colour image (0 = no return)
    ``intrinsics``     (4,) float fx, fy, cx, cy in pixels
    ``depth_scale``    float, metres per depth unit
    ``camera_to_base`` (4, 4) float rigid transform, OpenCV camera frame to robot base
    ``episode_seed``   optional int in 0..2**63-1, read on the episode-start frame: seeds the
                       episode's DDIM noise and cloud fills (:mod:`dexknot.policy.closed_loop_inputs`),
                       so an episode repeats an in-process evaluation trial; absent = the
                       runtime's own seed per session and episode
The robot sends camera frames, never keypoints: the runtime builds the policy's observation from
them with the evaluation's code (:func:`dexknot.policy.closed_loop_inputs.policy_field`), for a
keypoint policy the positions (10, 3) and, when the bundle's ``policy/config.json`` has
``keypoint_validity`` (also in the server metadata), the 0/1 validity per keypoint (1 found this
step, 0 stale: its last value held).
Reply (binary frame): ``actions`` (n, 26) float32 (row 0 is this step's action; joint limits and
the per-step change applied), ``bundle_version``, ``hold`` (bool), ``step`` and ``timing`` (ms).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from dexknot.core.errors import DexKnotError

ALLOWED_DTYPE_KINDS = "biuf"  # bool, signed, unsigned, float: plain bytes with no object semantics
_ND, _NG = b"__ndarray__", b"__npgeneric__"
MAX_EPISODE_SEED = 2**63 - 1  # torch.Generator.manual_seed takes a signed 64-bit seed
_KIND_NAMES = {"b": "bool", "i": "int", "u": "unsigned int", "f": "float"}
# Structural limits of one frame: an observation is ~40 values at depth 3; a list-valued
# ``state`` of 26 numbers fits easily. Far above any real frame, far below a costly one.
MIN_IMAGE_SIDE = 8  # smaller images have no room for a keypoint patch (a (0, 0, 3) one reached OpenCV)
MAX_OBJECTS = 4096
MAX_DEPTH = 16
# msgpack header byte -> bytes of payload that follow it (fixed-size scalars).
_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,
          0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8, 0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17}
# header byte -> (bytes of the length field, extra bytes after it) for bin, str and ext.
_SIZED = {0xC4: (1, 0), 0xC5: (2, 0), 0xC6: (4, 0), 0xC7: (1, 1), 0xC8: (2, 1), 0xC9: (4, 1),
          0xD9: (1, 0), 0xDA: (2, 0), 0xDB: (4, 0)}
# header byte -> bytes of the element count of arrays (count) and maps (2 * count).
_CONTAINERS = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}


class ProtocolError(DexKnotError, ValueError):
    """An observation frame that cannot be used (sent back to the client as the error text)."""


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in ALLOWED_DTYPE_KINDS:
            raise TypeError(f"cannot send arrays of dtype {obj.dtype}")
        return {_ND: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def _get(obj: Mapping, key: str) -> Any:
    return obj.get(key.encode(), obj.get(key))


def _dtype(value: Any) -> np.dtype:
    text = value.decode() if isinstance(value, bytes) else value
    try:
        dtype = np.dtype(str(text))
    except TypeError as exc:
        raise ProtocolError(f"unknown dtype {text!r}") from exc
    if dtype.kind not in ALLOWED_DTYPE_KINDS:
        raise ProtocolError(f"dtype {text!r} is not allowed (numeric or bool only)")
    return dtype


def _object_hook(obj: dict) -> Any:
    if _get(obj, "__ndarray__") is True:
        dtype, data, shape = _dtype(_get(obj, "dtype")), _get(obj, "data"), _get(obj, "shape")
        if not isinstance(data, bytes) or not isinstance(shape, list | tuple) or \
                not all(isinstance(n, int) and n >= 0 for n in shape):
            raise ProtocolError("array entry needs bytes 'data' and a list of non-negative ints 'shape'")
        if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
            raise ProtocolError(f"array of shape {list(shape)} and dtype {dtype.str} needs "
                                f"{int(np.prod(shape)) * dtype.itemsize} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if _get(obj, "__npgeneric__") is True:
        return _dtype(_get(obj, "dtype")).type(_get(obj, "data"))
    return obj


def check_structure(data: bytes, max_objects: int = MAX_OBJECTS, max_depth: int = MAX_DEPTH) -> int:
    """Count the values of one msgpack frame from its headers alone; returns the count.

    Raises :class:`ProtocolError` past ``max_objects`` values or ``max_depth`` nested containers,
    for a truncated frame or bytes after the first value. Cost: O(values), at most
    ``max_objects`` header reads, whatever the frame's size (bin and str payloads are skipped).
    """
    size, pos, objects = len(data), 0, 0
    pending = [1]  # values still to read in each open container, outermost first
    while pending:
        if pending[-1] == 0:
            pending.pop()
            continue
        pending[-1] -= 1
        objects += 1
        if objects > max_objects:
            raise ProtocolError(f"frame has more than {max_objects} msgpack values (an observation has about 40)")
        if pos >= size:
            raise ProtocolError("not a msgpack-numpy frame (truncated)")
        head = data[pos]
        pos += 1
        count = 0
        if head <= 0x7F or head >= 0xE0:
            continue
        if head <= 0x8F:
            count = 2 * (head & 0x0F)
        elif head <= 0x9F:
            count = head & 0x0F
        elif head <= 0xBF:
            pos += head & 0x1F
        elif head in _FIXED:
            pos += _FIXED[head]
        elif head in _SIZED:
            width, extra = _SIZED[head]
            pos += width + extra + int.from_bytes(data[pos:pos + width], "big")
        elif head in _CONTAINERS:
            width, per = _CONTAINERS[head]
            count = per * int.from_bytes(data[pos:pos + width], "big")
            pos += width
        else:
            raise ProtocolError(f"not a msgpack-numpy frame (invalid byte 0x{head:02x} at offset {pos - 1})")
        if count:
            if len(pending) >= max_depth:
                raise ProtocolError(f"frame nests deeper than {max_depth} levels")
            pending.append(count)
    if pos > size:
        raise ProtocolError("not a msgpack-numpy frame (truncated)")
    if pos < size:
        raise ProtocolError(f"not a msgpack-numpy frame ({size - pos} bytes after the first value)")
    return objects


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """Decode one frame; raises :class:`ProtocolError` for anything that is not valid msgpack-numpy.

    The frame's structure is checked first (:func:`check_structure`), so a hostile frame costs
    at most ``MAX_OBJECTS`` header reads and no Python objects.
    """
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError(f"frame of {len(data)} bytes exceeds the limit of {max_bytes}")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"expected a binary frame, got {type(data).__name__}")
    check_structure(bytes(data) if not isinstance(data, bytes) else data)
    try:
        return msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException, msgpack.ExtraData) as exc:
        raise ProtocolError(f"not a msgpack-numpy frame ({type(exc).__name__}: {exc})") from None


@dataclass(frozen=True)
class Observation:
    """A validated observation; see the module docstring for the fields."""

    state: np.ndarray
    episode_start: bool
    rgb: np.ndarray | None
    depth: np.ndarray | None
    intrinsics: np.ndarray | None
    depth_scale: float | None
    camera_to_base: np.ndarray | None
    episode_seed: int | None = None


def _array(obs: Mapping, key: str, shape: tuple[int | None, ...], kinds: str) -> np.ndarray:
    if key not in obs:
        raise ProtocolError(f"observation: key {key!r} missing")
    value = obs[key]
    if not isinstance(value, np.ndarray):
        value = np.asarray(value) if isinstance(value, list | tuple | int | float | np.generic) else None
    if value is None or value.dtype.kind not in kinds:
        names = "/".join(_KIND_NAMES[kind] for kind in kinds)
        raise ProtocolError(f"observation[{key!r}]: expected an array of {names}, got "
                            f"{getattr(value, 'dtype', type(obs[key]).__name__)}")
    if value.ndim != len(shape) or any(want is not None and got != want for got, want in zip(value.shape, shape)):
        want = tuple("*" if n is None else n for n in shape)
        raise ProtocolError(f"observation[{key!r}]: expected shape {want}, got {value.shape}")
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        raise ProtocolError(f"observation[{key!r}]: contains NaN or inf")
    return value


def _episode_seed(obs: Mapping) -> int | None:
    seed = obs.get("episode_seed")
    if seed is None:
        return None
    if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer) or \
            not 0 <= int(seed) <= MAX_EPISODE_SEED:
        raise ProtocolError(f"observation['episode_seed']: expected an int in 0..{MAX_EPISODE_SEED}, got {seed!r}")
    return int(seed)


def parse_observation(obs: Any, state_dim: int, needs_camera: bool) -> Observation:
    """Check keys, shapes, dtypes and finiteness of a decoded observation (``ProtocolError`` names the key)."""
    if not isinstance(obs, Mapping):
        raise ProtocolError(f"observation: expected a map, got {type(obs).__name__}")
    state = _array(obs, "state", (state_dim,), "fiu").astype(np.float64)
    start = obs.get("episode_start", False)
    if not isinstance(start, bool | np.bool_):
        raise ProtocolError(f"observation['episode_start']: expected a bool, got {type(start).__name__}")
    seed = _episode_seed(obs)
    if not needs_camera:
        return Observation(state, bool(start), None, None, None, None, None, seed)
    rgb = _array(obs, "rgb", (None, None, 3), "u")
    if rgb.dtype != np.uint8:
        raise ProtocolError(f"observation['rgb']: expected uint8, got {rgb.dtype}")
    if min(rgb.shape[:2]) < MIN_IMAGE_SIDE:
        raise ProtocolError(f"observation['rgb']: image of {rgb.shape[1]} x {rgb.shape[0]} pixels, expected at "
                            f"least {MIN_IMAGE_SIDE} x {MIN_IMAGE_SIDE}")
    depth = _array(obs, "depth", rgb.shape[:2], "u")
    intrinsics = _array(obs, "intrinsics", (4,), "fi").astype(np.float64)
    scale = float(_array(obs, "depth_scale", (), "fi"))
    if scale <= 0 or (intrinsics[:2] <= 0).any():
        raise ProtocolError("observation: depth_scale and focal lengths must be positive")
    pose = _array(obs, "camera_to_base", (4, 4), "fi").astype(np.float64)
    return Observation(state, bool(start), rgb, depth, intrinsics, scale, pose, seed)
