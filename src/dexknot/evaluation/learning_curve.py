"""Closed-loop learning curve: the evaluation's trials on each EMA snapshot along training (issue 18).

Validation action error says how close sampled chunks are to the demonstrated ones; it does not
say whether the policy knots. So each snapshot that ``train_policy@<method>`` exported
(``policy.train.snapshot_every_n_epochs``, listed in ``policy.snapshot_dir/<method>/snapshots.json``)
runs the evaluation's own trials (:func:`dexknot.evaluation.closed_loop.run_trials`: its loop,
``evaluate.steps``, keypoint source, seeds, safety filter) on the first ``learning_curve.bags_per_set``
seen bags in ``learning_curve.deformations``. Every snapshot sees the same start states, and the
expert (``oracle``) runs them too: its success is the ceiling the curve is read against.
Entry point :func:`run_learning_curve`; :func:`plot_learning_curve` draws
``reports/figures/policy_learning_curve.png``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dexknot.config import Params
from dexknot.evaluation.closed_loop import EvaluationError, TrialSpec, params_context, plan_trials, run_trials
from dexknot.evaluation.eval_report import METHOD_LABELS, save_figure, success_cell
from dexknot.training.train_policy import SNAPSHOT_INDEX, snapshot_name

REFERENCE = "oracle"


def read_snapshots(snapshot_dir: str | Path, method: str) -> list[dict[str, Any]]:
    """The snapshot index of ``method`` (step, epoch, path, val_action_mse), by step.

    Raises:
        EvaluationError: no index (``train_policy@<method>`` did not run, or ran without snapshots).
    """
    index = Path(snapshot_dir) / method / SNAPSHOT_INDEX
    if not index.is_file():
        raise EvaluationError(f"{index}: no snapshot index; run train_policy@{method} with "
                              "policy.train.snapshot_every_n_epochs > 0 and the method in learning_curve.methods")
    entries = json.loads(index.read_text())["snapshots"]
    if not entries:
        raise EvaluationError(f"{index}: no snapshot was written; set policy.train.snapshot_every_n_epochs > 0")
    return sorted(entries, key=lambda e: e["step"])


def curve_trials(params: Params, method: str) -> list[TrialSpec]:
    """The trials of one snapshot (or of the reference): the evaluation's plan on the seen bags with the
    curve's bags, deformations and trials."""
    curve = params.learning_curve
    protocol = dataclasses.replace(params.evaluate, methods=[method], bags_per_set=curve.bags_per_set,
                                   deformations=list(curve.deformations), trials=curve.trials)
    return [spec for spec in plan_trials(protocol) if spec.split == "seen"]


def _row(results: Sequence[Mapping[str, Any]], **keys: Any) -> dict[str, Any]:
    cell = success_cell(results)
    cell.pop("keypoint_error_m", None)
    return {**keys, **cell}


def run_learning_curve(params: Params, progress: bool = True) -> dict[str, Any]:
    """Score every snapshot of every ``learning_curve.methods`` method, and the expert on the same starts.

    Returns ``{"rows": [...], "reference": {...}, "trials_per_snapshot": n}``; a row is one snapshot:
    method, step, epoch, val_action_mse and the success cell (successes, rate, Wilson interval,
    stage reach, unstable).
    """
    curve = params.learning_curve
    if not curve.methods:
        return {"rows": [], "reference": None, "trials_per_snapshot": 0}
    ctx = params_context(params, record_rollouts=False)
    reference_specs = curve_trials(params, REFERENCE)
    if not reference_specs:
        raise EvaluationError(f"learning_curve: no seen bag has the states {curve.deformations} "
                              f"({params.evaluate.catalog}, set {params.evaluate.seen_set!r})")
    reference = _row(run_trials(reference_specs, ctx, curve.workers, progress=progress), method=REFERENCE)
    rows = []
    for method in curve.methods:
        specs = curve_trials(params, method)
        for snapshot in read_snapshots(params.policy.snapshot_dir, method):
            folder = Path(params.policy.snapshot_dir) / method / snapshot["path"]
            snapshot_ctx = dataclasses.replace(ctx, policy_paths=((method, str(folder)),))
            results = run_trials(specs, snapshot_ctx, curve.workers, progress=progress)
            rows.append(_row(results, method=method, step=snapshot["step"], epoch=snapshot["epoch"],
                             val_action_mse=snapshot["val_action_mse"]))
    return {"rows": rows, "reference": reference, "trials_per_snapshot": len(reference_specs)}


def curve_metrics(curve: Mapping[str, Any]) -> dict[str, Any]:
    """The stage's metrics file: numbers only, nested as ``curve.<method>.<snapshot>.<field>`` (DVC and MLflow
    read them); the snapshot key sorts by step. ``final_success_rate`` is each method's last snapshot."""
    by_method: dict[str, dict[str, Any]] = {}
    for row in curve["rows"]:
        numbers = {k: v for k, v in row.items() if k != "method" and v is not None}
        by_method.setdefault(row["method"], {})[snapshot_name(row["step"])] = numbers
    reference = curve.get("reference")
    return {"trials_per_snapshot": curve["trials_per_snapshot"], "curve": by_method,
            "reference": {k: v for k, v in reference.items() if k != "method"} if reference else {},
            "final_success_rate": {m: rows[max(rows)]["success_rate"] for m, rows in by_method.items()}}


def plot_learning_curve(curve: Mapping[str, Any], path: str | Path) -> None:
    """Success rate (Wilson 95 % bars) and validation action MSE against the optimiser step, per method;
    the expert's success on the same starts as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 5.6), dpi=100, sharex=True)
    reference = curve.get("reference")
    if reference is not None:
        top.axhline(reference["success_rate"], color="k", linestyle="--",
                    label=f"{METHOD_LABELS[REFERENCE]} {reference['successes']}/{reference['trials']}")
    methods = sorted({r["method"] for r in curve["rows"]})
    for method in methods:
        rows = [r for r in curve["rows"] if r["method"] == method]
        steps = [r["step"] for r in rows]
        rate = [r["success_rate"] for r in rows]
        errors = [[r["success_rate"] - r["ci95_low"] for r in rows], [r["ci95_high"] - r["success_rate"] for r in rows]]
        top.errorbar(steps, rate, yerr=errors, marker="o", capsize=3, label=METHOD_LABELS.get(method, method))
        val = [(r["step"], r["val_action_mse"]) for r in rows if r["val_action_mse"] is not None]
        if val:
            bottom.plot(*zip(*val), marker="o", label=METHOD_LABELS.get(method, method))
    top.set_ylim(-0.02, 1.02)
    top.set_ylabel("closed-loop success (knot holds the tug)")
    top.set_title(f"Learning curve: {curve.get('trials_per_snapshot', 0)} seen-bag trials per snapshot", fontsize=10)
    bottom.set_ylabel("val action MSE (rad$^2$)")
    bottom.set_xlabel("optimiser step")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    if not curve["rows"]:
        top.text(0.5, 0.5, "no snapshots scored (learning_curve.methods is empty)", ha="center",
                 transform=top.transAxes)
    fig.tight_layout()
    save_figure(fig, path)
