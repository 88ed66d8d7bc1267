"""The evaluation's reports: success tables with Wilson intervals, Markdown tables, plots, rollout GIF.

:func:`summarise` turns trial results (:mod:`dexknot.evaluation.closed_loop`) into the
metrics of ``reports/metrics/eval.json``::

    {"methods": {method: {split: {state | "all": {"successes", "trials", "success_rate",
      "ci95_low", "ci95_high", "stage_reach": {"S1".."S4": rate}, "unstable", "crossed_first_grasps",
      "keypoint_error_m", "keypoint_error_seen_m", "keypoint_seen_share" (DexKnot only)}}}}}

``keypoint_error_seen_m`` is the mean error of the true keypoints the head camera saw
(:func:`dexknot.perception.geometry.keypoint_visibility`) and ``keypoint_seen_share`` the share
of them it saw: the arms and hands hide about half of them along an episode.

``crossed_first_grasps`` counts the trials in which a hand's first weld took the other side's handle
(the trials' ``grasps`` logs, :func:`dexknot.sim.grasp.first_grasps`): every demonstrated plan opens
with each hand on its own handle, so it tells a policy that took the wrong rope from one that
mishandled the right one.

:func:`render_table` writes the paper's layout (methods as rows, states as columns,
``successes/trials`` with the Wilson 95% interval, the best rate of each column in bold).
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dexknot.io.atomic import atomic_write_bytes, atomic_write_figure
from dexknot.sim.grasp import GraspEvent, first_grasps
from dexknot.sim.knot_check import STAGES

Z_95 = 1.959963984540054  # standard normal quantile of 0.975 (two-sided 95%)
ALL = "all"
# Reference rows (the scripted expert on true keypoints, uniform random targets): shown, never bold.
REFERENCE_METHODS = ("oracle", "random")
METHOD_LABELS = {"dexknot": "DexKnot", "dp3": "DP3", "dp": "DP", "oracle": "Expert (oracle)", "random": "Random"}
SPLIT_TITLES = {"seen": "Seen bags (demonstration set)", "unseen": "Unseen bags (evaluation set)"}


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (Wilson 1927): ``(low, high)`` in [0, 1]; (0, 1) without trials."""
    if trials <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: successes must be in 0..{trials}, got {successes}")
    p = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z / denominator * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials))
    return max(0.0, centre - half), min(1.0, centre + half)


def _crossed_first_grasp(events: Sequence[Mapping[str, Any]]) -> bool:
    return any(g.crossed for g in first_grasps([GraspEvent(**e) for e in events]).values())


