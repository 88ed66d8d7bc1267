"""Optional learned back-ends behind the segmentation and point-tracking interfaces.

None of these packages ships weights (see DESIGN.md section 6), so each back-end loads a
checkpoint file the user provides (a params field) and fails at construction with a
:class:`BackendUnavailableError` naming the missing file or package:
- SAM (``segment_anything``) and SAM2 (``sam2``): first-frame segmentation from the prompt;
- Cutie (``cutie``): mask propagation;
- TAPIR / BootsTAPIR online (``tapnet``, PyTorch causal model): point tracking;
- CoTracker3 online (``cotracker``): point tracking.
The factories :func:`make_segmenter` and :func:`make_point_tracker` pick a back-end by name.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from pathlib import Path
from typing import Any

import numpy as np

from dexknot.config.perception import (
    FIRST_FRAME_BACKENDS,
    PROPAGATION_BACKENDS,
    TRACKER_BACKENDS,
    SegmentationParams,
    TrackerParams,
)
from dexknot.core.camera import Intrinsics
from dexknot.core.errors import DexKnotError
from dexknot.perception.point_tracking import LucasKanadeTracker, PointTracker
from dexknot.perception.segmentation import (
    ClassicalSegmenter,
    FirstFrameSegmenter,
    MaskPropagator,
    Segmenter,
    SegmentationPrompt,
)

log = logging.getLogger(__name__)



class BackendUnavailableError(DexKnotError, RuntimeError):
    """A learned back-end was asked for but its package or checkpoint is missing."""


def require_checkpoint(backend: str, field: str, path: str | Path | None) -> Path:
    """The checkpoint path as a Path; raises :class:`BackendUnavailableError` if it is no file.

    ``field`` names the params field that gives the path, for the message.
    """
    if path is None or str(path) == "":
        raise BackendUnavailableError(
            f"{backend} back-end: no checkpoint given; set params field {field} to the path of a {backend} checkpoint file"
        )
    p = Path(path)
    if not p.is_file():
        raise BackendUnavailableError(
            f"{backend} back-end: checkpoint file {str(p)!r} (params field {field}) does not exist or is not a file"
        )
    return p


def require_package(backend: str, module: str, install_hint: str) -> Any:
    """Import and return ``module``; raises :class:`BackendUnavailableError` naming it if absent."""
    top = module.split(".")[0]
    if importlib.util.find_spec(top) is None:
        raise BackendUnavailableError(
            f"{backend} back-end needs the Python package {top!r}, which is not installed ({install_hint})"
        )
    return importlib.import_module(module)


def _torch_device(device: str) -> Any:
    torch = require_package("torch", "torch", "pip install torch")
    return torch.device(device)


def _best_mask(masks: np.ndarray, scores: np.ndarray) -> np.ndarray:
    return (np.asarray(masks)[int(np.argmax(np.asarray(scores)))] > 0).astype(np.uint8)


def _prompt_arrays(prompt: SegmentationPrompt) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"point_coords": None, "point_labels": None, "box": None}
    if prompt.points_xy is not None:
        pts = np.asarray(prompt.points_xy, dtype=np.float32)
        kwargs["point_coords"] = pts
        kwargs["point_labels"] = np.ones(len(pts), np.int32)
    if prompt.box is not None:
        kwargs["box"] = np.asarray(prompt.box, dtype=np.float32)
    return kwargs


class SamFirstFrame:
    """First-frame segmentation with Segment Anything (``segment_anything``).

    Args:
        checkpoint: SAM checkpoint file (params ``track.segmentation.sam_checkpoint``).
        model_type: registry key matching the checkpoint ("vit_h", "vit_l", "vit_b").
        device: torch device string.
    """

    def __init__(self, checkpoint: str | Path | None, model_type: str, device: str):
        path = require_checkpoint("SAM", "track.segmentation.sam_checkpoint", checkpoint)
        sa = require_package("SAM", "segment_anything", "pip install segment-anything")
        model = sa.sam_model_registry[model_type](checkpoint=str(path)).to(_torch_device(device))
        self._predictor = sa.SamPredictor(model)

    def segment(self, rgb: np.ndarray, depth: np.ndarray | None, prompt: SegmentationPrompt) -> np.ndarray:
        """(H, W) uint8 mask: SAM's best-scoring multimask output for the prompt; depth unused."""
        self._predictor.set_image(np.ascontiguousarray(rgb))
        masks, scores, _ = self._predictor.predict(multimask_output=True, **_prompt_arrays(prompt))
        return _best_mask(masks, scores)


