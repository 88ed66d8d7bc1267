"""Synthetic manual-deformation recordings: every (bag, deformation, index) video in parallel.

Entry point :func:`run_synth`. Each video's randomness comes only from
``SeedSequence([seed, crc32(video_id), attempt])``, never from worker order, so outputs
are byte-identical for identical params and seed whatever the number of workers.
An unstable simulation is regenerated with the next attempt's sub-seed up to
``max_retries`` times; a video that still fails is listed under ``failed`` in the
summary (and logged), never written.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import time
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dexknot.config import KnotParams, SynthParams
from dexknot.io.atomic import atomic_write_json
from dexknot.io.recording import write_folder_recording
from dexknot.sim.catalog import BagSpec, Catalog, CatalogError, load_catalog
from dexknot.sim.manual_video import SimulationUnstable, VideoResult, simulate_video

log = logging.getLogger(__name__)

SUMMARY_FILE = "synth_summary.json"
RECORDINGS_DIR = "recordings"


@dataclass(frozen=True)
class VideoJob:
    """One video to generate: ``video_id`` like ``bag03_TF_001``."""

    video_id: str
    bag_id: str
    deformation: str
    index: int


def video_seed(seed: int, video_id: str, attempt: int) -> np.random.SeedSequence:
    """The sub-seed of one attempt of one video (independent of worker order)."""
    return np.random.SeedSequence([int(seed), zlib.crc32(video_id.encode("utf-8")), int(attempt)])


def plan_videos(params: SynthParams, catalog: Catalog) -> list[VideoJob]:
    """All videos of a run, sorted by id.

    Raises:
        CatalogError: a requested bag is not in the catalog.
    """
    bag_ids = list(params.bags) if params.bags else list(catalog.bag_ids(params.bag_set))
    jobs = []
    for bag_id in bag_ids:
        if bag_id not in catalog.bags:
            raise CatalogError(catalog.path, bag_id, "synth.bags", "bag id requested in params is not in the catalog")
        bag = catalog.bags[bag_id]
        for label in params.deformations:
            if label not in bag.deformations:
                log.info("bag %s does not allow deformation %s; skipped", bag_id, label)
                continue
            for k in range(params.videos_per_bag_deformation):
                jobs.append(VideoJob(f"{bag_id}_{label}_{k + 1:03d}", bag_id, label, k))
    return sorted(jobs, key=lambda j: j.video_id)


def simulate_with_retries(bag: BagSpec, deformation: str, params: SynthParams, seed: int, video_id: str,
                          markers: bool, knot: KnotParams | None = None) -> tuple[VideoResult | None, list[str]]:
    """Simulate a video, redrawn with the next attempt's sub-seed while unstable or not untied.

    Returns the first good result (None after ``params.max_retries`` redraws) and the reasons of
    the refused attempts.
    """
    reasons = []
    for attempt in range(params.max_retries + 1):
        try:
            return simulate_video(bag, deformation, params, video_seed(seed, video_id, attempt), markers, knot), reasons
        except SimulationUnstable as exc:
            reasons.append(f"attempt {attempt}: {exc}")
            log.warning("%s unstable (%s); regenerating with a new sub-seed", video_id, exc)
    return None, reasons


def generate_video(job: VideoJob, params: SynthParams, catalog: Catalog, seed: int, recordings_dir: Path,
                   knot: KnotParams | None = None) -> dict[str, Any]:
    """Generate and write one video with bounded retries; returns its summary entry."""
    start = time.perf_counter()
    result, reasons = simulate_with_retries(catalog.bags[job.bag_id], job.deformation, params, seed, job.video_id,
                                            params.markers, knot)
    if result is None:
        return {"video_id": job.video_id, "bag_id": job.bag_id, "deformation": job.deformation,
                "status": "failed", "attempts": params.max_retries + 1, "frames": 0, "unstable": reasons,
                "seconds": time.perf_counter() - start}
    write_folder_recording(recordings_dir / job.video_id, result.meta, result.rgb, result.depth,
                           result.annotations, result.ground_truth)
    vis = result.ground_truth["visible"]
    return {"video_id": job.video_id, "bag_id": job.bag_id, "deformation": job.deformation,
            "status": "ok", "attempts": len(reasons) + 1, "frames": int(len(result.rgb)),
            "section": result.sample.section, "max_stretch": round(result.max_stretch, 6),
            "visible_fraction": round(float(vis.mean()), 6), "unstable": reasons,
            "seconds": time.perf_counter() - start}


def _worker(args: tuple) -> dict[str, Any]:
    job, params, catalog_path, seed, recordings_dir, knot = args
    return generate_video(job, params, load_catalog(catalog_path), seed, Path(recordings_dir), knot)


def run_synth(params: SynthParams, out_dir: str | Path, seed: int, progress: bool = True,
              knot: KnotParams | None = None) -> dict[str, Any]:
    """Generate every video of ``params`` as folder recordings under ``<out_dir>/recordings/``.

    Writes ``<out_dir>/synth_summary.json`` (deterministic: no timings) and returns the summary
    plus ``timing`` (wall seconds, frames per second overall and per worker).

    Args:
        params: the ``synth`` params (catalog path is read as given, relative to the cwd).
        out_dir: output folder; its ``recordings/`` is replaced.
        seed: root seed.
        progress: show a tqdm bar.
        knot: the ``knot`` params of the untied-start and passage tests (default: schema defaults).
    Raises:
        CatalogError: bad catalog or unknown bag id.
    """
    out_dir = Path(out_dir)
    catalog = load_catalog(params.catalog)
    jobs = plan_videos(params, catalog) if params.enabled else []
    recordings_dir = out_dir / RECORDINGS_DIR
    if recordings_dir.exists():
        shutil.rmtree(recordings_dir)
    recordings_dir.mkdir(parents=True)
    workers = params.workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(jobs)))
    start = time.perf_counter()
    entries: list[dict[str, Any]] = []
    bar = tqdm(total=len(jobs), desc="synth videos", unit="video", disable=not progress)
    if workers == 1:
        for job in jobs:
            entries.append(generate_video(job, params, catalog, seed, recordings_dir, knot))
            bar.update()
    else:
        # spawn: a fresh interpreter per worker, so no GL or MuJoCo state is inherited by fork.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = [pool.submit(_worker, (job, params, catalog.path, seed, str(recordings_dir), knot))
                       for job in jobs]
            for future in as_completed(futures):
                entries.append(future.result())
                bar.update()
    bar.close()
    wall = time.perf_counter() - start
    entries.sort(key=lambda e: e["video_id"])
    seconds = [e.pop("seconds") for e in entries]
    failed = [e["video_id"] for e in entries if e["status"] != "ok"]
    for e in entries:
        if e["status"] != "ok":
            log.error("video %s failed after %d attempts: %s", e["video_id"], e["attempts"], e["unstable"])
    n_frames = int(sum(e["frames"] for e in entries))
    summary = {"seed": int(seed), "catalog": str(params.catalog), "bag_set": params.bag_set,
               "n_videos": len(entries) - len(failed), "n_frames": n_frames, "n_failed": len(failed),
               "start_rejections": sum(reason.split(": ", 1)[-1].startswith("start state not untied")
                                       for e in entries for reason in e["unstable"]),
               "failed": failed, "videos": entries}
    atomic_write_json(out_dir / SUMMARY_FILE, summary)
    summary = dict(summary)
    summary["timing"] = {"wall_seconds": wall, "workers": workers,
                         "frames_per_second": n_frames / wall if wall > 0 else 0.0,
                         "frames_per_second_per_worker": n_frames / wall / workers if wall > 0 else 0.0,
                         "video_seconds": dict(zip([e["video_id"] for e in entries], seconds))}
    return summary
