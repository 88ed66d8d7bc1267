"""Ingest: validate raw recordings and write the canonical store, in parallel.

A recordings folder holds any mix of
- folder recordings (a sub-folder with ``meta.json``, see :mod:`dexknot.io.recording`);
- RealSense recordings ``X.bag`` / ``X.db3`` with ``X.meta.json`` and
  ``X.annotations.json`` beside them (see :mod:`dexknot.io.realsense`).

Bad recordings either fail the run (``on_error="fail"``, every bad recording
named) or are skipped with their reason in the report (``on_error="skip"``).
Either way each video is written atomically and the index only after all
videos are done, so nothing already ingested is damaged.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dexknot.core.errors import DexKnotError
from dexknot.io.recording import FolderRecording, RecordingError
from dexknot.io.store import RecordingSource, read_index, write_index, write_video

log = logging.getLogger(__name__)

REALSENSE_SUFFIXES = (".bag", ".db3")


class IngestError(DexKnotError, RuntimeError):
    """The ingest run cannot complete (no input, or bad recordings with on_error=fail)."""


@dataclass
class IngestReport:
    """What an ingest run did: index entries written and recordings skipped with reasons."""

    ingested: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def n_frames(self) -> int:
        return sum(e["n_frames"] for e in self.ingested)

    def metrics(self) -> dict[str, float | int]:
        return {
            "videos_ingested": len(self.ingested),
            "videos_skipped": len(self.skipped),
            "frames_ingested": self.n_frames,
            "frames_per_second": round(self.n_frames / self.seconds, 2) if self.seconds > 0 else 0.0,
        }

    def to_json(self) -> dict[str, Any]:
        return {"metrics": self.metrics(), "ingested": self.ingested, "skipped": self.skipped}


def discover_recordings(recordings_dir: str | Path) -> list[Path]:
    """Recording folders (with meta.json) and RealSense files, sorted by name.

    Raises:
        IngestError: when the folder is missing or holds no recording, or a
            sub-folder is not a recording (so a typo is not silently ignored).
    """
    root = Path(recordings_dir)
    if not root.is_dir():
        raise IngestError(f"{root}: recordings folder not found (set ingest.recordings_dir in params.yaml)")
    found: list[Path] = []
    for entry in sorted(root.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            if not (entry / "meta.json").is_file():
                raise IngestError(f"{entry}: not a recording folder (no meta.json); "
                                  "move it out of the recordings folder or add its meta.json")
            found.append(entry)
        elif entry.suffix.lower() in REALSENSE_SUFFIXES:
            found.append(entry)
    if not found:
        raise IngestError(f"{root}: no recordings found; expected recording folders with meta.json or "
                          "RealSense .bag/.db3 files (run the synth stage, or point ingest.recordings_dir "
                          "at your recordings)")
    return found


def open_recording(path: Path, max_rotation_error: float) -> RecordingSource:
    """Open (and validate the headers of) a folder or RealSense recording."""
    if path.is_dir():
        return FolderRecording(path, max_rotation_error)
    from dexknot.io.realsense import RealSenseRecording  # pyrealsense2 is only loaded when needed

    return RealSenseRecording(path, max_rotation_error)


def _ingest_one(path: Path, out_dir: Path, frames_per_chunk: int, compression_level: int,
                max_rotation_error: float) -> tuple[str, Any]:
    try:
        source = open_recording(path, max_rotation_error)
        return "ok", write_video(source, out_dir, frames_per_chunk, compression_level)
    except RecordingError as exc:
        return "error", {"recording": str(path), "field": exc.field, "problem": exc.problem, "message": str(exc)}


def ingest_recordings(recordings: Sequence[Path], out_dir: str | Path, *, on_error: str = "fail",
                      workers: int = 0, frames_per_chunk: int = 1, compression_level: int = 3,
                      max_rotation_error: float = 1e-3, merge_index: bool = False,
                      progress: bool = True) -> IngestReport:
    """Ingest ``recordings`` into the store at ``out_dir``.

    Args:
        on_error: ``"fail"`` raises :class:`IngestError` naming every bad
            recording; ``"skip"`` leaves them out and lists them in the report.
        workers: processes; 0 = all cores.
        merge_index: keep entries of the existing index (the CLI adds one
            recording to a store; the stage writes a fresh store).
    """
    out_dir = Path(out_dir)
    ids = [p.stem if p.is_file() else p.name for p in recordings]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise IngestError(f"two recordings share the video id(s) {duplicates}; rename one of each")
    n_workers = min(workers or os.cpu_count() or 1, len(recordings))
    report = IngestReport()
    start = time.perf_counter()
    results: list[tuple[str, Any]] = []
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=context) as pool:
        futures = [pool.submit(_ingest_one, p, out_dir, frames_per_chunk, compression_level, max_rotation_error)
                   for p in recordings]
        for future in tqdm(as_completed(futures), total=len(futures), desc="ingest", unit="video",
                           disable=not progress):
            results.append(future.result())
    report.seconds = time.perf_counter() - start
    for status, payload in results:
        (report.ingested if status == "ok" else report.skipped).append(payload)
    report.ingested.sort(key=lambda e: e["video_id"])
    report.skipped.sort(key=lambda e: e["recording"])
    for bad in report.skipped:
        log.warning("bad recording: %s", bad["message"])
    if report.skipped and on_error == "fail":
        lines = "\n  ".join(b["message"] for b in report.skipped)
        raise IngestError(f"{len(report.skipped)} of {len(recordings)} recordings are invalid "
                          f"(set ingest.on_error=skip to leave them out):\n  {lines}")
    if not report.ingested:
        raise IngestError("every recording was invalid; nothing to ingest")
    entries = {e["video_id"]: e for e in (read_index(out_dir) if merge_index else [])}
    entries.update({e["video_id"]: e for e in report.ingested})
    write_index(out_dir, entries.values())
    log.info("ingested %d videos, %d frames in %.1f s (%d skipped)", len(report.ingested), report.n_frames,
             report.seconds, len(report.skipped))
    return report