class Sam2FirstFrame:
    """First-frame segmentation with SAM 2 (``sam2``).

    Args:
        checkpoint: SAM 2 checkpoint file (params ``track.segmentation.sam2_checkpoint``).
        config: the model config name matching the checkpoint (e.g. "configs/sam2.1/sam2.1_hiera_s.yaml").
        device: torch device string.
    """

    def __init__(self, checkpoint: str | Path | None, config: str, device: str):
        path = require_checkpoint("SAM2", "track.segmentation.sam2_checkpoint", checkpoint)
        build = require_package("SAM2", "sam2.build_sam", "pip install sam2 (github.com/facebookresearch/sam2)")
        predictor_mod = importlib.import_module("sam2.sam2_image_predictor")
        model = build.build_sam2(config, str(path), device=device)
        self._predictor = predictor_mod.SAM2ImagePredictor(model)

    def segment(self, rgb: np.ndarray, depth: np.ndarray | None, prompt: SegmentationPrompt) -> np.ndarray:
        """(H, W) uint8 mask: SAM 2's best-scoring multimask output; depth unused."""
        self._predictor.set_image(np.ascontiguousarray(rgb))
        masks, scores, _ = self._predictor.predict(multimask_output=True, **_prompt_arrays(prompt))
        return _best_mask(masks, scores)


