"""runtime.json read back into the perception settings: a bundle runs the perception it was trained with."""

from __future__ import annotations

import dataclasses

from dexknot.config import load_params
from dexknot.config.perception import KeypointGuardParams
from dexknot.deploy.settings import keypoint_settings, runtime_settings
from tests.conftest import REPO_ROOT


def _runtime() -> dict:
    return runtime_settings(load_params(REPO_ROOT / "params.yaml"), "dexknot")


def test_the_recorded_guard_is_the_one_the_robot_runs() -> None:
    runtime = _runtime()
    assert keypoint_settings(runtime).guard == KeypointGuardParams(**runtime["guard"])
    assert runtime["guard"]["hand_motion_sigma_m"] > 0 and runtime["guard"]["occlusion_step_m"] > 0


def test_a_guard_recorded_before_the_robot_checks_runs_without_them() -> None:
    runtime = _runtime()
    older = {key: value for key, value in runtime["guard"].items()
             if key not in ("hand_motion_sigma_m", "occlusion_step_m", "occlusion_skip_m")}
    older.update(max_step_m=0.05, local_radius_m=0.1)  # that time's gates, as recorded
    guard = keypoint_settings({**runtime, "guard": older}).guard
    assert guard.hand_motion_sigma_m == 0.0 and guard.occlusion_step_m == 0.0
    assert (guard.max_step_m, guard.local_radius_m) == (0.05, 0.1)
    assert guard.occlusion_skip_m == KeypointGuardParams().occlusion_skip_m  # unused with the test off


def test_a_bundle_from_before_the_guard_tracks_as_then() -> None:
    runtime = {key: value for key, value in _runtime().items() if key != "guard"}
    guard = keypoint_settings(runtime).guard
    assert not guard.enabled
    assert dataclasses.replace(guard, enabled=True, hand_motion_sigma_m=KeypointGuardParams().hand_motion_sigma_m,
                               occlusion_step_m=KeypointGuardParams().occlusion_step_m) == KeypointGuardParams()
