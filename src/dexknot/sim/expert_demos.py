"""Scripted demonstrations: expert episodes per (bag, deformation), only the kept ones written.

An attempt is kept by ``expert.keep`` (:func:`keep_attempt`): ``knot``, its knot held under
the tug (success); ``completed``, its plan ran to the end with stable physics and its plan's stages
reached (:func:`expert_completed`); ``stable``, it ran to the end with stable physics. Entry point :func:`run_demos`. Each (bag, deformation) *cell* runs
expert attempts until ``expert.episodes_per_bag_deformation`` are kept or ``max_attempts_per_bag_deformation``
were made; attempt ``a`` of a cell draws everything from
``SeedSequence([seed, crc32(cell), a])``, so the kept episodes are byte-identical whatever
the number of workers and the backend (cells run in parallel on local processes or Ray,
:mod:`dexknot.core.parallel`; attempts within a cell in order). Kept
episodes are written as ``<expert.out_dir>/<bag>_<deformation>_<k>.hdf5`` in the format
of :mod:`dexknot.io.demo_episode`; rejected attempts are only counted. Probe
deformations (``probe_deformations``) are simulated without rendering to measure the
expert's success there too; nothing of them is written.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dexknot.config import ExpertParams, KnotParams, RobotParams, SynthParams
from dexknot.core.parallel import iter_tasks, n_workers
from dexknot.io.atomic import atomic_write_bytes, atomic_write_json
from dexknot.io.demo_episode import write_demo_episode
from dexknot.sim.catalog import Catalog, CatalogError, load_catalog
from dexknot.sim.episode import ExpertEpisode, run_expert_episode
from dexknot.sim.expert import PLAN_STAGES
from dexknot.sim.knot_check import STAGES

log = logging.getLogger(__name__)

# What success means in the summaries: the knot holds under the tug (dexknot.sim.knot_tug).
KNOT_CHECK = "tug"
# The expert's seed name, stage_seed(root seed, EXPERT_SEED_NAME): it predates the split of `synth` into
# `synth` and `expert` and is kept so that the same root seed gives byte-identical demonstrations.
EXPERT_SEED_NAME = "synth.demos"


@dataclass(frozen=True)
class DemoCell:
    """One (bag, deformation) cell: ``keep`` successes wanted (0 = probe only, ``attempts`` tries)."""

    bag_id: str
    deformation: str
    keep: int
    attempts: int
    render: bool

    @property
    def name(self) -> str:
        return f"{self.bag_id}_{self.deformation}"


def attempt_seed(seed: int, cell: str, attempt: int) -> np.random.SeedSequence:
    """The sub-seed of one attempt of one cell (independent of worker order)."""
    return np.random.SeedSequence([int(seed), zlib.crc32(cell.encode("utf-8")), int(attempt)])


def expert_completed(result: ExpertEpisode, plan: str) -> bool:
    """The expert's plan ran to its last step with stable physics and the staged predicates that ``plan`` passes
    reached (:data:`dexknot.sim.expert.PLAN_STAGES`: the clasp never hooks, so S1 only)."""
    reached = result.knot.reached
    return bool(result.unstable is None and all(reached[s] is not None for s in PLAN_STAGES[plan]))


def keep_attempt(result: ExpertEpisode, keep: str, plan: str) -> bool:
    """Whether an attempt is kept under ``expert.keep`` (knot, completed or stable): :func:`logged_keep`
    on the attempt's verdicts, so the summary's ``attempt_log`` says the same."""
    return logged_keep({"success": result.episode.meta.success, "completed": expert_completed(result, plan),
                        "unstable": result.unstable}, keep)


def logged_keep(attempt: dict[str, Any], keep: str) -> bool:
    """Whether an attempt with these verdicts (an entry of a cell's ``attempt_log``: ``success``,
    ``completed``, ``unstable``) is kept under ``expert.keep``."""
    if keep == "knot":
        return bool(attempt["success"])
    if keep == "completed":
        return bool(attempt["completed"])
    return attempt["unstable"] is None


def plan_cells(expert: ExpertParams, catalog: Catalog) -> list[DemoCell]:
    """Kept cells (demonstration deformations) then probe cells, sorted by name.

    Raises:
        CatalogError: a requested bag is not in the catalog.
    """
    demos = expert
    bag_ids = list(demos.bags) if demos.bags else list(catalog.bag_ids(demos.bag_set))
    cells = []
    for bag_id in bag_ids:
        if bag_id not in catalog.bags:
            raise CatalogError(catalog.path, bag_id, "expert.bags", "bag id requested in params is not in the catalog")
        allowed = catalog.bags[bag_id].deformations
        for label in demos.deformations:
            if label in allowed:
                cells.append(DemoCell(bag_id, label, demos.episodes_per_bag_deformation,
                                      demos.max_attempts_per_bag_deformation, demos.render))
        if demos.probe_episodes > 0:
            for label in demos.probe_deformations:
                if label in allowed and label not in demos.deformations:
                    cells.append(DemoCell(bag_id, label, 0, demos.probe_episodes, False))
    return sorted(cells, key=lambda c: (c.keep == 0, c.name))


def run_cell(cell: DemoCell, synth: SynthParams, expert: ExpertParams, robot: RobotParams, knot: KnotParams, catalog: Catalog,
             seed: int, demos_dir: Path) -> dict[str, Any]:
    """Run one cell's attempts, write its kept episodes; returns its summary entry."""
    bag = catalog.bags[cell.bag_id]
    kept, attempts, unstable, start_rejections, completions = [], [], 0, 0, 0
    stage_counts = {s: 0 for s in STAGES}
    start = time.perf_counter()
    for attempt in range(cell.attempts):
        if cell.keep and len(kept) >= cell.keep:
            break
        # Physics never reads the camera, so an attempt is simulated without rendering and
        # only a kept success is simulated again with the camera (about 8x cheaper per rejected
        # attempt; the replay is bitwise identical, which is checked).
        result = run_expert_episode(bag, cell.deformation, synth, expert, robot, knot,
                                    attempt_seed(seed, cell.name, attempt), render=False)
        if keep_attempt(result, expert.keep, expert.script.plan) and cell.keep and cell.render:
            rendered = run_expert_episode(bag, cell.deformation, synth, expert, robot, knot,
                                          attempt_seed(seed, cell.name, attempt), render=True)
            if not np.array_equal(rendered.episode.qpos, result.episode.qpos):
                raise RuntimeError(f"{cell.name} attempt {attempt}: the rendered replay diverged from the "
                                   "simulation (physics must not depend on rendering)")
            result = rendered
        unstable += result.unstable is not None
        start_rejections += result.start_rejections
        for stage in STAGES:
            stage_counts[stage] += result.knot.reached[stage] is not None
        success = bool(result.episode.meta.success)
        completed = expert_completed(result, expert.script.plan)
        keep = keep_attempt(result, expert.keep, expert.script.plan)
        completions += completed
        attempts.append({"attempt": attempt, "success": success, "completed": completed, "stage_reached": result.knot.stage_reached,
                         "knot_step": result.knot.reached["S4"], "unstable": result.unstable,
                         "max_stretch": round(result.knot.max_stretch, 4), "tug": result.knot.tug,
                         "start_rejections": result.start_rejections})
        if keep and cell.keep:
            name = f"{cell.name}_{len(kept):03d}.hdf5"
            write_demo_episode(demos_dir / name, result.episode)
            kept.append(name)
        _log_attempt(cell, len(attempts), len(kept), time.perf_counter() - start)
    n = len(attempts)
    successes = sum(a["success"] for a in attempts)
    return {"cell": cell.name, "bag_id": cell.bag_id, "deformation": cell.deformation, "kept": kept,
            "probe": cell.keep == 0, "attempts": n, "successes": successes, "rejected": n - len(kept) if cell.keep else n,
            "success_rate": round(successes / n, 4) if n else 0.0, "unstable": unstable,
            "start_rejections": start_rejections, "completed": completions,
            "stage_reached": {s: stage_counts[s] for s in STAGES}, "attempt_log": attempts,
            "seconds": time.perf_counter() - start}