class CutiePropagator:
    """Mask propagation with Cutie (``cutie``), one object (the bag).

    Args:
        checkpoint: Cutie weights file (params ``track.segmentation.cutie_checkpoint``).
        device: torch device string.
        max_internal_size: Cutie's internal processing size (shorter side, px; -1 = native).
    """

    def __init__(self, checkpoint: str | Path | None, device: str, max_internal_size: int):
        path = require_checkpoint("Cutie", "track.segmentation.cutie_checkpoint", checkpoint)
        require_package("Cutie", "cutie", "pip install git+https://github.com/hkchengrex/Cutie")
        import torch
        from cutie.inference.inference_core import InferenceCore
        from cutie.model.cutie import CUTIE
        from hydra import compose, initialize_config_module
        from omegaconf import open_dict

        with initialize_config_module(version_base="1.3.2", config_module="cutie.config"):
            cfg = compose(config_name="eval_config")
        with open_dict(cfg):
            cfg["weights"] = str(path)
            cfg["max_internal_size"] = max_internal_size
        self._torch = torch
        self._device = torch.device(device)
        network = CUTIE(cfg).to(self._device).eval()
        network.load_weights(torch.load(str(path), map_location=self._device, weights_only=True))
        self._processor = InferenceCore(network, cfg=cfg)

    def _image(self, rgb: np.ndarray) -> Any:
        return self._torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div(255.0).to(self._device)

    def start(self, rgb: np.ndarray, depth: np.ndarray | None, mask: np.ndarray) -> None:
        """Give Cutie the first frame and its mask (object id 1)."""
        self._processor.clear_memory()
        with self._torch.inference_mode():
            m = self._torch.from_numpy((np.asarray(mask) != 0).astype(np.int64)).to(self._device)
            self._processor.step(self._image(rgb), m, objects=[1])

    def propagate(self, rgb: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        """(H, W) uint8 mask of the next frame; depth unused."""
        with self._torch.inference_mode():
            prob = self._processor.step(self._image(rgb))
            labels = self._processor.output_prob_to_mask(prob)
        return (labels.cpu().numpy() == 1).astype(np.uint8)


class TapirOnlineTracker:
    """Causal (online) TAPIR / BootsTAPIR, PyTorch implementation from ``tapnet``.

    Frames are resized to ``resolution`` (the model's training size); predictions are mapped
    back to the input pixels. A point is visible when
    (1 - sigmoid(occlusion)) * (1 - sigmoid(expected_dist)) > ``visibility_threshold``.

    Args:
        checkpoint: causal TAPIR/BootsTAPIR ``.pt`` file (params ``track.tracker.tapir.checkpoint``).
        device: torch device string; resolution: (height, width), multiples of 8.
        visibility_threshold: 0..1; query_chunk_size: points per cost-volume chunk.
    """

    def __init__(
        self,
        checkpoint: str | Path | None,
        device: str,
        resolution: tuple[int, int],
        visibility_threshold: float,
        query_chunk_size: int,
    ):
        path = require_checkpoint("TAPIR", "track.tracker.tapir.checkpoint", checkpoint)
        tapir_model = require_package("TAPIR", "tapnet.torch.tapir_model", "pip install 'tapnet[torch]'")
        import torch

        self._torch = torch
        self._device = torch.device(device)
        self._model = tapir_model.TAPIR(pyramid_level=1, use_casual_conv=True)
        self._model.load_state_dict(torch.load(str(path), map_location=self._device, weights_only=True))
        self._model = self._model.to(self._device).eval()
        self._resolution = tuple(int(x) for x in resolution)
        self._threshold = visibility_threshold
        self._chunk = query_chunk_size
        self._query_features: Any = None
        self._causal: Any = None
        self._scale = np.ones(2, np.float32)

    def _frame(self, frame: np.ndarray) -> Any:
        import cv2

        h, w = self._resolution
        small = cv2.resize(np.asarray(frame), (w, h), interpolation=cv2.INTER_AREA)
        t = self._torch.from_numpy(small).to(self._device).float() / 255.0 * 2.0 - 1.0
        return t[None, None]  # (1, 1, h, w, 3)

    def init(
        self, frame0: np.ndarray, points_xy: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> None:
        """Query features of the (N, 2) points on frame 0; depth and mask unused."""
        h0, w0 = np.asarray(frame0).shape[:2]
        h, w = self._resolution
        self._scale = np.array([w / w0, h / h0], np.float32)
        pts = np.asarray(points_xy, np.float32).reshape(-1, 2) * self._scale
        query = np.stack([np.zeros(len(pts)), pts[:, 1], pts[:, 0]], axis=1).astype(np.float32)  # (t, y, x)
        with self._torch.inference_mode():
            video = self._frame(frame0)
            grids = self._model.get_feature_grids(video, is_training=False)
            q = self._torch.from_numpy(query)[None].to(self._device)
            self._query_features = self._model.get_query_features(
                video, is_training=False, query_points=q, feature_grids=grids
            )
        self._causal = self._model.construct_initial_causal_state(len(pts), len(self._query_features.resolutions) - 1)
        self._causal = [{k: v.to(self._device) for k, v in d.items()} for d in self._causal]

    def step(
        self, frame: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) float32 pixels and (N,) bool visibility on the new frame."""
        if self._query_features is None:
            raise RuntimeError("TapirOnlineTracker.step called before init")
        with self._torch.inference_mode():
            video = self._frame(frame)
            grids = self._model.get_feature_grids(video, is_training=False)
            out = self._model.estimate_trajectories(
                video.shape[-3:-1],
                is_training=False,
                feature_grids=grids,
                query_features=self._query_features,
                query_points_in_video=None,
                query_chunk_size=self._chunk,
                causal_context=self._causal,
                get_causal_context=True,
            )
            self._causal = out["causal_context"]
            tracks = out["tracks"][-1][0, :, 0].cpu().numpy()
            occ = self._torch.sigmoid(out["occlusion"][-1][0, :, 0])
            exp = self._torch.sigmoid(out["expected_dist"][-1][0, :, 0])
            visible = ((1 - occ) * (1 - exp) > self._threshold).cpu().numpy()
        return (tracks / self._scale).astype(np.float32), visible.astype(bool)


class CoTrackerOnlineTracker:
    """CoTracker3 online (``cotracker``): sliding windows of 2 x ``step`` frames.

    The model advances ``step`` (= window_len / 2) frames at a time, so this adapter buffers
    frames and runs the model each time ``step`` new frames have arrived; in between, it
    returns the latest estimate (latency up to ``step - 1`` frames).

    Args:
        checkpoint: CoTracker3 online checkpoint (params ``track.tracker.cotracker.checkpoint``).
        device: torch device string; window_len: the checkpoint's window length (16 for v3).
    """

    def __init__(self, checkpoint: str | Path | None, device: str, window_len: int):
        path = require_checkpoint("CoTracker3", "track.tracker.cotracker.checkpoint", checkpoint)
        predictor = require_package("CoTracker3", "cotracker.predictor", "pip install git+https://github.com/facebookresearch/co-tracker")
        import torch

        self._torch = torch
        self._device = torch.device(device)
        self._model = predictor.CoTrackerOnlinePredictor(checkpoint=str(path), window_len=window_len).to(self._device)
        self._frames: list[np.ndarray] = []
        self._points = np.zeros((0, 2), np.float32)
        self._visible = np.zeros(0, bool)
        self._first = True

    def init(
        self, frame0: np.ndarray, points_xy: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> None:
        """Queue the (N, 2) query points on frame 0; depth and mask unused."""
        self._points = np.asarray(points_xy, np.float32).reshape(-1, 2).copy()
        self._visible = np.ones(len(self._points), bool)
        self._frames = [np.asarray(frame0)]
        self._first = True
        q = np.concatenate([np.zeros((len(self._points), 1), np.float32), self._points], axis=1)  # (t, x, y)
        self._queries = self._torch.from_numpy(q)[None].to(self._device)

    def step(
        self, frame: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Latest (N, 2) float32 pixels and (N,) bool visibility (see the class docstring)."""
        if not self._frames:
            raise RuntimeError("CoTrackerOnlineTracker.step called before init")
        self._frames.append(np.asarray(frame))
        step = self._model.step
        if len(self._frames) % step == 0:
            window = np.stack(self._frames[-2 * step :])
            chunk = self._torch.from_numpy(window).to(self._device).float().permute(0, 3, 1, 2)[None]
            with self._torch.inference_mode():
                if self._first:
                    self._model(video_chunk=chunk, is_first_step=True, queries=self._queries)
                    self._first = False
                tracks, vis = self._model(video_chunk=chunk)
            self._points = tracks[0, -1].cpu().numpy().astype(np.float32)
            self._visible = vis[0, -1].cpu().numpy().astype(bool).reshape(-1)
            self._frames = self._frames[-2 * step :]
        return self._points.copy(), self._visible.copy()


def make_segmenter(params: SegmentationParams, intrinsics: Intrinsics, depth_scale: float) -> Segmenter:
    """A :class:`Segmenter` from params ``track.segmentation``.

    ``params.first_frame`` is one of :data:`FIRST_FRAME_BACKENDS`, ``params.propagation`` one
    of :data:`PROPAGATION_BACKENDS`; the classical one is built whenever either needs it.
    ``intrinsics`` and ``depth_scale`` (metres per depth unit) come from the recording.
    """
    if params.first_frame not in FIRST_FRAME_BACKENDS:
        raise ValueError(
            f"track.segmentation.first_frame: expected one of {FIRST_FRAME_BACKENDS}, got {params.first_frame!r}"
        )
    if params.propagation not in PROPAGATION_BACKENDS:
        raise ValueError(
            f"track.segmentation.propagation: expected one of {PROPAGATION_BACKENDS}, got {params.propagation!r}"
        )
    classical_backend = ClassicalSegmenter(params.classical, intrinsics, depth_scale)
    first: FirstFrameSegmenter
    if params.first_frame == "sam":
        first = SamFirstFrame(params.sam_checkpoint, params.sam_model_type, params.device)
    elif params.first_frame == "sam2":
        first = Sam2FirstFrame(params.sam2_checkpoint, params.sam2_config, params.device)
    else:
        first = classical_backend
    propagator: MaskPropagator
    if params.propagation == "cutie":
        propagator = CutiePropagator(params.cutie_checkpoint, params.device, params.cutie_max_internal_size)
    else:
        propagator = classical_backend
    return Segmenter(first, propagator)


def make_point_tracker(params: TrackerParams, depth_scale: float) -> PointTracker:
    """A :class:`PointTracker` from params ``track.tracker`` (``depth_scale`` from the recording)."""
    if params.backend == "lk":
        return LucasKanadeTracker(params.lk, depth_scale)
    if params.backend == "tapir":
        t = params.tapir
        return TapirOnlineTracker(
            t.checkpoint, params.device, tuple(t.resolution), t.visibility_threshold, t.query_chunk_size
        )
    if params.backend == "cotracker3":
        return CoTrackerOnlineTracker(params.cotracker.checkpoint, params.device, params.cotracker.window_len)
    raise ValueError(f"track.tracker.backend: expected one of {TRACKER_BACKENDS}, got {params.backend!r}")
