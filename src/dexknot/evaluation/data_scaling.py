"""One policy's success against the number of demonstrations (``dexknot data-scaling``; issue 18 item 5).

The simulator can demonstrate more than a lab can record. For each level of
``data_scaling.episodes_per_cell`` (demonstrations kept per (bag, deformation) cell):

1. **Demonstrations.** The expert runs once, with the largest level and its attempt budget
   (``ceil(attempts_per_episode x level)`` per cell), into ``work_dir/expert/``. Attempt ``a`` of a
   cell is seeded by (root seed, cell, ``a``) alone (:mod:`dexknot.sim.expert_demos`), so a level's
   set is exactly what the ``expert`` stage keeps with that level and budget: the levels nest, and
   the one equal to ``expert``'s own is the pipeline's demonstration set. A level's episodes are
   linked into ``work_dir/<method>_<n>/episodes/``.
2. **Replay store** through the ``demos`` stage's code (``demos.keypoint_source``, its guard, seed).
3. **Policy** through ``train_policy@<method>``'s code: ``policy.train.epochs``, or with
   ``equal_steps`` the epochs scaled down by the demonstrations so every level trains about the
   smallest level's gradient steps.
4. **Success** on the learning curve's trials (the seen bags, ``learning_curve.deformations`` and
   ``trials``; the evaluation's loop, keypoint source, seeds and safety filter), the expert on the same
   starts as the ceiling.

Writes ``data_scaling.metrics``, ``data_scaling.table`` and ``data_scaling.figure``. A rerun with the
same world and expert reuses ``work_dir/expert/``; an interrupted training resumes from its checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dexknot.config import DataScalingParams, ExpertParams, Params, to_container
from dexknot.core.fingerprint import content_fingerprint
from dexknot.core.seeds import stage_seed
from dexknot.evaluation.closed_loop import EvaluationError, params_context, run_trials
from dexknot.evaluation.eval_report import METHOD_LABELS, save_figure, success_cell
from dexknot.evaluation.learning_curve import REFERENCE, curve_trials
from dexknot.io.atomic import atomic_write_bytes, atomic_write_json
from dexknot.policy.demo_preprocess import preprocess_demos
from dexknot.sim.expert_demos import EXPERT_SEED_NAME, logged_keep, run_demos
from dexknot.training.train_policy import train_policy

log = logging.getLogger(__name__)

FINGERPRINT = "fingerprint.json"


def level_attempts(cfg: DataScalingParams, level: int) -> int:
    """The expert's attempt budget per cell for ``level`` kept demonstrations per cell."""
    return math.ceil(cfg.attempts_per_episode * level - 1e-9)


def scaled_expert(params: Params) -> ExpertParams:
    """``params.expert`` at the largest level and its budget, probes off, writing into ``work_dir/expert/``."""
    cfg = params.data_scaling
    top = cfg.episodes_per_cell[-1]
    folder = Path(cfg.work_dir) / "expert"
    return dataclasses.replace(params.expert, enabled=True, episodes_per_bag_deformation=top,
                               max_attempts_per_bag_deformation=level_attempts(cfg, top), probe_episodes=0,
                               workers=cfg.workers, out_dir=str(folder / "episodes"),
                               summary=str(folder / "summary.json"))


def _expert_fingerprint(params: Params, expert: ExpertParams, seed: int) -> str:
    content = {"synth": to_container(params.synth), "expert": dataclasses.asdict(expert),
               "robot": to_container(params.robot), "knot": to_container(params.knot), "seed": seed}
    for key in ("workers", "ray_address"):  # how the attempts are spread, not what they are
        content["expert"].pop(key)
    return content_fingerprint(content)