def _log_attempt(cell: DemoCell, done: int, kept: int, seconds: float) -> None:
    """One progress line per attempt: a cell of the data-scaling expert runs for half an hour."""
    rate = seconds / done
    wanted = f"kept {kept} of {cell.keep}" if cell.keep else "probe"
    log.info("expert %s: attempt %d of at most %d, %s, %.1f s per attempt, at most %.1f min left",
             cell.name, done, cell.attempts, wanted, rate, rate * (cell.attempts - done) / 60)


def run_cell_files(cell: DemoCell, synth: SynthParams, expert: ExpertParams, robot: RobotParams, knot: KnotParams,
                   catalog_path: str, seed: int) -> tuple[dict[str, Any], dict[str, bytes]]:
    """:func:`run_cell` in a worker: its summary entry and its kept episodes as ``{file name: bytes}``.

    The episodes travel back to the caller, which writes them: a Ray worker on another node
    does not write into this machine's ``expert.out_dir``.
    """
    with tempfile.TemporaryDirectory(prefix=f"dexknot-{cell.name}-") as tmp:
        entry = run_cell(cell, synth, expert, robot, knot, load_catalog(catalog_path), seed, Path(tmp))
        return entry, {name: (Path(tmp) / name).read_bytes() for name in entry["kept"]}


