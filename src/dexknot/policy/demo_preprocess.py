"""The ``demos`` stage's work: demonstration episodes to the replay store for policy training.

Per episode (:func:`preprocess_episode`), online as the robot sees it at run time:
1. keypoints x_t (10 x 3, base frame) from ``keypoint_source``: ``track`` (default, the
   paper) and ``reidentify`` (the "w/o TAP" ablation) through
   :class:`dexknot.perception.online_keypoints.OnlineKeypoints`, the provider the controller
   uses at run time; ``ground_truth`` (oracle, diagnosis only) reads the synthetic
   ``/ground_truth/keypoints_3d``;
2. the DP3 cloud (``demos.policy_cloud``, workspace crop + FPS, no segmentation, as DP3);
3. the head RGB downsized to ``demos.image_size`` (DP);
4. the keypoint error against the synthetic ground truth when the episode has it.

:func:`preprocess_demos` runs all episodes in a spawn process pool (progress bar), splits
episodes into train / val with the stage seed, computes the normaliser statistics from
the train episodes and writes the store of :mod:`dexknot.io.demo_store`. Randomness (only
the with-replacement fill of small clouds) comes from ``SeedSequence([seed, crc32(episode
id), step, purpose])``, so the output does not depend on worker count or order.
"""

from __future__ import annotations

import functools
import logging
import math
import multiprocessing
import os
import time
import zlib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from dexknot.config import RobotParams
from dexknot.config.perception import CloudParams, KeypointGuardParams, KeypointParams, TrackerParams
from dexknot.config.policy import DemosParams
from dexknot.core.errors import DexKnotError
from dexknot.core.keypoints import N_KEYPOINTS
from dexknot.io.demo_episode import DemoEpisodeFile
from dexknot.io.demo_store import normalizer_stats, write_demo_store
from dexknot.perception.geometry import build_cloud, keypoint_visibility
from dexknot.perception.identification_cloud import IdentificationCloudError
from dexknot.perception.online_keypoints import Camera, KeypointPerceptionError, KeypointSettings, OnlineKeypoints

log = logging.getLogger(__name__)

CURVE_BINS = 20  # episode progress bins of the keypoint-error-over-time curve
_IDENTIFY_PURPOSE, _POLICY_PURPOSE = 0, 1  # SeedSequence keys: the two clouds draw independent fills


class DemoPreprocessError(DexKnotError, RuntimeError):
    """An episode or the encoder files cannot be preprocessed (names the file and what is wrong)."""


@dataclass(frozen=True)
class EpisodeInputs:
    """What every worker needs besides the episode file (picklable)."""

    keypoint_source: str
    encoder_checkpoint: str
    reference: str
    similarity_threshold: float
    identify_cloud: CloudParams
    policy_cloud: CloudParams
    tracker: TrackerParams
    keypoints: KeypointParams
    image_size: tuple[int, int]
    limit_tolerance: float
    skip_failed: bool
    seed: int
    robot: RobotParams | None = None
    self_filter_margin_m: float = 0.0
    min_component_px: int = 0
    guard: KeypointGuardParams = field(default_factory=KeypointGuardParams)
    self_filter_stride_px: int = 1
    visibility_tolerance_m: float = 0.015

    def keypoint_settings(self) -> KeypointSettings:
        """The online keypoint settings of these inputs."""
        return KeypointSettings(self.keypoint_source, self.identify_cloud, self.tracker, self.keypoints,
                                self.similarity_threshold, self.robot, self.self_filter_margin_m, self.min_component_px,
                                self.guard, self.self_filter_stride_px)


@dataclass
class EpisodeResult:
    """One preprocessed episode: store arrays (leading axis T; None when skipped), keypoint error, warnings."""

    episode_id: str
    info: dict[str, Any]
    arrays: dict[str, np.ndarray] | None
    keypoint_error: np.ndarray | None
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    visible: np.ndarray | None = None  # (T, 10) bool: the true keypoint seen by the camera (with ground truth)


def load_identifier(encoder_checkpoint: str, reference: str) -> Any:
    """The encoder bundle (:class:`dexknot.correspondence.bundle.EncoderBundle`) of ``encoder_checkpoint``'s
    folder, read through :func:`~dexknot.correspondence.bundle.load_bundle` (its checks, its training
    cloud record) with the reference observation ``reference``; loaded once per process per file version."""
    stamps = []
    for path, what in ((encoder_checkpoint, "encoder checkpoint"), (reference, "reference observation")):
        if not Path(path).is_file():
            raise DemoPreprocessError(f"{path}: {what} not found (written by the train_encoder stage; "
                                      f"see demos.encoder_checkpoint and demos.reference)")
        stat = Path(path).stat()
        stamps.append((str(Path(path).resolve()), stat.st_mtime_ns, stat.st_size))
    return _load_identifier(*stamps)