def expert_demonstrations(params: Params, expert: ExpertParams, progress: bool = True) -> dict[str, Any]:
    """The summary of ``expert`` (:func:`scaled_expert`), run or reused.

    Reused when ``work_dir/expert/fingerprint.json`` matches this world, robot, knot check, expert
    and seed and every kept episode is on disk; otherwise run (``expert``'s code and seed).
    """
    seed = stage_seed(params.seed, EXPERT_SEED_NAME)
    fingerprint_path = Path(expert.out_dir).parent / FINGERPRINT
    fingerprint = _expert_fingerprint(params, expert, seed)
    summary_path = Path(expert.summary)
    if fingerprint_path.is_file() and summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        stored = json.loads(fingerprint_path.read_text()).get("fingerprint")
        if stored == fingerprint and all((Path(expert.out_dir) / n).is_file() for n in summary["episodes"]):
            log.info("data scaling: reusing the expert's %d episodes in %s", summary["n_episodes"], expert.out_dir)
            return summary
    fingerprint_path.unlink(missing_ok=True)
    log.info("data scaling: the expert demonstrates up to %d per cell in at most %d attempts per cell",
             expert.episodes_per_bag_deformation, expert.max_attempts_per_bag_deformation)
    summary = run_demos(params.synth, expert, params.robot, params.knot, seed=seed, progress=progress)
    summary.pop("timing")
    atomic_write_json(fingerprint_path, {"fingerprint": fingerprint})
    return summary


def level_episodes(summary: Mapping[str, Any], level: int, attempts: int) -> list[str]:
    """The episode files the ``expert`` stage keeps with ``level`` per cell and ``attempts`` per cell:
    in every demonstrated cell, the first ``level`` kept among its first ``attempts`` attempts."""
    names = []
    for cell in summary["cells"]:
        if cell["probe"]:
            continue
        kept_attempts = [a["attempt"] for a in cell["attempt_log"] if logged_keep(a, summary["keep"])]
        if len(kept_attempts) != len(cell["kept"]):
            raise EvaluationError(f"{cell['cell']}: {len(cell['kept'])} kept episodes but {len(kept_attempts)} "
                                  f"attempts pass expert.keep={summary['keep']!r} in the expert's summary")
        chosen = [name for name, a in zip(cell["kept"], kept_attempts) if a < attempts]
        names.extend(chosen[:level])
    return names


