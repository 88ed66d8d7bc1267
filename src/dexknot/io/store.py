"""The canonical ingested store: one zarr group per video plus an index.

Layout under ``out_dir`` (``data/ingested/`` by default)::

    index.json              {"store_version", "videos": [entry, ...]} sorted by video id
    videos/<video_id>.zarr  zarr v3 group
        rgb    (T, H, W, 3) uint8, chunks (frames_per_chunk, H, W, 3), zstd
        depth  (T, H, W)    uint16 depth units, chunks (frames_per_chunk, H, W), zstd
        gt/    optional synthetic ground truth arrays, leading axis T
        attrs: meta (meta.json content), annotations, video_id, source_path, n_frames

Each video group is written to a temp folder and renamed into place, and the
index is rewritten atomically, so an interrupted ingest leaves every earlier
video and the previous index intact.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from dexknot.io.atomic import atomic_directory, atomic_write_json
from dexknot.io.recording import (Annotations, RecordingError, RecordingMeta, parse_annotations, parse_meta)

STORE_VERSION = 1
INDEX_FILE = "index.json"
VIDEOS_DIR = "videos"


class RecordingSource(Protocol):
    """What ingest needs from any recording container (folder, RealSense file)."""

    path: Path
    video_id: str
    meta: RecordingMeta
    annotations: Annotations
    n_frames: int

    def frames(self) -> Iterator[tuple[np.ndarray, np.ndarray]]: ...

    def ground_truth(self) -> dict[str, np.ndarray] | None: ...


def video_path(out_dir: str | Path, video_id: str) -> Path:
    return Path(out_dir) / VIDEOS_DIR / f"{video_id}.zarr"


def write_video(source: RecordingSource, out_dir: str | Path, frames_per_chunk: int = 1,
                compression_level: int = 3) -> dict[str, Any]:
    """Validate every frame of ``source`` and write its zarr group atomically.

    Returns the video's index entry. A :class:`RecordingError` raised while
    frames are decoded aborts the write and leaves any earlier group intact.
    """
    intr = source.meta.intrinsics
    n, h, w = source.n_frames, intr.height, intr.width
    target = video_path(out_dir, source.video_id)
    compressors = [ZstdCodec(level=compression_level)]
    with atomic_directory(target) as tmp:
        group = zarr.open_group(tmp, mode="w", zarr_format=3)
        rgb = group.create_array("rgb", shape=(n, h, w, 3), chunks=(frames_per_chunk, h, w, 3), dtype="uint8",
                                 compressors=compressors, dimension_names=("t", "v", "u", "c"))
        depth = group.create_array("depth", shape=(n, h, w), chunks=(frames_per_chunk, h, w), dtype="uint16",
                                   compressors=compressors, dimension_names=("t", "v", "u"))
        written = 0
        # Buffer one chunk so each zarr chunk is encoded once.
        rgb_buf = np.empty((frames_per_chunk, h, w, 3), np.uint8)
        depth_buf = np.empty((frames_per_chunk, h, w), np.uint16)
        for colour, dep in source.frames():
            if written >= n:
                raise RecordingError(source.path, "frames", f"more frames than the {n} counted at open")
            rgb_buf[written % frames_per_chunk] = colour
            depth_buf[written % frames_per_chunk] = dep
            written += 1
            if written % frames_per_chunk == 0 or written == n:
                start = (written - 1) // frames_per_chunk * frames_per_chunk
                rgb[start:written] = rgb_buf[: written - start]
                depth[start:written] = depth_buf[: written - start]
        if written != n:
            raise RecordingError(source.path, "frames", f"expected {n} frames, decoded {written}")
        truth = source.ground_truth()
        if truth:
            gt = group.create_group("gt")
            for key in sorted(truth):
                gt.create_array(key, data=np.asarray(truth[key]), compressors=compressors)
        group.attrs.update({
            "store_version": STORE_VERSION,
            "video_id": source.video_id,
            "source_path": str(source.path),
            "n_frames": n,
            "meta": source.meta.to_json(),
            "annotations": source.annotations.to_json(),
        })
    return index_entry(source, has_ground_truth=bool(truth))


def index_entry(source: RecordingSource, has_ground_truth: bool) -> dict[str, Any]:
    intr = source.meta.intrinsics
    return {
        "video_id": source.video_id,
        "bag_id": source.meta.bag_id,
        "deformation": source.meta.deformation,
        "n_frames": source.n_frames,
        "width": intr.width,
        "height": intr.height,
        "fps": source.meta.fps,
        "has_ground_truth": has_ground_truth,
        "source": source.meta.source,
        "path": f"{VIDEOS_DIR}/{source.video_id}.zarr",
    }


def read_index(out_dir: str | Path) -> list[dict[str, Any]]:
    """The index entries of a store, or [] when no index exists yet."""
    file = Path(out_dir) / INDEX_FILE
    if not file.is_file():
        return []
    data = json.loads(file.read_text())
    if data.get("store_version") != STORE_VERSION:
        raise ValueError(f"{file}: store_version {data.get('store_version')!r}, expected {STORE_VERSION}")
    return list(data["videos"])


def write_index(out_dir: str | Path, entries: Iterable[Mapping[str, Any]]) -> None:
    """Rewrite the index atomically, sorted by video id."""
    videos = sorted((dict(e) for e in entries), key=lambda e: e["video_id"])
    atomic_write_json(Path(out_dir) / INDEX_FILE, {"store_version": STORE_VERSION, "videos": videos})


@dataclass
class IngestedVideo:
    """Read access to one video of the store (arrays stay lazy, zarr slices on demand)."""

    path: Path
    video_id: str
    meta: RecordingMeta
    annotations: Annotations
    rgb: zarr.Array
    depth: zarr.Array
    _group: zarr.Group

    @classmethod
    def open(cls, path: str | Path) -> "IngestedVideo":
        path = Path(path)
        group = zarr.open_group(path, mode="r")
        attrs = dict(group.attrs)
        meta = parse_meta(attrs["meta"], path)
        annotations = parse_annotations(attrs["annotations"], path, meta.intrinsics, int(attrs["n_frames"]))
        return cls(path=path, video_id=attrs["video_id"], meta=meta, annotations=annotations,
                   rgb=group["rgb"], depth=group["depth"], _group=group)

    @property
    def n_frames(self) -> int:
        return int(self.rgb.shape[0])

    def depth_metres(self, frame: int) -> np.ndarray:
        """(H, W) float32 metres, 0 where there is no return."""
        return self.depth[frame].astype(np.float32) * np.float32(self.meta.depth_scale)

    def ground_truth(self) -> dict[str, np.ndarray] | None:
        """Synthetic ground truth (metric code only), or None for real recordings."""
        if "gt" not in self._group:
            return None
        gt = self._group["gt"]
        return {key: np.asarray(gt[key][...]) for key in gt.array_keys()}
