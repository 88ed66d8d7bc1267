"""Ingest: validate raw recordings and write the canonical store, in parallel.

A recordings folder holds any mix of
- folder recordings (a sub-folder with ``meta.json``, see :mod:`dexknot.io.recording`);
- RealSense recordings ``X.bag`` / ``X.db3`` with ``X.meta.json`` and
  ``X.annotations.json`` beside them (see :mod:`dexknot.io.realsense`).

Bad recordings either fail the run (``on_error="fail"``, every bad recording
named) or are skipped with their reason in the report (``on_error="skip"``).
Either way the run is one :class:`~dexknot.io.store.StoreTransaction`: videos
are written aside and installed with the index in one commit, only when the
run succeeds, so a failed, interrupted or killed run leaves the store as it
was. Worker processes die with the ingest process (``PR_SET_PDEATHSIG`` on
Linux, and a parent watch everywhere) and ignore Ctrl-C, which the parent
turns into an :class:`IngestError`.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dexknot.core.errors import DexKnotError
from dexknot.io.recording import FolderRecording, RecordingError
from dexknot.io.store import RecordingSource, StoreError, StoreTransaction, write_video

log = logging.getLogger(__name__)

REALSENSE_SUFFIXES = (".bag", ".db3")
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_PARENT_POLL_S = 0.5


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


def _die_with_parent(parent_pid: int) -> None:
    """Worker initializer: exit when the ingest process dies, leave Ctrl-C to it.

    Without this a worker of a ``kill -9``-ed ingest finishes its video and then
    blocks forever writing its result to a pipe nobody reads.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # discards a SIGINT pending since the start (_sigint_deferred)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(_PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _ingest_one(path: Path, target: Path, frames_per_chunk: int, compression_level: int,
                max_rotation_error: float) -> tuple[str, Any]:
    try:
        source = open_recording(path, max_rotation_error)
        return "ok", write_video(source, target.parent, frames_per_chunk, compression_level, target=target)
    except RecordingError as exc:
        return "error", {"recording": str(path), "field": exc.field, "problem": exc.problem, "message": str(exc)}
    except OSError as exc:
        # Unreadable input or a full disk: name the recording instead of a worker traceback.
        problem = f"cannot be read or written ({exc})"
        return "error", {"recording": str(path), "field": "(file)", "problem": problem,
                         "message": f"{path}: {problem}"}


def _video_id(path: Path) -> str:
    return path.stem if path.is_file() else path.name


def ingest_recordings(recordings: Sequence[Path], out_dir: str | Path, *, on_error: str = "fail",
                      workers: int = 0, frames_per_chunk: int = 1, compression_level: int = 3,
                      max_rotation_error: float = 1e-3, merge_index: bool = False,
                      progress: bool = True) -> IngestReport:
    """Ingest ``recordings`` into the store at ``out_dir``, as one transaction.

    Args:
        on_error: ``"fail"`` raises :class:`IngestError` naming every bad
            recording; ``"skip"`` leaves them out and lists them in the report.
        workers: processes; 0 = all cores.
        merge_index: keep entries of the existing index (the CLI adds one
            recording to a store); otherwise the store holds exactly this run's
            videos (the stage writes a fresh store).

    Raises:
        IngestError: bad recordings (``on_error="fail"``), none valid, a worker
            killed, Ctrl-C, or the store locked or damaged. The store is then
            unchanged.
    """
    out_dir = Path(out_dir)
    recordings = [Path(p) for p in recordings]
    ids = [_video_id(p) for p in recordings]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise IngestError(f"two recordings share the video id(s) {duplicates}; rename one of each")
    try:
        with StoreTransaction(out_dir) as txn:
            # Read first: a damaged index fails the run before any video is decoded.
            kept = txn.entries() if merge_index else []
            report = _run_workers(recordings, txn, workers, frames_per_chunk, compression_level,
                                  max_rotation_error, progress)
            for bad in report.skipped:
                log.warning("bad recording: %s", bad["message"])
            if report.skipped and on_error == "fail":
                lines = "\n  ".join(b["message"] for b in report.skipped)
                raise IngestError(f"{len(report.skipped)} of {len(recordings)} recordings are invalid "
                                  f"(set ingest.on_error=skip to leave them out; the store is unchanged):\n  {lines}")
            if not report.ingested:
                raise IngestError("every recording was invalid; nothing to ingest (the store is unchanged)")
            entries = {e["video_id"]: e for e in kept}
            entries.update({e["video_id"]: e for e in report.ingested})
            txn.commit(entries.values(), install=[e["video_id"] for e in report.ingested])
    except StoreError as exc:
        raise IngestError(str(exc)) from exc
    except KeyboardInterrupt as exc:
        raise IngestError(f"{out_dir}: ingest interrupted (Ctrl-C); the store is unchanged") from exc
    log.info("ingested %d videos, %d frames in %.1f s (%d skipped)", len(report.ingested), report.n_frames,
             report.seconds, len(report.skipped))
    return report


def _run_workers(recordings: list[Path], txn: StoreTransaction, workers: int, frames_per_chunk: int,
                 compression_level: int, max_rotation_error: float, progress: bool) -> IngestReport:
    """Write every recording's group into the transaction's staging, in worker processes."""
    n_workers = min(workers or os.cpu_count() or 1, len(recordings))
    report = IngestReport()
    start = time.perf_counter()
    results: list[tuple[str, Any]] = []
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=n_workers, mp_context=context, initializer=_die_with_parent,
                               initargs=(os.getpid(),))
    finished = False
    try:
        with _sigint_deferred():  # the workers are started here
            futures = {pool.submit(_ingest_one, p, txn.staged_path(_video_id(p)), frames_per_chunk,
                                   compression_level, max_rotation_error): p for p in recordings}
        for future in tqdm(as_completed(futures), total=len(futures), desc="ingest", unit="video",
                           disable=not progress):
            results.append(future.result())
        finished = True
    except BrokenProcessPool as exc:
        raise IngestError(f"{txn.out_dir}: an ingest worker process died (killed, or out of memory) while "
                          "decoding; the store is unchanged") from exc
    finally:
        if finished:
            pool.shutdown(wait=True)
        else:
            _stop(pool)
    report.seconds = time.perf_counter() - start
    for status, payload in results:
        (report.ingested if status == "ok" else report.skipped).append(payload)
    report.ingested.sort(key=lambda e: e["video_id"])
    report.skipped.sort(key=lambda e: e["recording"])
    return report


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold SIGINT back for the block; one that arrives meanwhile is raised when it ends.

    Processes started in the block inherit the blocked signal and throw it away when
    their initializer ignores SIGINT, so a Ctrl-C while they start up prints no
    traceback per worker. The handler covers a SIGINT that the kernel hands to
    another thread of this process (the mask is per thread).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    arrived: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: arrived.append(signum))
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if arrived:
        raise KeyboardInterrupt


def _stop(pool: ProcessPoolExecutor) -> None:
    """Shut the pool down without waiting for videos still being decoded (after an error or Ctrl-C)."""
    # The executor has no public way to stop running tasks; its processes map is the documented-by-use one.
    for process in list(getattr(pool, "_processes", {}).values()):
        if process.is_alive():
            process.terminate()
    pool.shutdown(wait=True, cancel_futures=True)
