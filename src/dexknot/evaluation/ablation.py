"""The ablation table: DVC experiments' evaluation metrics side by side (``dexknot report ablation``).

Every experiment (``dvc exp run [--queue] -n NAME -S key=value``) stores its
``reports/metrics/eval.json``; ``dvc exp show --json`` lists them with their params.
:func:`experiments_from_exp_show` walks that JSON (the workspace, each baseline commit and
the experiments of each), :func:`render_ablation` writes one row per experiment with the
params that distinguish the ablations and the method's successes/trials per state.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dexknot.core.errors import DexKnotError
from dexknot.core.labels import DEFORMATION_LABELS
from dexknot.evaluation.eval_report import ALL, SPLIT_TITLES, wilson_interval
from dexknot.io.atomic import atomic_write_bytes

EVAL_METRICS = "reports/metrics/eval.json"
# Where an ablation acts before the closed loop: identification on held-out videos, demo keypoints.
ENCODER_METRICS = "reports/metrics/encoder.json"
DEMOS_METRICS = "reports/metrics/demos.json"
# The params that define the paper's ablations, shown in the table.
ABLATION_PARAMS = ("pairs.exclude_deformations", "demos.keypoint_source", "evaluate.keypoint_source")


class AblationError(DexKnotError, RuntimeError):
    """``dvc exp show`` failed or gave no experiment with evaluation metrics."""


@dataclass(frozen=True)
class Experiment:
    """One row: a label (experiment name or short rev), its params (dotted keys), eval metrics and the
    ``train_encoder`` and ``demos`` metrics (empty when the experiment has none)."""

    label: str
    params: dict[str, Any]
    metrics: dict[str, Any]
    encoder: dict[str, Any] = field(default_factory=dict)
    demos: dict[str, Any] = field(default_factory=dict)


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


# Experiments still queued or running show their baseline's files; failed ones have no results.
UNFINISHED_STATES = ("queued", "running", "failed")


def _walk(entries: Sequence[Mapping[str, Any]]) -> Iterator[Mapping[str, Any]]:
    for entry in entries or ():
        yield entry
        for group in entry.get("experiments") or ():
            if (group.get("executor") or {}).get("state") not in UNFINISHED_STATES:
                yield from _walk(group.get("revs") or ())


def experiments_from_exp_show(shown: Sequence[Mapping[str, Any]], metrics_file: str = EVAL_METRICS) -> list[Experiment]:
    """The experiments of ``dvc exp show --json`` output that have ``metrics_file``, in listed order."""
    found = []
    for entry in _walk(shown):
        data = entry.get("data") or {}
        files = data.get("metrics") or {}
        metrics = (files.get(metrics_file) or {}).get("data")
        if not metrics or "methods" not in metrics:
            continue
        params = _flatten(((data.get("params") or {}).get("params.yaml") or {}).get("data") or {})
        rev = str(entry.get("rev", "?"))
        # Experiments always have names; an unnamed commit is a baseline (HEAD detached from its branch).
        label = entry.get("name") or (rev if rev == "workspace" else f"baseline {rev[:7]}")
        # An unchanged workspace repeats its baseline commit: one row is enough.
        if found and found[-1].label == "workspace" and (found[-1].params, found[-1].metrics) == (params, metrics):
            found.pop()
        found.append(Experiment(str(label), params, metrics, (files.get(ENCODER_METRICS) or {}).get("data") or {},
                                (files.get(DEMOS_METRICS) or {}).get("data") or {}))
    return found


def _cell(table: Mapping[str, Any], state: str) -> str:
    cell = table.get(state)
    if cell is None:
        return "–"
    low, high = wilson_interval(cell["successes"], cell["trials"])
    return f"{cell['successes']}/{cell['trials']} [{100 * low:.0f}–{100 * high:.0f}%]"


def _reach(table: Mapping[str, Any]) -> str:
    reach = (table.get(ALL) or {}).get("stage_reach")
    if not reach:
        return "–"
    return " / ".join(f"{100 * reach[stage]:.0f}" for stage in sorted(reach)) + " %"


def _keypoint_error(table: Mapping[str, Any]) -> str:
    error = (table.get(ALL) or {}).get("keypoint_error_m")
    return "–" if error is None else f"{100 * error:.1f} cm"


def _component_table(experiments: Sequence[Experiment]) -> list[str]:
    """Identification error of the encoder on its held-out videos per state, demo keypoint error (cm)."""
    rows = [e for e in experiments if e.encoder.get("held_out") or e.demos]
    if not rows:
        return []
    states = [s for s in DEFORMATION_LABELS if any(s in e.encoder.get("held_out", {}) for e in rows)] + [ALL]

    def held_out(e: Experiment, state: str) -> str:
        learned = (e.encoder.get("held_out", {}).get(state) or {}).get("learned") or {}
        return f"{learned['mean_error_cm']:.1f}" if "mean_error_cm" in learned else "–"

    def demo_error(e: Experiment) -> str:
        error = e.demos.get("keypoint_error_mean_m")
        return "–" if error is None else f"{100 * error:.1f}"

    columns = ["Experiment", *("All" if s == ALL else s for s in states), "demos keypoint error"]
    lines = ["## Where the ablations act: keypoint error (cm)", "",
             "Identification by the encoder on its held-out videos, per state (`train_encoder`), and the "
             "keypoints of the demonstrations the policy learns from, mean along the episodes (`demos`).", "",
             "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join([e.label, *(held_out(e, s) for s in states), demo_error(e)]) + " |" for e in rows]
    return lines + [""]


def render_ablation(experiments: Sequence[Experiment], method: str, deformations: Sequence[str]) -> str:
    """Markdown: per split, one row per experiment (ablation params, then ``method``'s successes per state)."""
    lines = [f"# Ablations of {method} (simulated)", ""]
    for split in ("seen", "unseen"):
        rows = [e for e in experiments if split in e.metrics["methods"].get(method, {})]
        if not rows:
            continue
        states = [s for s in deformations if any(s in e.metrics["methods"][method][split] for e in rows)] + [ALL]
        columns = ["Experiment", *ABLATION_PARAMS, *("All" if s == ALL else s for s in states),
                   "S1 / S2 / S3 / S4 reach", "keypoint error"]
        lines += [f"## {SPLIT_TITLES[split]}", "", "| " + " | ".join(columns) + " |",
                  "|" + "---|" * len(columns)]
        for e in rows:
            table = e.metrics["methods"][method][split]
            values = [json.dumps(e.params.get(key)) if isinstance(e.params.get(key), list) else str(e.params.get(key))
                      for key in ABLATION_PARAMS]
            cells = [e.label, *values, *(_cell(table, s) for s in states), _reach(table), _keypoint_error(table)]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["Successes/trials: the knot held the tug; brackets: Wilson 95% interval; reach and keypoint "
              "error (mean distance of the policy's keypoints to the simulator's) over all trials of the split. "
              "Rows: `dvc exp show` experiments with evaluation metrics.", ""]
    lines += _component_table(experiments)
    return "\n".join(lines)


def collect_ablation(out: str | Path, method: str, deformations: Sequence[str], repo: str | Path = ".",
                     rev: str | None = None) -> Path:
    """Run ``dvc exp show --json`` in ``repo`` and write the ablation table to ``out``.

    ``rev``: the baseline commit whose experiments are tabled (``dvc exp show --rev``; default HEAD).

    Raises:
        AblationError: dvc failed, or no experiment has evaluation metrics.
    """
    try:
        command = ["dvc", "exp", "show", "--json", *(["--rev", rev] if rev else [])]
        completed = subprocess.run(command, cwd=repo, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        detail = getattr(exc, "stderr", "") or str(exc)
        raise AblationError(f"dvc exp show --json failed in {repo}: {detail.strip()}") from exc
    experiments = experiments_from_exp_show(json.loads(completed.stdout))
    if not experiments:
        raise AblationError(f"no experiment in {repo} has {EVAL_METRICS}; run the evaluate stage "
                            "(dvc repro, dvc exp run) first")
    path = Path(out)
    atomic_write_bytes(path, render_ablation(experiments, method, deformations).encode("utf-8"))
    return path