def success_cell(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Successes, rate, Wilson 95 % interval, per-stage reach, unstable and crossed-first-grasp counts (and keypoint
    error) of trials."""
    n = len(results)
    k = sum(bool(r["success"]) for r in results)
    low, high = wilson_interval(k, n)
    cell: dict[str, Any] = {"successes": k, "trials": n, "success_rate": round(k / n, 4) if n else 0.0,
                            "ci95_low": round(low, 4), "ci95_high": round(high, 4),
                            "stage_reach": {s: round(sum(bool(r["reached"][s]) for r in results) / n, 4) if n else 0.0
                                            for s in STAGES},
                            "unstable": sum(r["unstable"] is not None for r in results),
                            "crossed_first_grasps": sum(_crossed_first_grasp(r["grasps"]) for r in results)}
    for key in ("keypoint_error_m", "keypoint_error_seen_m", "keypoint_seen_share"):
        values = [r[key] for r in results if r.get(key) is not None]
        if values:
            cell[key] = round(float(np.mean(values)), 5)
    return cell


def summarise(results: Sequence[Mapping[str, Any]], methods: Sequence[str],
              deformations: Sequence[str]) -> dict[str, Any]:
    """The metrics of the evaluation (see the module docstring); states without trials are left out."""
    out: dict[str, Any] = {}
    for method in methods:
        by_split = {}
        for split in ("seen", "unseen"):
            mine = [r for r in results if r["method"] == method and r["split"] == split]
            if not mine:
                continue
            table = {label: success_cell([r for r in mine if r["deformation"] == label]) for label in deformations
                     if any(r["deformation"] == label for r in mine)}
            table[ALL] = success_cell(mine)
            by_split[split] = table
        out[method] = by_split
    return {"methods": out}


def _format_cell(cell: Mapping[str, Any] | None, best: bool) -> str:
    if cell is None:
        return "–"
    text = f"{cell['successes']}/{cell['trials']}"
    if best:
        text = f"**{text}**"
    return f"{text} [{100 * cell['ci95_low']:.0f}–{100 * cell['ci95_high']:.0f}%]"


def render_table(metrics: Mapping[str, Any], split: str, deformations: Sequence[str]) -> str:
    """Markdown table of one split: ``successes/trials [Wilson 95%]``, best rate per column in bold (ties too)."""
    methods = [m for m, splits in metrics["methods"].items() if split in splits]
    columns = [label for label in deformations
               if any(label in metrics["methods"][m][split] for m in methods)] + [ALL]
    lines = [f"## {SPLIT_TITLES.get(split, split)} (simulated)", "",
             "| Method | " + " | ".join("All" if c == ALL else c for c in columns) + " |",
             "|---|" + "---|" * len(columns)]
    compared = [m for m in methods if m not in REFERENCE_METHODS]
    best = {}
    for column in columns:
        rates = [metrics["methods"][m][split][column]["success_rate"] for m in compared
                 if column in metrics["methods"][m][split]]
        best[column] = max(rates) if rates and max(rates) > 0 else None
    for method in methods:
        table = metrics["methods"][method][split]
        cells = [_format_cell(table.get(c), method in compared and c in table and table[c]["success_rate"] == best[c])
                 for c in columns]
        lines.append(f"| {METHOD_LABELS.get(method, method)} | " + " | ".join(cells) + " |")
    lines += ["", "Successes/trials in the simulated world (success: the knot held the tug); brackets: Wilson 95% "
              "interval; bold: best rate of the column among the learned policies"
              + (" (the expert and random rows are references)" if len(compared) < len(methods) else "") + ".", ""]
    return "\n".join(lines)


def write_tables(metrics: Mapping[str, Any], deformations: Sequence[str], tables_dir: str | Path) -> list[Path]:
    """``seen.md`` and ``unseen.md`` under ``tables_dir`` (a split without trials gets none)."""
    paths = []
    for split in ("seen", "unseen"):
        if any(split in splits for splits in metrics["methods"].values()):
            path = Path(tables_dir) / f"{split}.md"
            atomic_write_bytes(path, render_table(metrics, split, deformations).encode("utf-8"))
            paths.append(path)
    return paths


def plot_rows(metrics: Mapping[str, Any]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Flat rows for DVC plots: success per (method, split, state) and stage reach per (method, split, stage)."""
    success, funnel = [], []
    for method, splits in metrics["methods"].items():
        for split, table in splits.items():
            for state, cell in table.items():
                if state != ALL:
                    success.append({"series": f"{method}/{split}", "state": state,
                                    "success_rate": cell["success_rate"]})
            for stage in STAGES:
                funnel.append({"series": f"{method}/{split}", "stage": stage,
                               "reach_rate": table[ALL]["stage_reach"][stage]})
    return success, funnel


def save_figure(fig, path: str | Path) -> None:
    """Write a matplotlib figure as PNG atomically (:func:`dexknot.io.atomic.atomic_write_figure`)."""
    atomic_write_figure(fig, path)


def plot_success(metrics: Mapping[str, Any], deformations: Sequence[str], path: str | Path) -> None:
    """PNG: success rate per state per method with Wilson 95% error bars, one panel per split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(metrics["methods"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=100, sharey=True)
    width = 0.8 / max(1, len(methods))
    for ax, split in zip(axes, ("seen", "unseen")):
        columns = list(deformations) + [ALL]
        for i, method in enumerate(methods):
            table = metrics["methods"][method].get(split, {})
            x = np.arange(len(columns)) + (i - (len(methods) - 1) / 2) * width
            rates = np.array([table[c]["success_rate"] if c in table else np.nan for c in columns])
            low = np.array([table[c]["ci95_low"] if c in table else np.nan for c in columns])
            high = np.array([table[c]["ci95_high"] if c in table else np.nan for c in columns])
            ax.bar(x, rates, width, label=METHOD_LABELS.get(method, method),
                   yerr=np.nan_to_num(np.stack([rates - low, high - rates])), capsize=2)
        ax.set_xticks(np.arange(len(columns)), ["All" if c == ALL else c for c in columns])
        ax.set_ylim(0, 1.05)
        ax.set_title(SPLIT_TITLES[split])
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("success rate (Wilson 95%)")
    axes[0].legend(fontsize=8)
    fig.suptitle("Closed-loop success in the simulated world")
    fig.tight_layout()
    save_figure(fig, path)


def plot_funnel(metrics: Mapping[str, Any], path: str | Path) -> None:
    """PNG: share of trials reaching each stage S1..S4 (all states), per method and split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for method, splits in metrics["methods"].items():
        for split, table in splits.items():
            ax.plot(STAGES, [table[ALL]["stage_reach"][s] for s in STAGES], marker="o",
                    linestyle="-" if split == "seen" else "--", label=f"{METHOD_LABELS.get(method, method)} {split}")
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("share of trials reaching the stage")
    ax.set_title("Stage reach (S1 threaded, S2/S3 hooks, S4 tightened)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def rollout_gif(results: Sequence[Mapping[str, Any]], methods: Sequence[str], path: str | Path,
                fps: float) -> bool:
    """GIF of one success and one failure per method (where there is one), tiles side by side.

    Returns False (and writes nothing) when no trial recorded frames.
    """
    import cv2
    import imageio.v3 as iio

    clips = []
    for method in methods:
        for wanted in (True, False):
            pick = next((r for r in results if r["method"] == method and r["success"] == wanted and r["frames"]),
                        None)
            if pick is not None:
                clips.append((f"{METHOD_LABELS.get(method, method)} {'ok' if wanted else 'fail'} "
                              f"{pick['bag_id']} {pick['deformation']}", pick["frames"]))
    if not clips:
        return False
    length = max(len(frames) for _, frames in clips)
    tiles = []
    for label, frames in clips:
        frames = list(frames) + [frames[-1]] * (length - len(frames))
        labelled = []
        for frame in frames:
            frame = np.ascontiguousarray(frame).copy()
            cv2.putText(frame, label, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1, cv2.LINE_AA)
            labelled.append(frame)
        tiles.append(np.stack(labelled))
    video = np.concatenate(tiles, axis=2)
    buffer = io.BytesIO()
    iio.imwrite(buffer, video, extension=".gif", duration=1000.0 / fps, loop=0)
    atomic_write_bytes(path, buffer.getvalue())
    return True
