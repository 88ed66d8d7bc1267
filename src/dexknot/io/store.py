"""The canonical ingested store: one zarr group per video plus an index.

Layout under ``out_dir`` (``data/ingested/`` by default)::

    index.json              {"store_version", "videos": [entry, ...]} sorted by video id
    videos/<video_id>.zarr  zarr v3 group
        rgb    (T, H, W, 3) uint8, chunks (frames_per_chunk, H, W, 3), zstd
        depth  (T, H, W)    uint16 depth units, chunks (frames_per_chunk, H, W), zstd
        gt/    optional synthetic ground truth arrays, leading axis T
        attrs: meta (meta.json content), annotations, video_id, source_path, n_frames

Writes are transactions (:class:`StoreTransaction`): a run writes its groups
into ``.ingest/staging/`` inside the store, and only a run that succeeds commits
them. The commit first writes ``.ingest/commit.json`` (the groups to install or
remove and the new index) atomically; that file is the commit point. The groups
are then renamed into ``videos/``, the index replaced, and ``.ingest/`` removed.
A run killed before the commit point leaves the old store (its staging is
debris, removed by the next writer); one killed after it is rolled forward by
:func:`recover_store`, which every writer and :func:`read_index` run first. So
the store is always the old one or the new one, never a mix. One writer at a
time: writers hold an exclusive ``flock`` on the store folder (released by the
kernel when a process dies, so a killed run never leaves a stale lock).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from dexknot.core.errors import DexKnotError
from dexknot.io.atomic import atomic_directory, atomic_write_json
from dexknot.io.recording import (Annotations, RecordingError, RecordingMeta, parse_annotations, parse_meta)

log = logging.getLogger(__name__)

STORE_VERSION = 1
INDEX_FILE = "index.json"
VIDEOS_DIR = "videos"
WORK_DIR = ".ingest"
"""Inside the store: a running or killed writer's staging and commit journal (absent when idle)."""
JOURNAL_FILE = "commit.json"


class StoreError(DexKnotError, RuntimeError):
    """The store cannot be read or written (damaged index, another writer, pending commit)."""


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
                compression_level: int = 3, target: str | Path | None = None) -> dict[str, Any]:
    """Validate every frame of ``source`` and write its zarr group atomically.

    ``target`` is the group's folder (default ``videos/<video_id>.zarr`` of
    ``out_dir``; ingest passes a staging path of its :class:`StoreTransaction`).
    Returns the video's index entry. A :class:`RecordingError` raised while
    frames are decoded aborts the write and leaves any earlier group intact.
    """
    intr = source.meta.intrinsics
    n, h, w = source.n_frames, intr.height, intr.width
    target = video_path(out_dir, source.video_id) if target is None else Path(target)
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
    """The index entries of a store, or [] when no index exists yet.

    When no writer holds the store, a commit left pending by a killed writer is
    completed first and its debris removed, so the entries always describe
    whole groups and the store holds nothing else.

    Raises:
        StoreError: the index is not valid JSON or not the documented layout, or
            a writer is committing right now.
    """
    out_dir = Path(out_dir)
    if _has_debris(out_dir):
        try:
            with store_lock(out_dir, wait=False):
                recover_store(out_dir)
        except StoreError as exc:
            # A writer is at work; before its commit point the store is still the old one.
            if (out_dir / WORK_DIR / JOURNAL_FILE).is_file():
                raise StoreError(f"{out_dir}: an ingest is committing to this store; read it when it is "
                                 f"done ({exc})") from exc
    return _load_index(out_dir / INDEX_FILE)


def _has_debris(out_dir: Path) -> bool:
    """A pending commit, a writer's staging, or hidden temporaries in the store or its videos/."""
    if (out_dir / WORK_DIR).exists():
        return True
    return any(entry.name.startswith(".") and entry.name.endswith((".tmp", ".old"))
               for folder in (out_dir, out_dir / VIDEOS_DIR) if folder.is_dir() for entry in folder.iterdir())


def _load_index(file: Path) -> list[dict[str, Any]]:
    if not file.is_file():
        return []
    try:
        data = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StoreError(f"{file}: damaged store index, not valid JSON ({exc}); delete the store folder and "
                         "ingest again") from exc
    if not isinstance(data, dict):
        raise StoreError(f"{file}: expected a JSON object with store_version and videos, got {type(data).__name__}")
    if data.get("store_version") != STORE_VERSION:
        raise StoreError(f"{file}: store_version {data.get('store_version')!r}, expected {STORE_VERSION}")
    videos = data.get("videos")
    if not isinstance(videos, list) or not all(isinstance(v, dict) and isinstance(v.get("video_id"), str)
                                               for v in videos):
        raise StoreError(f"{file}: videos: expected a list of entries with a video_id")
    return list(videos)


def write_index(out_dir: str | Path, entries: Iterable[Mapping[str, Any]]) -> None:
    """Rewrite the index atomically, sorted by video id."""
    atomic_write_json(Path(out_dir) / INDEX_FILE, _index_document(entries))


