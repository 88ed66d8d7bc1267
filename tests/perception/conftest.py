"""Fixtures of the perception tests: the params.yaml schema defaults of the perception knobs."""

from __future__ import annotations

import pytest

from dexknot.config.perception import ClassicalSegmenterParams, LKTrackerParams


@pytest.fixture
def lk_params() -> LKTrackerParams:
    """The tracker knobs at their schema defaults (params.yaml track.tracker.lk)."""
    return LKTrackerParams()


@pytest.fixture
def seg_params() -> ClassicalSegmenterParams:
    """The classical segmenter knobs at their schema defaults (track.segmentation.classical)."""
    return ClassicalSegmenterParams()