def link_episodes(names: Sequence[str], source: Path, folder: Path) -> Path:
    """``folder`` remade with one symbolic link per episode of ``source``."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for name in names:
        os.symlink((source / name).resolve(), folder / name)
    return folder


def level_params(params: Params, folder: Path, epochs: int) -> Params:
    """``params`` with the demos stage's and the policy's outputs of one level in ``folder``."""
    demos = dataclasses.replace(params.demos, demos_dir=str(folder / "episodes"), out_dir=str(folder / "replay"),
                                report=str(folder / "demos.json"), figures_dir=str(folder))
    policy = params.policy
    policy = dataclasses.replace(policy, train=dataclasses.replace(policy.train, epochs=epochs,
                                                                   checkpoint_dir=str(folder / "checkpoints")),
                                 out_dir=str(folder / "policy"), snapshot_dir=str(folder / "snapshots"),
                                 metrics_dir=str(folder), figures_dir=str(folder))
    return dataclasses.replace(params, demos=demos, policy=policy)


def level_epochs(params: Params, demonstrations: int, smallest: int) -> int:
    """``policy.train.epochs``, or with ``equal_steps`` scaled by ``smallest / demonstrations`` (at least 1)."""
    epochs = params.policy.train.epochs
    if not params.data_scaling.equal_steps or demonstrations <= 0:
        return epochs
    return max(1, round(epochs * smallest / demonstrations))


def train_level(params: Params, expert: ExpertParams, summary: Mapping[str, Any], level: int, smallest: int,
                progress: bool = True) -> tuple[Params, dict[str, Any]]:
    """Link ``expert``'s episodes of one level, preprocess and train them; returns the level's params and its
    row (without success)."""
    cfg = params.data_scaling
    attempts = level_attempts(cfg, level)
    names = level_episodes(summary, level, attempts)
    if not names:
        raise EvaluationError(f"data_scaling: the expert kept no demonstration at {level} per cell in "
                              f"{attempts} attempts; see {expert.summary}")
    folder = Path(cfg.work_dir) / f"{cfg.method}_{len(names)}"
    epochs = level_epochs(params, len(names), smallest)
    run = level_params(params, folder, epochs)
    link_episodes(names, Path(expert.out_dir), Path(run.demos.demos_dir))
    start = time.perf_counter()
    report = preprocess_demos(run.demos, params.track.tracker, params.track.keypoints, stage_seed(params.seed, "demos"),
                              params.robot, progress, similarity_threshold=params.encoder.similarity_threshold)
    atomic_write_json(run.demos.report, report)
    preprocess_seconds = time.perf_counter() - start
    metrics = train_policy(run.policy, cfg.method, run.demos.out_dir,
                           stage_seed(params.seed, f"train_policy@{cfg.method}"), progress=progress,
                           resolved={"policy": to_container(run.policy), "data_scaling.level": level},
                           robot=params.robot)
    error = report["keypoint_error"].get("mean_m")
    row = {"episodes_per_cell": level, "max_attempts_per_cell": attempts, "demonstrations": len(names),
           "val_episodes": report["stats"]["val_episodes"], "epochs": epochs, "steps": metrics["global_step"],
           "train_windows": metrics["train_windows"], "train_seconds": round(metrics["train_seconds"], 1),
           "preprocess_seconds": round(preprocess_seconds, 1), "val_action_mse": metrics.get("val_action_mse"),
           "demo_keypoint_error_m": error,
           "val_pinch_error_m": metrics.get("pinch_val", {}).get("mean_m")}
    log.info("data scaling: %d demonstrations (%d per cell), %d epochs, %d steps, %.0f s training, val MSE %s",
             len(names), level, epochs, metrics["global_step"], metrics["train_seconds"], metrics.get("val_action_mse"))
    return run, row


def run_data_scaling(params: Params, progress: bool = True) -> dict[str, Any]:
    """Every level of ``data_scaling.episodes_per_cell`` (see the module docstring); returns the metrics."""
    cfg = params.data_scaling
    method = cfg.method  # trained here at every level: the pipeline's own trained_methods need not name it
    start = time.perf_counter()
    expert = scaled_expert(params)
    summary = expert_demonstrations(params, expert, progress)
    expert_seconds = time.perf_counter() - start
    ctx = params_context(params, record_rollouts=False)
    reference_specs = curve_trials(params, REFERENCE)
    if not reference_specs:
        raise EvaluationError(f"data_scaling: no seen bag has the states {params.learning_curve.deformations} "
                              f"({params.evaluate.catalog}, set {params.evaluate.seen_set!r})")
    reference = success_cell(run_trials(reference_specs, ctx, cfg.workers, progress=progress))
    specs = curve_trials(params, method)
    smallest = len(level_episodes(summary, cfg.episodes_per_cell[0], level_attempts(cfg, cfg.episodes_per_cell[0])))
    rows = []
    for level in cfg.episodes_per_cell:
        run, row = train_level(params, expert, summary, level, smallest, progress)
        policy = str(Path(run.policy.out_dir) / method)
        results = run_trials(specs, dataclasses.replace(ctx, policy_paths=((method, policy),)), cfg.workers,
                             progress=progress)
        cell = success_cell(results)
        row.update(cell, of_expert=round(cell["success_rate"] / reference["success_rate"], 4)
                   if reference["success_rate"] else None)
        rows.append(row)
        log.info("data scaling: %d demonstrations: %d of %d trials (the expert %d)", row["demonstrations"],
                 cell["successes"], cell["trials"], reference["successes"])
    result = {"method": method, "keypoint_source": {"demos": params.demos.keypoint_source,
                                                    "evaluate": params.evaluate.keypoint_source},
              "equal_steps": cfg.equal_steps, "trials_per_level": len(specs), "levels": rows,
              "reference": {"method": REFERENCE, **reference},
              "expert": {"attempts": sum(c["attempts"] for c in summary["cells"]), "kept": summary["n_episodes"],
                         "seconds": round(expert_seconds, 1)}}
    atomic_write_json(cfg.metrics, result)
    atomic_write_bytes(cfg.table, render_scaling_table(result).encode())
    plot_data_scaling(result, cfg.figure)
    return result


def _rate(cell: Mapping[str, Any]) -> str:
    return (f"{cell['successes']}/{cell['trials']} ({100 * cell['success_rate']:.0f} %, "
            f"{100 * cell['ci95_low']:.0f}-{100 * cell['ci95_high']:.0f})")


def render_scaling_table(result: Mapping[str, Any]) -> str:
    """The Markdown table: one row per level, the expert's row on the same starts last."""
    label = METHOD_LABELS.get(result["method"], result["method"])
    sources = result["keypoint_source"]
    lines = [f"# {label}: success against the number of demonstrations", "",
             f"{result['trials_per_level']} trials per level on the seen bags (the learning curve's starts); "
             f"keypoints: demonstrations `{sources['demos']}`, trials `{sources['evaluate']}`; "
             f"{'about equal gradient steps' if result['equal_steps'] else 'equal epochs'} per level. "
             "Success: the knot holds the tug (Wilson 95 % interval). Val pinch error: open loop on the held-out "
             "demonstrations, the policy's pinch against the demonstrated one where the hand closes "
             "(`dexknot.training.pinch_reading`).", "",
             "| demonstrations | per cell | epochs | steps | val action MSE | val pinch error | success | of the expert "
             "| S1 reached | unstable |", "|---|---|---|---|---|---|---|---|---|---|"]
    for row in result["levels"]:
        mse = "-" if row["val_action_mse"] is None else f"{row['val_action_mse']:.4f}"
        pinch = "-" if row.get("val_pinch_error_m") is None else f"{100 * row['val_pinch_error_m']:.1f} cm"
        share = "-" if row["of_expert"] is None else f"{100 * row['of_expert']:.0f} %"
        lines.append(f"| {row['demonstrations']} | {row['episodes_per_cell']} | {row['epochs']} | {row['steps']} | "
                     f"{mse} | {pinch} | {_rate(row)} | {share} | {100 * row['stage_reach']['S1']:.0f} % | "
                     f"{row['unstable']} |")
    reference = result["reference"]
    lines.append(f"| expert (ceiling) | | | | | | {_rate(reference)} | | {100 * reference['stage_reach']['S1']:.0f} % | "
                 f"{reference['unstable']} |")
    return "\n".join(lines) + "\n"


def plot_data_scaling(result: Mapping[str, Any], path: str | Path) -> None:
    """Success (Wilson 95 % bars) against demonstrations, the expert's success on the same starts dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    reference = result["reference"]
    ax.axhline(reference["success_rate"], color="k", linestyle="--",
               label=f"{METHOD_LABELS[REFERENCE]} {reference['successes']}/{reference['trials']}")
    rows = result["levels"]
    x = [r["demonstrations"] for r in rows]
    rate = [r["success_rate"] for r in rows]
    bars = [[r["success_rate"] - r["ci95_low"] for r in rows], [r["ci95_high"] - r["success_rate"] for r in rows]]
    ax.errorbar(x, rate, yerr=bars, marker="o", capsize=3, label=METHOD_LABELS.get(result["method"], result["method"]))
    ax.set_xscale("log")
    ax.set_xticks(x, [str(n) for n in x])
    ax.minorticks_off()
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("demonstrations")
    ax.set_ylabel("closed-loop success (knot holds the tug)")
    ax.set_title(f"Data scaling: {result['trials_per_level']} seen-bag trials per level", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
