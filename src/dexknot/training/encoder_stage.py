"""The ``train_encoder`` stage's work: data, training, bundle export and correspondence report.

1. Read the track store (``track.out_dir``) and the pair list (``pairs.out_dir``/pairs.npz);
   hold out ``encoder.val_videos_per_deformation`` videos per deformation (split by video).
2. Choose the reference observation (``encoder.reference_video`` / ``reference_frame``; always
   a training video).
3. Train (:func:`dexknot.training.train_encoder.fit_encoder`) on the pairs whose two frames lie in
   training videos of non-excluded deformations; validate by identifying the reference
   keypoints in evenly spaced frames of the held-out videos; keep the best epoch.
4. Write ``encoder.out_dir`` (:mod:`dexknot.correspondence.bundle`, with the record of the
   training cloud: ``track.cloud`` subsampled to ``encoder.model.n_points``), the report
   (``encoder.report``) and the figures; return the DVC metrics (identification per
   deformation, learned vs geometric, on held-out videos and, if given, on novel bags).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from dexknot.config import Params
from dexknot.correspondence.bundle import TrainingCloud, save_bundle
from dexknot.correspondence.identification import ReferenceObservation
from dexknot.correspondence.pairs_stage import PAIRS_FILE, read_pairs
from dexknot.correspondence.report import aggregate, evaluate_frames, plot_report_figures
from dexknot.correspondence.track_pairs import (
    EncoderDataError,
    TrackFrame,
    choose_reference,
    evenly_spaced,
    load_track_frames,
    reference_pairs,
    split_videos,
    training_pairs,
)
from dexknot.io.atomic import atomic_write_json
from dexknot.training.train_encoder import fit_encoder

log = logging.getLogger(__name__)


def _evaluation_frames(frames: dict[tuple[str, int], TrackFrame], video_ids: Sequence[str],
                       per_video: int) -> list[TrackFrame]:
    chosen = []
    for vid in sorted(video_ids):
        usable = [t for (v, t) in frames if v == vid]
        chosen += [frames[(vid, t)] for t in evenly_spaced(usable, per_video)]
    return chosen


def _examples(frames: Sequence[TrackFrame], results: Sequence[Any]) -> dict[str, tuple[TrackFrame, Any]]:
    """One (frame, result) per deformation: the middle evaluated frame of its first video."""
    first_video: dict[str, str] = {}
    for f in frames:
        first_video.setdefault(f.deformation, f.video_id)
    examples = {}
    for deformation, video_id in first_video.items():
        idx = [i for i, f in enumerate(frames) if f.video_id == video_id]
        examples[deformation] = (frames[idx[len(idx) // 2]], results[idx[len(idx) // 2]])
    return examples


def run_train_encoder(params: Params, seed: int, run: Any = None, progress: bool = True) -> dict[str, Any]:
    """The whole stage (see the module docstring); returns the metrics.

    Raises:
        EncoderDataError: unusable inputs (no valid training pair, bad reference choice, ...).
    """
    cfg = params.encoder
    torch.set_num_threads(cfg.threads or torch.get_num_threads())
    start = time.perf_counter()
    pairs_file = Path(params.pairs.out_dir) / PAIRS_FILE
    if not pairs_file.is_file():
        raise EncoderDataError(f"{pairs_file}: pair list not found (run the pairs stage first: dvc repro pairs)")
    pair_set = read_pairs(pairs_file)
    videos, frames = load_track_frames(params.track.out_dir, cfg.model.n_points, seed, with_color=cfg.model.use_color)
    excluded = set(cfg.exclude_deformations) | set(params.pairs.exclude_deformations)
    deformation_of = {v.video_id: v.deformation for v in videos}
    reference_frame = choose_reference(videos, frames, cfg.reference_video, cfg.reference_deformation,
                                       cfg.reference_frame, params.track.out_dir)
    # Only videos with a usable frame can be validated on (a video may have none).
    with_frames = {vid for vid, _ in frames}
    train_ids, held_out = split_videos([v for v in videos if v.video_id in with_frames],
                                       cfg.val_videos_per_deformation, seed,
                                       keep_in_training=[reference_frame.video_id])
    if not held_out:
        raise EncoderDataError(f"{params.track.out_dir}: no video can be held out for validation (each deformation "
                               "needs >= 2 videos, and encoder.val_videos_per_deformation >= 1)")
    usable_train = [vid for vid in train_ids if deformation_of[vid] not in excluded]
    train = training_pairs(pair_set, frames, usable_train, pairs_file)
    if cfg.max_train_pairs and len(train) > cfg.max_train_pairs:
        keep = torch.randperm(len(train), generator=torch.Generator().manual_seed(seed))[:cfg.max_train_pairs]
        train = [train[i] for i in sorted(keep.tolist())]
    eval_frames = _evaluation_frames(frames, held_out, cfg.report_frames_per_video)
    val = reference_pairs(reference_frame, eval_frames)
    log.info("encoder: %d training pairs from %d videos, %d validation frames from %d held-out videos %s",
             len(train), len(usable_train), len(val), len(held_out), held_out)

    logger = False
    if run is not None:
        from dexknot.experiment_tracking import lightning_logger

        logger = lightning_logger(run)
    fit = fit_encoder(cfg, seed, train, val, cfg.checkpoint_dir, logger=logger, progress=progress)
    train_seconds = time.perf_counter() - start
    encoder = fit.encoder
    reference = ReferenceObservation.from_encoder(encoder, reference_frame.cloud, reference_frame.keypoint_idx,
                                                  reference_frame.color)
    split = {"training_videos": usable_train, "held_out_videos": held_out,
             "excluded_deformations": sorted(excluded)}
    save_bundle(cfg.out_dir, encoder, reference, {
        "encoder": dataclasses.asdict(cfg),
        "reference": {"video_id": reference_frame.video_id, "frame": reference_frame.frame,
                      "keypoints_3d": reference_frame.keypoints_3d.tolist()},
        "training": {**split, "n_training_pairs": len(train), "n_validation_frames": len(val),
                     "best_epoch": fit.best_epoch, "best_val_id_error_m": fit.best_val_id_error_m,
                     "epochs_run": fit.epochs_run, "seed": seed}},
                training_cloud=TrainingCloud(params.track.cloud, cfg.model.n_points))

    results = evaluate_frames(encoder, reference, eval_frames, cfg.similarity_threshold, progress)
    summary = aggregate(results, cfg.id_thresholds_cm)
    report: dict[str, Any] = {"held_out": summary, "history": fit.history, "split": split,
                              "reference": {"video_id": reference_frame.video_id, "frame": reference_frame.frame},
                              "per_frame": [{"video_id": r.video_id, "frame": r.frame,
                                             "learned_error_cm": [round(float(e), 3) for e in r.errors_cm["learned"]],
                                             "geometric_error_cm": [round(float(e), 3)
                                                                    for e in r.errors_cm["geometric"]]}
                                            for r in results]}
    metrics: dict[str, Any] = {"held_out": summary,
                               "train_seconds": round(train_seconds, 1), "n_training_pairs": len(train),
                               "n_held_out_videos": len(held_out), "best_epoch": fit.best_epoch,
                               "epochs_run": fit.epochs_run, "resumed": int(fit.resumed)}
    if cfg.novel_tracks_dir:
        novel_videos, novel = load_track_frames(cfg.novel_tracks_dir, cfg.model.n_points, seed,
                                                with_color=cfg.model.use_color)
        novel_frames = _evaluation_frames(novel, [v.video_id for v in novel_videos], cfg.report_frames_per_video)
        report["novel_bags"] = aggregate(evaluate_frames(encoder, reference, novel_frames, cfg.similarity_threshold,
                                                         progress), cfg.id_thresholds_cm)
        metrics["novel_bags"] = report["novel_bags"]
    figures = plot_report_figures(encoder, _examples(eval_frames, results), cfg.figures_dir)
    atomic_write_json(cfg.report, report)
    if run is not None:
        run.log_artifact(cfg.report)
        for figure in figures:
            run.log_artifact(figure, "figures")
        run.log_artifact(Path(cfg.out_dir) / "config.json", "encoder")
    return metrics
