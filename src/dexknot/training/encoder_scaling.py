"""The correspondence encoder's data-scaling curve (``dexknot encoder-scaling``; issue 19 item 4).

For each pair keep probability of ``encoder_scaling.p_m`` the ``pairs`` and ``train_encoder``
stages' own code runs on the same track store (same seeds, same held-out videos, same
reference), into ``encoder_scaling.work_dir/p_m_<rate>/``. Each encoder is then measured

- on the stage's held-out videos (the stage's report: mean 3-D identification error), and
- on the robot's scenes, where the policy needs it: the first frame of every episode of
  ``encoder_scaling.demos_dir`` with ground truth (identified exactly as the ``demos`` stage
  does: its identification cloud, robot self-filter and seed), and ``along_episodes`` of them
  followed along their length with ``demos.keypoint_source`` and ``demos.guard``.

Writes ``encoder_scaling.metrics`` (one row per rate: training pairs, seconds, errors, the
validation error after every epoch) and ``encoder_scaling.figure``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from dexknot.config import Params
from dexknot.core.seeds import stage_seed
from dexknot.correspondence.bundle import EncoderBundle, load_bundle
from dexknot.correspondence.pairs_stage import run_pairs
from dexknot.io.atomic import atomic_write_figure, atomic_write_json
from dexknot.io.demo_episode import DemoEpisodeFile
from dexknot.perception.online_keypoints import Camera, OnlineKeypoints
from dexknot.policy.demo_preprocess import discover_episodes, episode_inputs, identify_rng
from dexknot.training.encoder_stage import run_train_encoder

log = logging.getLogger(__name__)


def rate_params(params: Params, p_m: float) -> Params:
    """``params`` with the pairs and the encoder's outputs of one rate in its own work folder."""
    folder = Path(params.encoder_scaling.work_dir) / f"p_m_{p_m:g}"
    enc = params.encoder
    return dataclasses.replace(
        params, pairs=dataclasses.replace(params.pairs, p_m=p_m, out_dir=str(folder / "pairs")),
        encoder=dataclasses.replace(enc, out_dir=str(folder / "encoder"), checkpoint_dir=str(folder / "checkpoints"),
                                    report=str(folder / "encoder.json"), figures_dir=str(folder / "figures"),
                                    metrics=str(folder / "metrics.json")))


def robot_scene_error(params: Params, bundle: EncoderBundle, episodes: list[Path], along: set[str]) -> dict[str, Any]:
    """Keypoint error (m) of ``bundle`` on robot episodes with ground truth, as the demos stage finds them.

    Returns ``first_frame_mean_m`` over ``episodes`` and, over the episodes named in ``along``
    (followed step by step), ``along_mean_m``, ``along_median_m``, ``along_within_5cm`` and
    ``along_stale_share``; ``None`` values when there is nothing to measure.
    """
    demos = params.demos
    inputs = episode_inputs(demos, params.track.tracker, params.track.keypoints, stage_seed(params.seed, "demos"),
                            params.robot, similarity_threshold=params.encoder.similarity_threshold)
    settings = inputs.keypoint_settings()
    first, errors, valid = [], [], []
    for path in episodes:
        with DemoEpisodeFile(path, limit_tolerance=demos.limit_tolerance) as episode:
            truth = episode.keypoints_3d_gt
            meta = episode.meta
            online = OnlineKeypoints(bundle, Camera(meta.intrinsics, meta.depth_scale,
                                                    np.asarray(meta.camera_to_base, np.float64)), settings)
            steps = range(episode.n_steps) if path.stem in along else range(1)
            for t in steps:
                found = online.step(episode.rgb(t), episode.depth(t), identify_rng(inputs.seed, path.stem, t),
                                    episode.qpos[t])
                error = np.linalg.norm(found.positions - truth[t], axis=1)
                if t == 0:
                    first.append(error.mean())
                if path.stem in along:
                    errors.append(error)
                    valid.append(found.valid)
    result: dict[str, Any] = {"first_frame_mean_m": float(np.mean(first)) if first else None,
                              "first_frame_episodes": len(first), "along_episodes": len(along)}
    if errors:
        e, v = np.concatenate(errors), np.concatenate(valid)
        result.update(along_mean_m=float(e.mean()), along_median_m=float(np.median(e)),
                      along_within_5cm=float((e <= 0.05).mean()), along_stale_share=float(1.0 - v.mean()))
    return result


def _robot_episodes(params: Params) -> tuple[list[Path], set[str]]:
    cfg = params.encoder_scaling
    if not cfg.demos_dir or not Path(cfg.demos_dir).is_dir():
        return [], set()
    episodes = []
    for path in discover_episodes(cfg.demos_dir):
        with DemoEpisodeFile(path) as episode:
            if episode.keypoints_3d_gt is not None:
                episodes.append(path)
    count = min(cfg.along_episodes, len(episodes))
    chosen = np.linspace(0, len(episodes) - 1, count).round().astype(int) if count else []
    return episodes, {episodes[i].stem for i in sorted(set(chosen))}


