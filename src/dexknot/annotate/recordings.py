"""The recordings being annotated: discovery, first frames, and atomic annotation writes.

A recordings folder holds folder recordings and RealSense files (the same discovery as
ingest, :func:`dexknot.io.ingest.discover_recordings`). Each recording is annotated on its
first frame (frame 0); its annotation file is ``<folder>/annotations.json`` or the
RealSense sidecar ``X.annotations.json``, in the format of
:func:`dexknot.io.recording.parse_annotations`, plus an optional ``proposal`` object
(ingest ignores it) recording how much of the encoder's proposal the person kept:

``{"encoder": str, "keypoints": [[u, v] x 10], "similarity": [10], "low_similarity": [10 bool],
"moved_px": [10], "n_moved": int, "n_accepted": int, "move_threshold_px": float}``
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from dexknot.io.atomic import atomic_write_json
from dexknot.io.ingest import discover_recordings
from dexknot.io.recording import Annotations, FolderRecording, RecordingError, RecordingMeta, parse_annotations

ANNOTATED_FRAME = 0  # the method annotates the first frame only (DESIGN.md section 1 item 1)


@dataclass(frozen=True)
class FirstFrame:
    """Frame 0 of one recording with what is needed to annotate it.

    Attributes:
        rgb: (H, W, 3) uint8; depth: (H, W) uint16 in ``meta.depth_scale`` metres per unit.
        annotations: the saved annotation, or None when the recording has none yet.
        annotation_json: the saved file's JSON object (with its ``proposal`` record), or None.
        keypoints_true: (10, 2) float64 ground-truth pixels of frame 0 (synthetic recordings
            only), else None.
    """

    video_id: str
    path: Path
    annotations_path: Path
    meta: RecordingMeta
    n_frames: int
    rgb: np.ndarray
    depth: np.ndarray
    annotations: Annotations | None
    annotation_json: dict[str, Any] | None
    keypoints_true: np.ndarray | None


def read_first_frame(path: Path, max_rotation_error: float = 1e-3) -> FirstFrame:
    """Open a folder or RealSense recording (annotated or not) and decode its frame 0."""
    if path.is_dir():
        source: Any = FolderRecording(path, max_rotation_error, require_annotations=False)
    else:
        from dexknot.io.realsense import RealSenseRecording  # pyrealsense2 only when needed

        source = RealSenseRecording(path, max_rotation_error, require_annotations=False)
    rgb, depth = next(iter(source.frames()))
    truth = source.ground_truth()
    keypoints_true = None
    if truth is not None and "keypoints_2d" in truth:
        keypoints_true = np.asarray(truth["keypoints_2d"][ANNOTATED_FRAME], np.float64)
    saved = json.loads(source.annotations_path.read_text()) if source.annotations is not None else None
    return FirstFrame(video_id=source.video_id, path=path, annotations_path=source.annotations_path,
                      meta=source.meta, n_frames=source.n_frames, rgb=rgb, depth=depth,
                      annotations=source.annotations, annotation_json=saved, keypoints_true=keypoints_true)


def effort_record(proposal: Mapping[str, Any], keypoints_xy: np.ndarray, move_threshold_px: float) -> dict[str, Any]:
    """The ``proposal`` record of a saved annotation: how far each proposed point was moved.

    Args:
        proposal: ``{"encoder", "keypoints" (10, 2) px, "similarity" (10,), "low_similarity" (10,)}``.
        keypoints_xy: (10, 2) the saved pixels.
        move_threshold_px: farther than this counts as moved.
    """
    proposed = np.asarray(proposal["keypoints"], np.float64)
    moved_px = np.linalg.norm(np.asarray(keypoints_xy, np.float64) - proposed, axis=1)
    n_moved = int(np.sum(moved_px > move_threshold_px))
    return {"encoder": str(proposal["encoder"]), "keypoints": proposed.tolist(),
            "similarity": [float(s) for s in proposal["similarity"]],
            "low_similarity": [bool(f) for f in proposal["low_similarity"]],
            "moved_px": [round(float(d), 3) for d in moved_px], "n_moved": n_moved,
            "n_accepted": len(moved_px) - n_moved, "move_threshold_px": float(move_threshold_px)}


class RecordingSet:
    """The recordings of one folder, by video id, with their first frames cached.

    Only ids found by discovery can be opened (:meth:`get` raises KeyError otherwise), so
    no request can name a file outside ``root``.
    """

    def __init__(self, root: str | Path, max_rotation_error: float = 1e-3):
        self.root = Path(root).resolve()
        self.max_rotation_error = max_rotation_error
        self.paths: dict[str, Path] = {}
        for path in discover_recordings(self.root):
            video_id = path.name if path.is_dir() else path.stem
            if video_id in self.paths:
                raise RecordingError(path, "(name)", f"video id {video_id!r} is used twice in {self.root}")
            self.paths[video_id] = path
        self._frames: dict[str, FirstFrame] = {}
        self._lock = threading.Lock()

    @property
    def ids(self) -> list[str]:
        return list(self.paths)

    def get(self, video_id: str) -> FirstFrame:
        """The first frame of ``video_id`` (read once); KeyError for an unknown id."""
        path = self.paths[video_id]
        with self._lock:
            if video_id not in self._frames:
                self._frames[video_id] = read_first_frame(path, self.max_rotation_error)
            return self._frames[video_id]

    def is_annotated(self, video_id: str) -> bool:
        if video_id in self._frames:
            return self._frames[video_id].annotations is not None
        return self.annotation_path(video_id).is_file()

    def annotation_path(self, video_id: str) -> Path:
        path = self.paths[video_id]
        if path.is_dir():
            return path / "annotations.json"
        from dexknot.io.realsense import sidecar_paths

        return sidecar_paths(path)[1]

    def effort(self) -> dict[str, Any]:
        """Totals of the saved ``proposal`` records: recordings annotated from a proposal,
        proposed points accepted and moved, mean distance of the moved ones (px)."""
        records = []
        for video_id in self.paths:
            file = self.annotation_path(video_id)
            if file.is_file():
                try:
                    record = json.loads(file.read_text()).get("proposal")
                except (json.JSONDecodeError, AttributeError):
                    continue  # a broken file shows up when the recording is opened
                if isinstance(record, dict) and "moved_px" in record:
                    records.append(record)
        moved = [d for r in records for d in r["moved_px"] if d > r["move_threshold_px"]]
        return {"n_recordings_proposed": len(records), "n_accepted": sum(r["n_accepted"] for r in records),
                "n_moved": sum(r["n_moved"] for r in records),
                "mean_moved_px": round(float(np.mean(moved)), 2) if moved else 0.0}

    def save(self, video_id: str, data: Mapping[str, Any], proposal: Mapping[str, Any] | None,
             move_threshold_px: float) -> FirstFrame:
        """Validate and write the annotation of ``video_id`` atomically; returns the updated frame.

        ``data`` is ``{"keypoints": [[u, v] x 10], "box": optional}``; the frame is always 0.
        Raises :class:`RecordingError` (file and field named) for a bad annotation; nothing
        is written then.
        """
        frame = self.get(video_id)
        document: dict[str, Any] = {"frame": ANNOTATED_FRAME, "keypoints": data.get("keypoints")}
        if data.get("box") is not None:
            document["box"] = data["box"]
        annotations = parse_annotations(document, frame.path, frame.meta.intrinsics, frame.n_frames,
                                        field=frame.annotations_path.name)
        document = annotations.to_json()
        if proposal is not None:
            document["proposal"] = effort_record(proposal, annotations.keypoints_xy, move_threshold_px)
        atomic_write_json(frame.annotations_path, document)
        updated = replace(frame, annotations=annotations, annotation_json=document)
        with self._lock:
            self._frames[video_id] = updated
        return updated
