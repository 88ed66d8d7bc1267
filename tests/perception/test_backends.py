"""Learned back-ends: the factories and the clear errors when package or checkpoint is missing."""

from __future__ import annotations

import dataclasses
import importlib.util

import pytest
from tests.perception.perception_synth import CX, CY, DEPTH_SCALE, FX, FY

from dexknot.core.camera import Intrinsics

from dexknot.config.perception import SegmentationParams, TrackerParams
from dexknot.perception.backends import (
    BackendUnavailableError,
    CoTrackerOnlineTracker,
    CutiePropagator,
    Sam2FirstFrame,
    SamFirstFrame,
    TapirOnlineTracker,
    make_point_tracker,
    make_segmenter,
)
from dexknot.perception.point_tracking import LucasKanadeTracker, PointTracker
from dexknot.perception.segmentation import ClassicalSegmenter, Segmenter

K = Intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, width=640, height=480)

BUILDERS = {
    "SAM": (lambda ckpt: SamFirstFrame(ckpt, "vit_b", "cpu"), "segment_anything"),
    "SAM2": (lambda ckpt: Sam2FirstFrame(ckpt, "configs/sam2.1/sam2.1_hiera_s.yaml", "cpu"), "sam2"),
    "Cutie": (lambda ckpt: CutiePropagator(ckpt, "cpu", 480), "cutie"),
    "TAPIR": (lambda ckpt: TapirOnlineTracker(ckpt, "cpu", (256, 256), 0.5, 64), "tapnet"),
    "CoTracker3": (lambda ckpt: CoTrackerOnlineTracker(ckpt, "cpu", 16), "cotracker"),
}


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_missing_checkpoint_is_named(name, tmp_path):
    build, _ = BUILDERS[name]
    missing = tmp_path / "weights.pt"
    with pytest.raises(BackendUnavailableError, match=f"{name} back-end: checkpoint file .*weights.pt.*does not exist"):
        build(missing)
    with pytest.raises(BackendUnavailableError, match=f"{name} back-end: no checkpoint given; set params field"):
        build(None)


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_missing_package_is_named(name, tmp_path):
    build, package = BUILDERS[name]
    if importlib.util.find_spec(package) is not None:
        pytest.skip(f"{package} is installed here")
    ckpt = tmp_path / "weights.pt"
    ckpt.write_bytes(b"not a real checkpoint")
    with pytest.raises(BackendUnavailableError, match=f"needs the Python package '{package}'"):
        build(ckpt)


def test_factories_default_to_classical():
    seg = make_segmenter(SegmentationParams(), K, DEPTH_SCALE)
    assert isinstance(seg, Segmenter) and isinstance(seg.first, ClassicalSegmenter) and seg.first is seg.propagator
    assert seg.first.depth_scale == DEPTH_SCALE
    tracker = make_point_tracker(TrackerParams(), DEPTH_SCALE)
    assert isinstance(tracker, LucasKanadeTracker) and isinstance(tracker, PointTracker)


def test_factories_reject_unknown_names_and_route_to_learned():
    seg, trk = SegmentationParams(), TrackerParams()
    with pytest.raises(ValueError, match="track.segmentation.first_frame"):
        make_segmenter(dataclasses.replace(seg, first_frame="magic"), K, DEPTH_SCALE)
    with pytest.raises(ValueError, match="track.segmentation.propagation"):
        make_segmenter(dataclasses.replace(seg, propagation="magic"), K, DEPTH_SCALE)
    with pytest.raises(ValueError, match="track.tracker.backend"):
        make_point_tracker(dataclasses.replace(trk, backend="magic"), DEPTH_SCALE)
    with pytest.raises(BackendUnavailableError, match="track.segmentation.cutie_checkpoint"):
        make_segmenter(dataclasses.replace(seg, propagation="cutie"), K, DEPTH_SCALE)
    with pytest.raises(BackendUnavailableError, match="track.segmentation.sam_checkpoint"):
        make_segmenter(dataclasses.replace(seg, first_frame="sam"), K, DEPTH_SCALE)
    with pytest.raises(BackendUnavailableError, match="track.tracker.tapir.checkpoint"):
        make_point_tracker(dataclasses.replace(trk, backend="tapir"), DEPTH_SCALE)
    with pytest.raises(BackendUnavailableError, match="track.tracker.cotracker.checkpoint"):
        make_point_tracker(dataclasses.replace(trk, backend="cotracker3"), DEPTH_SCALE)