def _index_document(entries: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    videos = sorted((dict(e) for e in entries), key=lambda e: e["video_id"])
    return {"store_version": STORE_VERSION, "videos": videos}


# -------------------------------------------------------------- transactions


@contextlib.contextmanager
def store_lock(out_dir: str | Path, wait: bool = False) -> Iterator[None]:
    """Hold the store's writer lock (``flock`` on the store folder, created if missing).

    Raises:
        StoreError: ``wait=False`` and another process holds the lock.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(out_dir, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError as exc:
            raise StoreError(f"{out_dir}: another ingest is writing this store (it holds the lock); "
                             "wait for it to finish") from exc
        yield
    finally:
        os.close(fd)


def recover_store(out_dir: str | Path) -> None:
    """Complete a commit a killed writer left pending, and remove every writer's debris.

    Call with :func:`store_lock` held. Debris: ``.ingest/`` (staging of an
    uncommitted run, the displaced old groups of a committed one), a killed
    atomic write's ``.index.json.*.tmp``, and the ``videos/.*.tmp`` / ``.*.old``
    folders of the writers before transactions.
    """
    out_dir = Path(out_dir)
    journal = out_dir / WORK_DIR / JOURNAL_FILE
    if journal.is_file():
        try:
            plan = json.loads(journal.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            # Written atomically, so a damaged journal is not a writer's: refuse rather than guess.
            raise StoreError(f"{journal}: damaged commit journal ({exc}); the store may be half-committed, "
                             "ingest it again into a new folder") from exc
        log.warning("%s: completing the commit of an interrupted ingest", out_dir)
        _apply(out_dir, plan)
    shutil.rmtree(out_dir / WORK_DIR, ignore_errors=True)
    for folder in (out_dir, out_dir / VIDEOS_DIR):
        # ".old" first: a writer killed between its two renames left a group there and none in its place.
        entries = sorted(folder.iterdir(), key=lambda e: not e.name.endswith(".old")) if folder.is_dir() else []
        for entry in entries:
            original = folder / (entry.name[1:].split(".zarr.")[0] + ".zarr") if ".zarr." in entry.name else None
            if entry.name.endswith(".old") and original is not None and not original.exists():
                log.warning("%s: restoring %s, which a killed writer had moved aside", original, entry.name)
                os.replace(entry, original)
                continue
            if entry.name.startswith(".") and entry.name.endswith((".tmp", ".old")):
                log.warning("%s: removing debris of an interrupted write", entry)
                if entry.is_dir():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink(missing_ok=True)


def _apply(out_dir: Path, plan: Mapping[str, Any]) -> None:
    """Carry out a commit plan; every step can be repeated after a kill (roll forward)."""
    work = out_dir / WORK_DIR
    displaced = work / "old"
    displaced.mkdir(parents=True, exist_ok=True)
    for video_id in plan["install"]:
        new, target, old = work / "staging" / f"{video_id}.zarr", video_path(out_dir, video_id), \
            displaced / f"{video_id}.zarr"
        if not new.exists():
            continue  # installed before the kill
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():
            os.replace(target, old)
        os.replace(new, target)
    for video_id in plan["remove"]:
        target = video_path(out_dir, video_id)
        if target.exists():
            os.replace(target, displaced / f"{video_id}.zarr")
    atomic_write_json(out_dir / INDEX_FILE, plan["index"])
    (work / JOURNAL_FILE).unlink()


class StoreTransaction:
    """One writer's changes to a store, invisible until :meth:`commit`.

    Use as a context manager: it takes the writer lock, recovers the store
    (:func:`recover_store`), and on exit without a commit removes its staging.
    Groups are written to :meth:`staged_path` (by any process).
    """

    def __init__(self, out_dir: str | Path):
        self.out_dir = Path(out_dir)
        self.work = self.out_dir / WORK_DIR
        self._lock: contextlib.ExitStack | None = None

    def __enter__(self) -> "StoreTransaction":
        stack = contextlib.ExitStack()
        stack.enter_context(store_lock(self.out_dir))
        self._lock = stack
        try:
            recover_store(self.out_dir)
            (self.work / "staging").mkdir(parents=True)
        except BaseException:
            stack.close()
            raise
        return self

    def __exit__(self, *exc_info: object) -> None:
        try:
            shutil.rmtree(self.work, ignore_errors=True)
        finally:
            assert self._lock is not None
            self._lock.close()

    def entries(self) -> list[dict[str, Any]]:
        """The current index entries (read under the lock)."""
        return _load_index(self.out_dir / INDEX_FILE)

    def staged_path(self, video_id: str) -> Path:
        """Where a new group for ``video_id`` is written before the commit."""
        return self.work / "staging" / f"{video_id}.zarr"

    def commit(self, entries: Iterable[Mapping[str, Any]], install: Iterable[str]) -> None:
        """Make ``entries`` the index, installing the staged groups ``install``.

        Groups in ``videos/`` that the new index does not list are removed.
        """
        index = _index_document(entries)
        listed = {e["video_id"] for e in index["videos"]}
        install = sorted(install)
        missing = [v for v in install if not self.staged_path(v).is_dir()]
        if missing or not set(install) <= listed:
            raise StoreError(f"{self.out_dir}: commit of groups {missing or sorted(set(install) - listed)} "
                             "that were not staged or are not in the new index")
        videos = self.out_dir / VIDEOS_DIR
        present = sorted(p.name.removesuffix(".zarr") for p in videos.glob("*.zarr")) if videos.is_dir() else []
        absent = [v for v in listed if v not in install and not video_path(self.out_dir, v).is_dir()]
        if absent:
            raise StoreError(f"{self.out_dir}: the new index lists {absent} but they are neither staged nor stored")
        plan = {"install": install, "remove": [v for v in present if v not in listed], "index": index}
        atomic_write_json(self.work / JOURNAL_FILE, plan)  # the commit point
        _apply(self.out_dir, plan)
        shutil.rmtree(self.work, ignore_errors=True)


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
