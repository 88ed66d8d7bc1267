"""The robot client drives the simulated robot through a real ``dexknot serve`` and repeats the in-process trial.

The bundle holds a tiny freshly initialised policy and encoder (:mod:`tests.deploy.bundle_data`) with a
reference observation made from the trial's own first head-camera frame, so identification finds the
keypoints; the same files are the in-process evaluation's policy and encoder.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from dexknot.config import load_params
from dexknot.evaluation.closed_loop import simulate_trial
from dexknot.perception.geometry import build_cloud
from dexknot.runtime.protocol import ProtocolError, packb, parse_observation, unpackb
from dexknot.runtime.robot_client import client_trial, wire_observation
from tests.deploy.bundle_data import make_bundle
from tests.runtime.server_process import REPO, ServerProcess

STEPS = 12  # three re-plans of the tiny policy (n_action_steps 4)
TEST_OVERRIDES = [f"robot_client.steps={STEPS}", "demos.identify_cloud.n_points=512",
                  "demos.identify_cloud.min_points=64"]


class FirstFrame:
    """A commander that keeps the first observation and holds the measured posture."""

    def __init__(self, camera):
        self.camera, self.observation, self.keypoint_errors = camera, None, []

    def command(self, observation):
        self.observation = self.observation or observation
        return observation.qpos

    def after_step(self, world) -> None:
        """Nothing to record."""


@pytest.fixture(scope="module")
def trial_setup(tmp_path_factory):
    """(params file, bundle, first frame with its camera) of the client's default trial."""
    root = tmp_path_factory.mktemp("robot_client")
    params = load_params(REPO / "params.yaml", TEST_OVERRIDES)
    spec, ctx = client_trial(params, params.robot_client, "dexknot")
    first = simulate_trial(spec, dataclasses.replace(ctx, steps=1),
                           lambda world, rng, camera: FirstFrame(camera), render=True).commander
    camera, observation = first.camera, first.observation
    cloud = build_cloud(observation.depth, None, camera.intrinsics, camera.depth_scale, camera.camera_to_base,
                        params.demos.identify_cloud, np.random.default_rng(0))
    bundle = make_bundle(root, identify_cloud=params.demos.identify_cloud, safety={"watchdog_s": 60.0},
                         reference_cloud=cloud.points)
    (root / "policies").mkdir()
    (root / "policies" / "dexknot").symlink_to(root / "policy_export")
    config = OmegaConf.load(REPO / "params.yaml")
    for key, value in {"demos.encoder_checkpoint": str(root / "encoder" / "encoder.safetensors"),
                       "demos.reference": str(root / "encoder" / "reference.npz"),
                       "evaluate.policy_dir": str(root / "policies"), "robot_client.result": str(root / "result.json"),
                       **dict(item.split("=", 1) for item in TEST_OVERRIDES)}.items():
        OmegaConf.update(config, key, value)
    OmegaConf.save(config, root / "params.yaml")
    return root / "params.yaml", bundle, observation, camera


def test_wire_observation_passes_the_runtime_checks_unchanged(trial_setup) -> None:
    _, _, observation, camera = trial_setup
    obs = parse_observation(unpackb(packb(wire_observation(observation, camera, 7))), 26, needs_camera=True)
    assert obs.episode_start and obs.episode_seed == 7
    assert np.array_equal(obs.state, observation.qpos) and obs.state.dtype == np.float64
    assert np.array_equal(obs.rgb, observation.rgb) and np.array_equal(obs.depth, observation.depth)
    assert obs.intrinsics.tolist() == [camera.intrinsics.fx, camera.intrinsics.fy, camera.intrinsics.cx,
                                       camera.intrinsics.cy]
    later = dataclasses.replace(observation, step=1)
    assert "episode_seed" not in wire_observation(later, camera, 7)


@pytest.mark.parametrize("seed", [-1, 2**63, True, 1.5])
def test_bad_episode_seed_is_rejected(trial_setup, seed) -> None:
    _, _, observation, camera = trial_setup
    frame = {**wire_observation(observation, camera, 0), "episode_seed": seed}
    with pytest.raises(ProtocolError, match="episode_seed"):
        parse_observation(unpackb(packb(frame)), 26, needs_camera=True)


def test_client_through_the_runtime_repeats_the_in_process_trial(trial_setup, tmp_path) -> None:
    params_file, bundle, _, _ = trial_setup
    server = ServerProcess(bundle, tmp_path / "server.log")
    try:
        server.wait_ready()
        env = {**os.environ, "PYTHONPATH": f"{REPO / 'src'}{os.pathsep}{REPO}"}
        run = subprocess.run([sys.executable, "-m", "dexknot.cli", "--params", str(params_file), "robot-client",
                              "--sim", "--fast", "--port", str(server.port), "--compare"],
                             cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    finally:
        server.kill()
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(Path(params_file.parent / "result.json").read_text())
    assert result == json.loads(run.stdout)
    runtime, compare = result["runtime"], result["compare"]
    assert result["steps"] == STEPS and result["unstable"] is None
    assert runtime["holds"] == 0 and runtime["bundle_versions"] == [runtime["bundle_version"]]
    assert 0 < runtime["latency_ms_p50"] <= runtime["latency_ms_p99"] <= runtime["latency_ms_max"]
    # Same start state, seeds, perception code and single-threaded torch: bitwise the same episode.
    assert compare["actions_equal"] and compare["qpos_equal"], compare
    assert compare["same_steps"] and compare["same_success"] and compare["same_stage"]
    assert compare["in_process"]["stage_reached"] == result["stage_reached"]
    assert compare["actions_max_abs_diff"] == 0.0
    assert compare["in_process"]["keypoint_error_m"] is not None  # the keypoint perception ran in process
