"""Fixtures of the perception tests: the knobs proposed as params.yaml defaults."""

from __future__ import annotations

import pytest

from dexknot.perception.point_tracking import LKTrackerParams
from dexknot.perception.segmentation import ClassicalSegmenterParams


@pytest.fixture
def lk_params() -> LKTrackerParams:
    """The tracker knobs proposed as params.yaml defaults (track.tracker)."""
    return LKTrackerParams(
        win_size=21,
        max_level=3,
        max_iterations=30,
        epsilon=0.01,
        fb_threshold_px=1.0,
        patch_radius=7,
        reanchor_radius=3,
        reanchor_ncc=0.85,
        visible_ncc=0.6,
        recovery_radius=24,
        recovery_ncc=0.85,
        depth_jump_m=0.03,
        depth_window_radius=2,
        depth_min_valid=3,
        depth_scale=0.001,
        mask_margin_px=3,
    )


@pytest.fixture
def seg_params() -> ClassicalSegmenterParams:
    """The knobs proposed as params.yaml defaults (track.segmentation)."""
    return ClassicalSegmenterParams(
        depth_scale=0.001,
        max_depth_m=2.0,
        plane_distance_m=0.005,
        plane_ransac_iterations=200,
        plane_sample_points=5000,
        plane_refit_every=10,
        min_height_m=0.01,
        colour_bins=(8, 16, 16),
        colour_smoothing_bins=1.0,
        colour_prior=1e-4,
        grabcut_iterations=3,
        seed_radius_px=6,
        colour_threshold=0.5,
        morph_radius_px=2,
        box_min_inside_fraction=0.6,
        propagate_margin_px=15,
        min_area_px=200,
        seed=0,
    )
