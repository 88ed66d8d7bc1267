"""The track store written by the ``track`` stage: per-video masks, tracks, clouds, keypoints.

Layout under ``out_dir`` (``data/tracks/`` by default)::

    index.json              {"store_version", "n_points", "videos": [entry, ...]} sorted by video id;
                            entry: video_id, bag_id, deformation, n_frames, n_valid_frames, path
    videos/<video_id>.zarr  zarr v3 group, leading axis T = frames of the ingested video
        mask            (T, H, W)      uint8   1 = bag, 0 = background; chunks of 1 frame
        tracks_2d       (T, 10, 2)     float32 pixels (u, v) of the tracked keypoints
        visible         (T, 10)        bool    tracker visibility
        keypoints_3d    (T, 10, 3)     float32 metres, base frame; NaN where not valid
        keypoints_valid (T, 10)        bool    visible and with a robust depth
        keypoint_index  (T, 10)        int32   index of the nearest cloud point (the contrastive
                                               label); -1 when invalid or off the cloud
        cloud           (T, n_pc, 3)   float32 metres, base frame; chunks of 1 frame
        cloud_rgb       (T, n_pc, 3)   uint8   colour of each cloud point; only with track.cloud_colour
        cloud_valid     (T,)           bool    enough distinct points survived filtering
        frame_valid     (T,)           bool    cloud_valid and >= track.min_valid_keypoints labels
        attrs: store_version, video_id, bag_id, deformation, n_frames, n_points, annotation_frame

Each video group is written to a temp folder and renamed into place
(:func:`dexknot.io.atomic.atomic_directory`); the index is rewritten atomically at the end.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from dexknot.core.errors import DexKnotError
from dexknot.io.atomic import atomic_directory, atomic_write_json

STORE_VERSION = 1
INDEX_FILE = "index.json"
VIDEOS_DIR = "videos"

# name -> (dtype, dimension names); the per-frame image-sized arrays are chunked by frame.
ARRAYS: dict[str, tuple[str, tuple[str, ...]]] = {
    "mask": ("uint8", ("t", "v", "u")),
    "tracks_2d": ("float32", ("t", "keypoint", "uv")),
    "visible": ("bool", ("t", "keypoint")),
    "keypoints_3d": ("float32", ("t", "keypoint", "xyz")),
    "keypoints_valid": ("bool", ("t", "keypoint")),
    "keypoint_index": ("int32", ("t", "keypoint")),
    "cloud": ("float32", ("t", "point", "xyz")),
    "cloud_valid": ("bool", ("t",)),
    "frame_valid": ("bool", ("t",)),
}
# Written only when the stage asks for them (track.cloud_colour).
OPTIONAL_ARRAYS: dict[str, tuple[str, tuple[str, ...]]] = {
    "cloud_rgb": ("uint8", ("t", "point", "rgb")),
}
PER_FRAME_CHUNKED = ("mask", "cloud", "cloud_rgb")


class TrackStoreError(DexKnotError, ValueError):
    """A track store (or one of its videos) that does not match the documented layout."""


def video_path(out_dir: str | Path, video_id: str) -> Path:
    return Path(out_dir) / VIDEOS_DIR / f"{video_id}.zarr"


def write_tracked_video(out_dir: str | Path, video_id: str, attrs: Mapping[str, Any],
                        arrays: Mapping[str, np.ndarray], compression_level: int) -> Path:
    """Write one video's arrays (see the module docstring) atomically; returns its group path.

    Raises:
        TrackStoreError: an array is missing, has the wrong dtype or disagrees on T.
    """
    missing = sorted(set(ARRAYS) - set(arrays))
    if missing:
        raise TrackStoreError(f"track store {video_id}: missing arrays {missing}")
    n = len(arrays["frame_valid"])
    target = video_path(out_dir, video_id)
    compressors = [ZstdCodec(level=compression_level)]
    with atomic_directory(target) as tmp:
        group = zarr.open_group(tmp, mode="w", zarr_format=3)
        layout = {**ARRAYS, **{k: v for k, v in OPTIONAL_ARRAYS.items() if k in arrays}}
        for name, (dtype, dims) in layout.items():
            data = np.asarray(arrays[name])
            if data.dtype != np.dtype(dtype) or data.shape[:1] != (n,) or data.ndim != len(dims):
                raise TrackStoreError(f"track store {video_id}: {name} is {data.dtype} {data.shape}, expected "
                                      f"{dtype} with {len(dims)} axes and T={n} frames")
            chunks = (1, *data.shape[1:]) if name in PER_FRAME_CHUNKED else data.shape
            group.create_array(name, data=data, chunks=chunks, compressors=compressors, dimension_names=dims)
        group.attrs.update({"store_version": STORE_VERSION, "video_id": video_id, "n_frames": n, **attrs})
    return target


def write_track_index(out_dir: str | Path, entries: Iterable[Mapping[str, Any]], n_points: int) -> None:
    """Rewrite ``index.json`` atomically, sorted by video id."""
    videos = sorted((dict(e) for e in entries), key=lambda e: e["video_id"])
    atomic_write_json(Path(out_dir) / INDEX_FILE,
                      {"store_version": STORE_VERSION, "n_points": int(n_points), "videos": videos})


def read_track_index(out_dir: str | Path) -> list[dict[str, Any]]:
    """The index entries of a track store.

    Raises:
        TrackStoreError: no index (the track stage has not run), a damaged one, or another store version.
    """
    file = Path(out_dir) / INDEX_FILE
    if not file.is_file():
        raise TrackStoreError(f"{file}: track index not found (run the track stage first: dvc repro track)")
    try:
        data = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TrackStoreError(f"{file}: damaged track index, not valid JSON ({exc}); run the track stage again "
                              "(dvc repro track)") from exc
    if not isinstance(data, dict) or data.get("store_version") != STORE_VERSION:
        version = data.get("store_version") if isinstance(data, dict) else None
        raise TrackStoreError(f"{file}: store_version {version!r}, expected {STORE_VERSION}")
    if not isinstance(data.get("videos"), list):
        raise TrackStoreError(f"{file}: videos: expected a list of entries")
    return list(data["videos"])


@dataclass
class TrackedVideo:
    """Read access to one video of the track store (arrays stay lazy zarr arrays)."""

    path: Path
    video_id: str
    bag_id: str
    deformation: str
    attrs: dict[str, Any]
    group: zarr.Group

    @classmethod
    def open(cls, path: str | Path) -> "TrackedVideo":
        path = Path(path)
        try:
            group = zarr.open_group(path, mode="r")
        except Exception as exc:  # zarr raises several types for a missing or broken group
            raise TrackStoreError(f"{path}: not a readable track group ({exc})") from exc
        attrs = dict(group.attrs)
        if attrs.get("store_version") != STORE_VERSION:
            raise TrackStoreError(f"{path}: store_version {attrs.get('store_version')!r}, expected {STORE_VERSION}")
        missing = sorted(set(ARRAYS) - set(group.array_keys()))
        if missing:
            raise TrackStoreError(f"{path}: missing arrays {missing}")
        return cls(path=path, video_id=attrs["video_id"], bag_id=attrs["bag_id"], deformation=attrs["deformation"],
                   attrs=attrs, group=group)

    @property
    def n_frames(self) -> int:
        return int(self.attrs["n_frames"])

    def __getitem__(self, name: str) -> zarr.Array:
        """One of the arrays of the module docstring, e.g. ``video["cloud"][t]``."""
        if name not in ARRAYS and name not in OPTIONAL_ARRAYS:
            raise KeyError(f"{name!r} is not a track array; expected one of {sorted({**ARRAYS, **OPTIONAL_ARRAYS})}")
        if name not in self.group:
            raise KeyError(f"{self.path}: no {name!r} array (written only with track.cloud_colour: true)")
        return self.group[name]