@functools.lru_cache(maxsize=2)
def _load_identifier(encoder_stamp: tuple[str, int, int], reference_stamp: tuple[str, int, int]) -> Any:
    from dexknot.core.errors import CheckpointError
    from dexknot.correspondence.bundle import WEIGHTS_FILE, load_bundle

    weights = Path(encoder_stamp[0])
    if weights.name != WEIGHTS_FILE:
        raise DemoPreprocessError(f"{weights}: demos.encoder_checkpoint must be the {WEIGHTS_FILE} of an encoder "
                                  "bundle folder (the train_encoder stage's encoder.out_dir, with config.json)")
    try:
        return load_bundle(weights.parent, reference_path=reference_stamp[0])
    except CheckpointError as exc:
        raise DemoPreprocessError(str(exc)) from exc


def _rng(seed: int, episode_id: str, step: int, purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(episode_id.encode()), step, purpose]))


def policy_cloud(depth: np.ndarray, intrinsics: Any, depth_scale: float, camera_to_base: np.ndarray,
                 inputs: EpisodeInputs, episode_id: str, step: int) -> Any:
    """The DP3 cloud of one step (``inputs.policy_cloud``): ``.points`` (n_points, 3) float32 metres, base
    frame, and ``.valid``; the small-cloud fill is drawn from the episode's and step's own seed."""
    return build_cloud(depth, None, intrinsics, depth_scale, camera_to_base, inputs.policy_cloud,
                       _rng(inputs.seed, episode_id, step, _POLICY_PURPOSE))


def policy_image(rgb: np.ndarray, inputs: EpisodeInputs) -> np.ndarray:
    """The DP image of one step: the RGB resized to ``inputs.image_size`` ((h, w, 3) uint8, area interpolation)."""
    height, width = inputs.image_size
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)


def identify_rng(seed: int, episode_id: str, step: int) -> np.random.Generator:
    """The generator of the identification cloud's small-cloud fill at one step (demos and evaluation alike)."""
    return _rng(seed, episode_id, step, _IDENTIFY_PURPOSE)