def run_encoder_scaling(params: Params, progress: bool = True) -> dict[str, Any]:
    """Train and measure one encoder per ``encoder_scaling.p_m`` (see the module docstring); returns the metrics."""
    cfg = params.encoder_scaling
    episodes, along = _robot_episodes(params)
    log.info("encoder scaling: rates %s; robot scenes: %d first frames, %d episodes along", cfg.p_m,
             len(episodes), len(along))
    rows = []
    for i, p_m in enumerate(cfg.p_m):
        run = rate_params(params, p_m)
        start = time.perf_counter()
        pairs = run_pairs(params.track.out_dir, run.pairs.out_dir, p_m, stage_seed(params.seed, "pairs"),
                          params.pairs.exclude_deformations, params.pairs.min_valid_keypoints)
        metrics = run_train_encoder(run, stage_seed(params.seed, "train_encoder"), None, progress)
        train_seconds = time.perf_counter() - start
        robot = robot_scene_error(params, load_bundle(run.encoder.out_dir), episodes, along)
        history = [{"epoch": int(r["epoch"]), "val_id_error_m": r.get("val_id_error_m")}
                   for r in _history(run.encoder.report)]
        held = metrics["held_out"]["all"]["learned"]
        rows.append({"p_m": p_m, "pairs": pairs["count"], "training_pairs": metrics["n_training_pairs"],
                     "train_seconds": round(train_seconds, 1), "best_epoch": metrics["best_epoch"],
                     "epochs_run": metrics["epochs_run"], "held_out_mean_cm": held["mean_error_cm"],
                     "held_out_median_cm": held["median_error_cm"], "held_out_within_5cm": held["within_5cm"],
                     "robot": robot, "history": history})
        log.info("encoder scaling %d/%d: p_m %g, %d training pairs, %.0f s, held-out %.2f cm, robot first frames "
                 "%s cm", i + 1, len(cfg.p_m), p_m, metrics["n_training_pairs"], train_seconds,
                 held["mean_error_cm"], _cm(robot["first_frame_mean_m"]))
    result = {"rates": rows, "epochs": params.encoder.max_epochs, "n_points": params.encoder.model.n_points,
              "robot_first_frame_episodes": len(episodes), "robot_along_episodes": sorted(along)}
    atomic_write_json(cfg.metrics, result)
    plot_scaling(result, cfg.figure)
    return result


def _history(report_path: str) -> list[dict[str, Any]]:
    return json.loads(Path(report_path).read_text())["history"]


def _cm(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def plot_scaling(result: dict[str, Any], path: str | Path) -> None:
    """Error against training pairs (left) and the validation error after each epoch (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rates"]
    pairs = [r["training_pairs"] for r in rows]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    left.plot(pairs, [r["held_out_mean_cm"] for r in rows], "o-", label="held-out videos (mean)")

    def series(key: str) -> list[float]:
        return [np.nan if r["robot"].get(key) is None else 100 * r["robot"][key] for r in rows]

    if any(r["robot"]["first_frame_mean_m"] is not None for r in rows):
        left.plot(pairs, series("first_frame_mean_m"), "s-", label="robot scenes, first frames (mean)")
    if any("along_median_m" in r["robot"] for r in rows):
        left.plot(pairs, series("along_median_m"), "^-", label="robot episodes along, tracked + guard (median)")
    left.axhline(3.0, color="0.5", ls=":", lw=1, label="issue 19 target, first frames 3 cm")
    left.set_xscale("log")
    left.set_xlabel("training pairs")
    left.set_ylabel("3-D keypoint error (cm)")
    left.set_ylim(bottom=0)
    left.legend(fontsize=8)
    left.set_title(f"{result['n_points']}-point clouds, up to {result['epochs']} epochs", fontsize=9)
    for r in rows:
        epochs = [h["epoch"] + 1 for h in r["history"] if h["val_id_error_m"] is not None]
        values = [100 * h["val_id_error_m"] for h in r["history"] if h["val_id_error_m"] is not None]
        right.plot(epochs, values, "o-", ms=3, label=f"{r['training_pairs']} pairs ({r['train_seconds']:.0f} s)")
    right.set_xlabel("epoch")
    right.set_ylabel("validation identification error (cm)")
    right.set_ylim(bottom=0)
    right.legend(fontsize=8)
    fig.suptitle("Correspondence encoder: identification error against training data", fontsize=10)
    fig.tight_layout()
    atomic_write_figure(fig, path)