def run_demos(synth: SynthParams, expert: ExpertParams, robot: RobotParams, knot: KnotParams, seed: int,
              progress: bool = True) -> dict[str, Any]:
    """Generate the demonstrations in ``expert.out_dir`` (replaced) and a summary.

    Writes ``expert.summary`` (deterministic) and returns it with ``timing``. The world (bags,
    physics, camera) is ``synth``'s: the expert demonstrates in the world the videos show.

    Raises:
        CatalogError: bad catalog or unknown bag id.
    """
    catalog = load_catalog(synth.catalog)
    cells = plan_cells(expert, catalog) if expert.enabled else []
    demos_dir = Path(expert.out_dir)
    if demos_dir.exists():
        shutil.rmtree(demos_dir)
    demos_dir.mkdir(parents=True)
    workers = n_workers(expert.workers, len(cells))
    start = time.perf_counter()
    jobs = [(cell, synth, expert, robot, knot, str(catalog.path), seed) for cell in cells]
    entries = []
    # Written as each cell finishes: a run's episodes are never all in memory at once.
    for _, (entry, files) in iter_tasks(run_cell_files, jobs, workers=expert.workers, ray_address=expert.ray_address,
                                        desc="expert cells", unit="cell", progress=progress):
        for name, data in files.items():
            atomic_write_bytes(demos_dir / name, data)
        entries.append(entry)
    wall = time.perf_counter() - start
    entries.sort(key=lambda e: (e["probe"], e["cell"]))
    seconds = {e["cell"]: e.pop("seconds") for e in entries}
    kept = [name for e in entries for name in e["kept"]]
    summary = {"seed": int(seed), "knot_check": KNOT_CHECK, "keep": expert.keep, "plan": expert.script.plan,
               "steps": expert.steps, "length_margin": expert.length_margin, "episodes": kept, "n_episodes": len(kept),
               "n_rejected": sum(e["rejected"] for e in entries if not e["probe"]), "cells": entries}
    atomic_write_json(expert.summary, summary)
    n_attempts = sum(e["attempts"] for e in entries)
    summary = dict(summary)
    summary["timing"] = {"wall_seconds": wall, "workers": workers, "attempts": n_attempts,
                         "seconds_per_attempt": wall * workers / n_attempts if n_attempts else 0.0,
                         "cell_seconds": seconds}
    return summary


def success_table(summary: dict[str, Any]) -> dict[str, Any]:
    """The expert's success per deformation and per bag (for ``reports/metrics/expert.json``)."""
    by_deformation: dict[str, dict[str, int]] = {}
    by_bag: dict[str, dict[str, int]] = {}
    for e in summary["cells"]:
        for table, key in ((by_deformation, e["deformation"]), (by_bag, e["bag_id"])):
            row = table.setdefault(key, {"attempts": 0, "successes": 0, "completed": 0})
            row["attempts"] += e["attempts"]
            row["successes"] += e["successes"]
            row["completed"] += e["completed"]
    for table in (by_deformation, by_bag):
        for row in table.values():
            row["success_rate"] = round(row["successes"] / row["attempts"], 4) if row["attempts"] else 0.0
            row["completion_rate"] = round(row["completed"] / row["attempts"], 4) if row["attempts"] else 0.0
    cells = {e["cell"]: {"attempts": e["attempts"], "successes": e["successes"], "success_rate": e["success_rate"],
                         "completed": e["completed"], "unstable": e["unstable"],
                         "start_rejections": e["start_rejections"], "stage_reached": e["stage_reached"], "probe": e["probe"]}
             for e in summary["cells"]}
    steps = sorted(a["knot_step"] for e in summary["cells"] for a in e["attempt_log"] if a["knot_step"] is not None)
    completion: dict[str, Any] = {"n": len(steps), "steps": summary["steps"]}
    if steps:
        p95 = float(np.percentile(steps, 95))
        # Issue 17's rule for the episode length: the 95th percentile of the step the knot first held, plus a margin.
        completion.update(median=float(np.median(steps)), p95=p95, max=int(steps[-1]),
                          suggested_steps=int(np.ceil(p95 * (1.0 + summary["length_margin"]))))
        if completion["suggested_steps"] > summary["steps"]:
            log.warning("the expert's knots held first at step %.0f (95th percentile): episodes of %d steps are "
                        "short of the %d that expert.length_margin asks for", p95, summary["steps"],
                        completion["suggested_steps"])
    return {"knot_check": summary["knot_check"], "keep": summary["keep"], "plan": summary["plan"],
            "episodes_kept": summary["n_episodes"],
            "episodes_rejected": summary["n_rejected"],
            "start_rejections": sum(e["start_rejections"] for e in summary["cells"]),
            "knot_step": completion, "by_deformation": by_deformation, "by_bag": by_bag, "cells": cells}