class _KeypointSource:
    """Keypoints x_t of one episode, step by step (see the module docstring)."""

    def __init__(self, episode: DemoEpisodeFile, inputs: EpisodeInputs, episode_id: str):
        self.episode, self.inputs, self.episode_id = episode, inputs, episode_id
        self.warnings: list[str] = []
        self.online: OnlineKeypoints | None = None
        if inputs.keypoint_source == "ground_truth":
            if episode.keypoints_3d_gt is None:
                raise DemoPreprocessError(f"{episode.path}: /ground_truth/keypoints_3d: missing, but "
                                          "demos.keypoint_source=ground_truth needs it (synthetic episodes only)")
        else:
            meta = episode.meta
            bundle = load_identifier(inputs.encoder_checkpoint, inputs.reference)
            camera = Camera(meta.intrinsics, meta.depth_scale, np.asarray(meta.camera_to_base, np.float64))
            try:
                self.online = OnlineKeypoints(bundle, camera, inputs.keypoint_settings())
            except IdentificationCloudError as exc:
                raise DemoPreprocessError(f"{inputs.encoder_checkpoint}: {exc}") from exc

    def step(self, step: int, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(10, 3) float64 keypoints (last value held where invalid) and (10,) bool valid."""
        if self.online is None:
            return self.episode.keypoints_3d_gt[step], np.ones(N_KEYPOINTS, bool)
        try:
            found = self.online.step(rgb, depth, identify_rng(self.inputs.seed, self.episode_id, step),
                                     self.episode.qpos[step])
        except KeypointPerceptionError as exc:
            raise DemoPreprocessError(f"{self.episode.path}: {exc} (demos.identify_cloud)") from exc
        if step == 0:
            weak = np.flatnonzero(~found.reliable).tolist()
            if weak:
                self.warnings.append(f"keypoints {weak} identified on frame 0 with similarity below "
                                     f"encoder.similarity_threshold={self.inputs.similarity_threshold}")
        return found.positions, found.valid


def preprocess_episode(path: str | Path, inputs: EpisodeInputs) -> EpisodeResult:
    """Validate and preprocess one episode file (see the module docstring)."""
    start = time.perf_counter()
    path = Path(path)
    episode_id = path.stem
    with DemoEpisodeFile(path, limit_tolerance=inputs.limit_tolerance) as episode:
        n = episode.n_steps
        meta = episode.meta
        if inputs.skip_failed and not meta.success:
            info = {"episode_id": episode_id, "bag_id": meta.bag_id, "deformation": meta.deformation,
                    "success": False, "n_steps": n, "source_file": path.name}
            return EpisodeResult(episode_id, info, None, None, ["skipped: success is false (demos.skip_failed)"])
        height, width = inputs.image_size
        arrays = {"keypoints": np.zeros((n, N_KEYPOINTS, 3), np.float32),
                  "keypoints_valid": np.zeros((n, N_KEYPOINTS), bool),
                  "state": episode.qpos.astype(np.float32), "action": episode.action.astype(np.float32),
                  "pointcloud": np.zeros((n, inputs.policy_cloud.n_points, 3), np.float32),
                  "image": np.zeros((n, height, width, 3), np.uint8)}
        source = _KeypointSource(episode, inputs, episode_id)
        truth = episode.keypoints_3d_gt
        visible = None if truth is None else np.zeros((n, N_KEYPOINTS), bool)
        bad_clouds = []
        for t in range(n):
            rgb, depth = episode.rgb(t), episode.depth(t)
            arrays["keypoints"][t], arrays["keypoints_valid"][t] = source.step(t, rgb, depth)
            if visible is not None:
                visible[t] = keypoint_visibility(truth[t], depth, meta.intrinsics, meta.depth_scale,
                                                 meta.camera_to_base, inputs.keypoints.depth_window_radius,
                                                 inputs.visibility_tolerance_m)
            cloud = policy_cloud(depth, meta.intrinsics, meta.depth_scale, meta.camera_to_base, inputs, episode_id, t)
            arrays["pointcloud"][t] = cloud.points
            if not cloud.valid:
                bad_clouds.append(t)
            arrays["image"][t] = policy_image(rgb, inputs)
    warnings = list(source.warnings)
    if bad_clouds:
        warnings.append(f"DP3 cloud below demos.policy_cloud.min_points in {len(bad_clouds)} of {n} steps "
                        f"(first {bad_clouds[:10]})")
    invalid_share = 1.0 - float(arrays["keypoints_valid"].mean())
    error = None if truth is None else np.linalg.norm(arrays["keypoints"] - truth, axis=-1)
    info = {"episode_id": episode_id, "bag_id": meta.bag_id, "deformation": meta.deformation,
            "success": meta.success, "n_steps": n, "source_file": path.name,
            "keypoint_invalid_share": round(invalid_share, 4)}
    return EpisodeResult(episode_id, info, arrays, error, warnings, time.perf_counter() - start, visible)


def _init_worker() -> None:
    # One process per core: library thread pools would only oversubscribe the cores.
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def split_episodes(episode_ids: Sequence[str], val_fraction: float, seed: int) -> dict[str, str]:
    """episode id -> "train" / "val": ``ceil(val_fraction * E)`` val episodes drawn with ``seed``
    (none when the fraction is 0 or there is a single episode; at least one train episode)."""
    ids = sorted(episode_ids)
    n_val = 0 if val_fraction <= 0 or len(ids) < 2 else min(len(ids) - 1, math.ceil(val_fraction * len(ids)))
    val = set(np.random.default_rng(seed).permutation(len(ids))[:n_val].tolist())
    return {episode_id: "val" if i in val else "train" for i, episode_id in enumerate(ids)}


def _error_summary(errors: np.ndarray, thresholds_m: Sequence[float], prefix: str = "") -> dict[str, float]:
    """``<prefix>mean_m``, ``<prefix>median_m`` and ``<prefix>within_<t>cm`` of keypoint errors (m)."""
    out = {f"{prefix}mean_m": float(errors.mean()), f"{prefix}median_m": float(np.median(errors))}
    for threshold in thresholds_m:
        out[f"{prefix}within_{threshold * 100:g}cm"] = float((errors <= threshold).mean())
    return out


def keypoint_error_report(results: Sequence[EpisodeResult], thresholds_m: Sequence[float]) -> dict[str, Any]:
    """Keypoint error against ground truth over the episodes that have it.

    Returns ``{"n_episodes", "mean_m", "median_m", "first_frame_mean_m", "within_<t>cm",
    "per_deformation": {label: mean_m}, "curve_m": [mean error per progress bin]}``, or
    ``{"n_episodes": 0}`` without ground truth. With the true keypoints' visibility
    (:attr:`EpisodeResult.visible`) also ``"visible_share"`` and, for the ``visible`` and the
    ``hidden`` keypoints apart, ``"<part>_mean_m"``, ``"<part>_median_m"``, ``"<part>_within_<t>cm"``
    and ``"valid_when_<part>"``: how often the validity signal the policy gets says valid (it should
    for a seen keypoint, and cannot be trusted where it does for a hidden one).
    """
    with_truth = [r for r in results if r.keypoint_error is not None]
    if not with_truth:
        return {"n_episodes": 0}
    errors = np.concatenate([r.keypoint_error.ravel() for r in with_truth])
    out: dict[str, Any] = {"n_episodes": len(with_truth), **_error_summary(errors, thresholds_m),
                           "first_frame_mean_m": float(np.mean([r.keypoint_error[0].mean() for r in with_truth]))}
    if all(r.visible is not None for r in with_truth):
        visible = np.concatenate([r.visible.ravel() for r in with_truth])
        valid = np.concatenate([r.arrays["keypoints_valid"].ravel() for r in with_truth])
        out["visible_share"] = float(visible.mean())
        for part, where in (("visible", visible), ("hidden", ~visible)):
            if where.any():
                out.update(_error_summary(errors[where], thresholds_m, f"{part}_"))
                out[f"valid_when_{part}"] = float(valid[where].mean())
    labels = sorted({r.info["deformation"] for r in with_truth})
    out["per_deformation"] = {label: float(np.mean([r.keypoint_error.mean() for r in with_truth
                                                    if r.info["deformation"] == label])) for label in labels}
    # Each episode's per-step mean error, resampled at the progress bin centres (episodes differ in length).
    centres = (np.arange(CURVE_BINS) + 0.5) / CURVE_BINS
    curves = [np.interp(centres, (np.arange(len(r.keypoint_error)) + 0.5) / len(r.keypoint_error),
                        r.keypoint_error.mean(axis=1)) for r in with_truth]
    out["curve_m"] = [float(v) for v in np.mean(curves, axis=0)]
    if "visible_share" in out:
        seen = [np.interp(centres, (np.arange(len(r.visible)) + 0.5) / len(r.visible), r.visible.mean(axis=1))
                for r in with_truth]
        out["visible_curve"] = [float(v) for v in np.mean(seen, axis=0)]
    return out


def plot_keypoint_error(report: dict[str, Any], keypoint_source: str, path: str | Path) -> None:
    """PNG of the mean keypoint error over episode progress (or a note without ground truth)."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dexknot.io.atomic import atomic_write_figure

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    if report.get("n_episodes", 0):
        curve = np.asarray(report["curve_m"]) * 100
        progress = (np.arange(CURVE_BINS) + 0.5) / CURVE_BINS
        ax.plot(progress, curve, marker=".", label="mean keypoint error")
        ax.set_xlabel("episode progress")
        ax.set_ylabel("mean keypoint error (cm)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        if "visible_curve" in report:
            # What the camera can still see bounds what any perception can get right: drawn beside the error.
            share = ax.twinx()
            share.plot(progress, 100 * np.asarray(report["visible_curve"]), color="tab:orange", marker=".",
                       label="true keypoints seen by the camera")
            share.set_ylabel("true keypoints seen by the camera (%)")
            share.set_ylim(0, 100)
            lines = ax.get_lines() + share.get_lines()
            ax.legend(lines, [line.get_label() for line in lines], loc="upper left", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no ground truth in the demonstrations", ha="center", va="center")
        ax.set_axis_off()
    ax.set_title(f"Demonstration keypoints vs ground truth (keypoint_source={keypoint_source})")
    fig.tight_layout()
    atomic_write_figure(fig, path)


def episode_inputs(params: DemosParams, tracker: TrackerParams, keypoints: KeypointParams, seed: int,
                   robot: RobotParams | None, *, similarity_threshold: float) -> EpisodeInputs:
    """The worker inputs from the ``demos`` params, ``track.tracker`` / ``track.keypoints``, the
    ``robot`` model of the self-filter (None: no self-filter, e.g. a lab's own robot without a model)
    and ``encoder.similarity_threshold``."""
    return EpisodeInputs(keypoint_source=params.keypoint_source, encoder_checkpoint=params.encoder_checkpoint,
                         reference=params.reference, similarity_threshold=similarity_threshold,
                         identify_cloud=params.identify_cloud, policy_cloud=params.policy_cloud, tracker=tracker,
                         keypoints=keypoints, image_size=(int(params.image_size[0]), int(params.image_size[1])),
                         limit_tolerance=params.limit_tolerance, skip_failed=params.skip_failed, seed=seed,
                         robot=robot, self_filter_margin_m=params.robot_self_filter_margin_m,
                         min_component_px=params.identify_min_component_px, guard=params.guard,
                         self_filter_stride_px=params.robot_self_filter_stride_px,
                         visibility_tolerance_m=params.visibility_tolerance_m)


def discover_episodes(demos_dir: str | Path) -> list[Path]:
    """The ``*.hdf5`` episode files of ``demos_dir``, sorted by name."""
    folder = Path(demos_dir)
    if not folder.is_dir():
        raise DemoPreprocessError(f"{folder}: demonstrations folder not found (demos.demos_dir)")
    files = sorted(folder.glob("*.hdf5"))
    if not files:
        raise DemoPreprocessError(f"{folder}: no demonstration episodes (*.hdf5) found (demos.demos_dir)")
    return files


def preprocess_demos(params: DemosParams, tracker: TrackerParams, keypoints: KeypointParams, seed: int,
                     robot: RobotParams | None = None, progress: bool = True, *,
                     similarity_threshold: float) -> dict[str, Any]:
    """Preprocess every episode of ``params.demos_dir`` and write the store at ``params.out_dir``
    (``similarity_threshold``: ``encoder.similarity_threshold``, frame-0 keypoints below it are reported).

    Returns the report: ``{"episodes": [info + warnings + seconds], "skipped": [...],
    "keypoint_error": ..., "stats": {...}}``. Raises :class:`DemoPreprocessError` or the importer's
    ``DemoEpisodeError`` for bad input.
    """
    paths = discover_episodes(params.demos_dir)
    inputs = episode_inputs(params, tracker, keypoints, seed, robot, similarity_threshold=similarity_threshold)
    n_workers = max(1, min(params.workers or os.cpu_count() or 1, len(paths)))
    start = time.perf_counter()
    results: list[EpisodeResult] = []
    with tqdm(total=len(paths), desc="demos", unit="episode", disable=not progress) as bar:
        if n_workers == 1:
            for path in paths:
                results.append(preprocess_episode(path, inputs))
                bar.update()
        else:
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=context, initializer=_init_worker) as pool:
                for result in pool.map(preprocess_episode, paths, [inputs] * len(paths)):
                    results.append(result)
                    bar.update()
    seconds = time.perf_counter() - start
    skipped = sorted((r for r in results if r.arrays is None), key=lambda r: r.episode_id)
    results = sorted((r for r in results if r.arrays is not None), key=lambda r: r.episode_id)
    if not results:
        raise DemoPreprocessError(f"{params.demos_dir}: all {len(skipped)} episodes are unsuccessful "
                                  "(success attribute false) and demos.skip_failed is true")
    split = split_episodes([r.episode_id for r in results], params.val_fraction, seed)
    for result in results:
        result.info["split"] = split[result.episode_id]
        for warning in result.warnings:
            log.warning("episode %s: %s", result.episode_id, warning)
    arrays = {name: np.concatenate([r.arrays[name] for r in results]) for name in results[0].arrays}
    ends = np.cumsum([r.info["n_steps"] for r in results])
    train_mask = np.concatenate([np.full(r.info["n_steps"], r.info["split"] == "train") for r in results])
    normalizer = normalizer_stats({name: arrays[name][train_mask] for name in arrays}, params.normalizer_eps)
    write_demo_store(params.out_dir, arrays, ends, [r.info for r in results],
                     {"keypoint_source": params.keypoint_source, "n_points": params.policy_cloud.n_points,
                      "image_size": list(inputs.image_size)}, normalizer, params.chunk_steps,
                     params.compression_level)
    n_steps = int(ends[-1])
    stats = {"episodes": len(results), "skipped_episodes": len(skipped), "steps": n_steps,
             "val_episodes": sum(1 for r in results if r.info["split"] == "val"),
             "keypoint_invalid_share": round(1.0 - float(arrays["keypoints_valid"].mean()), 4),
             "constant_action_dims": int(np.sum(normalizer["fields"]["action"]["constant"])),
             "seconds": round(seconds, 3), "steps_per_second": round(n_steps / seconds, 3) if seconds > 0 else 0.0}
    log.info("preprocessed %d episodes (%d steps) in %.1f s", len(results), n_steps, seconds)
    return {"episodes": [{**r.info, "warnings": r.warnings, "seconds": round(r.seconds, 3)} for r in results],
            "skipped": [{**r.info, "warnings": r.warnings} for r in skipped],
            "keypoint_error": keypoint_error_report(results, params.error_thresholds_m), "stats": stats}
