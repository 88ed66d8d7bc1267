"""Shared fixtures of the simulated-world tests: the shipped catalog and one short video per family."""

from __future__ import annotations

import dataclasses
import pytest

import dexknot.sim  # noqa: F401  (selects MUJOCO_GL=egl before mujoco is imported)
from dexknot.config import SynthHandParams, SynthParams
from dexknot.sim.synth import simulate_with_retries
from tests.conftest import CATALOG



def small_params(**changes) -> SynthParams:
    """Default synth params with the shipped catalog (absolute path) and few frames."""
    base = SynthParams(catalog=str(CATALOG), frames_per_video=4, workers=1)
    return dataclasses.replace(base, **changes)


@pytest.fixture(scope="session")
def videos(catalog):
    """One 4-frame video of bag01 per deformation family, hands not rendered (simulated once per session)."""
    params = small_params(hand=SynthHandParams(render=False))
    return {label: simulate_with_retries(catalog.bags["bag01"], label, params, 7, f"video_{i}", True)[0]
            for i, label in enumerate(("VC", "HC", "DC", "TF", "IF"))}


@pytest.fixture(scope="session")
def hand_video(catalog):
    """A 4-frame HC video of bag06 with rendered hands (occlusions)."""
    return simulate_with_retries(catalog.bags["bag06"], "HC", small_params(), 7, "video_9", True)[0]
