"""Closed-loop trials through the shared episode loop: the oracle gets further than random actions; the tug decides."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from dexknot.config import load_params
from dexknot.core.parallel import run_tasks
from dexknot.core.seeds import stage_seed
from dexknot.evaluation.closed_loop import (RENDER_THREADS, PolicyCommander, TrialSpec, eval_context, init_worker,
                                            params_context, plan_trials, run_trial, run_trials, worker_environment)
from dexknot.policy.demo_preprocess import episode_inputs
from dexknot.sim.episode import StepObservation

# The e2e test's expert cell: bag04 VC, 80 steps, demo seed of root seed 0, attempt 2.
# thread_hook, tugged from its hooks: the recorded regression below predates the clasp as the default plan.
ORACLE_OVERRIDES = ["expert.steps=80", "evaluate.steps=80", "expert.script.plan=thread_hook", "knot.tug_from=S3"]


@pytest.fixture(scope="module")
def context():
    params = load_params("params.yaml", ORACLE_OVERRIDES)
    inputs = episode_inputs(params.demos, params.track.tracker, params.track.keypoints, 0, params.robot,
                            similarity_threshold=params.encoder.similarity_threshold)
    return eval_context(params.evaluate, params.synth, params.expert.script, params.robot, params.knot, inputs,
                        stage_seed(0, "synth.demos"), record_rollouts=False,
                        max_joint_step=params.deploy.safety.max_joint_step)


def test_oracle_gets_further_than_random_and_the_tug_decides_both(context) -> None:
    specs = [TrialSpec("oracle", "seen", "bag04", "VC", 2), TrialSpec("random", "seen", "bag04", "VC", 0)]
    oracle, random = run_trials(specs, context, workers=1, progress=False)
    assert oracle["reached"]["S1"] and oracle["stage_reached"] > random["stage_reached"], oracle
    # Recorded before the knot check's solid angles were batched (issue 20): the same stages and last tug.
    assert oracle["stage_reached"] == 1 and oracle["steps"] == 80 and oracle["tug"]["min_distance"] == 0.0918, oracle
    assert not random["success"] and random["stage_reached"] == 0, random
    # A trial that ran to its end without a knot was tugged once more at the end, and came apart.
    for trial in (oracle, random):
        if trial["unstable"] is None and not trial["success"]:
            assert trial["tug"] is not None and not trial["tug"]["holds"]
    assert random["controller"]["policy_calls"] >= 1
    # The oracle's log: both hands on their own handles at step 16; the left lets go and regrasps the right one.
    assert [(e["step"], e["side"], e["kind"], e["handle"]) for e in oracle["grasps"]] == [
        (16, "left", "grasp", "left"), (16, "right", "grasp", "right"), (47, "left", "release", "left"),
        (59, "left", "grasp", "right")], oracle["grasps"]
    # Random commands pinch at nothing: misses, never a weld.
    assert random["grasps"] and {e["kind"] for e in random["grasps"]} == {"miss"}


def test_trials_are_reproducible(context) -> None:
    spec = TrialSpec("random", "unseen", "bag08", "TF", 0)
    first, second = run_trial(spec, context), run_trial(spec, context)
    for key in ("success", "stage_reached", "unstable", "steps"):
        assert first[key] == second[key]


def test_plan_covers_methods_splits_bags_states_and_trials() -> None:
    params = load_params("params.yaml", ["evaluate.methods=[oracle,random]", "evaluate.bags_per_set=2",
                                         "evaluate.deformations=[VC,TF]", "evaluate.trials=3"])
    specs = plan_trials(params.evaluate)
    assert len(specs) == 2 * 2 * 2 * 2 * 3
    assert {s.bag_id for s in specs if s.split == "seen"} == {"bag04", "bag06"}
    assert {s.bag_id for s in specs if s.split == "unseen"} == {"bag08", "bag09"}
    assert len({(s.method, s.cell, s.trial) for s in specs}) == len(specs)


def test_ground_truth_keypoints_reach_the_policy_without_the_encoder(context) -> None:
    seen = []

    def chunk_policy(history):
        seen.append({name: value.copy() for name, value in history.items()})
        return np.zeros((4, 26), np.float32)

    # No encoder checkpoint is read: the diagnosis runs even before train_encoder.
    perception = dataclasses.replace(context.perception, keypoint_source="ground_truth",
                                     encoder_checkpoint="missing/encoder")
    commander = PolicyCommander(chunk_policy, "keypoints", 4, 2, 1, False, 10.0, perception=perception)
    truth = np.random.default_rng(0).normal(size=(10, 3))
    image = np.zeros((8, 8, 3), np.uint8)
    commander.command(StepObservation(0, np.zeros(26), truth, image, np.zeros((8, 8), np.uint16)))
    np.testing.assert_array_equal(seen[0]["keypoints"].reshape(-1, 10, 3)[-1], truth.astype(np.float32))
    # Every true keypoint is valid, as the demos stage stores ground-truth keypoints.
    np.testing.assert_array_equal(seen[0]["keypoints_valid"], np.ones((1, 10), np.float32))
    assert commander.keypoint_errors == [pytest.approx(0.0, abs=1e-6)]


def _thread_settings(_: int) -> dict[str, str | None]:
    """In a pool worker: the thread settings its libraries read."""
    import cv2
    import torch

    return {**{name: os.environ.get(name) for name in worker_environment(1, 1)},
            "cv2": cv2.getNumThreads(), "torch": torch.get_num_threads()}


def test_workers_pin_their_render_and_library_threads() -> None:
    # One core per worker (or less): llvmpipe rasterises in the worker's own thread (0), no helper thread.
    assert worker_environment(2, 2)[RENDER_THREADS] == "0"
    assert worker_environment(1, 2)[RENDER_THREADS] == "2"
    assert worker_environment(3, 2)[RENDER_THREADS] == "0"
    assert worker_environment(4, 16)[RENDER_THREADS] == "4"
    before = os.environ.get(RENDER_THREADS)
    expected = worker_environment(2, os.cpu_count() or 1)
    seen = run_tasks(_thread_settings, [(0,), (1,)], workers=2, initializer=init_worker, environment=expected,
                     progress=False)
    for settings in seen:
        assert {name: settings[name] for name in expected} == expected
        assert settings["cv2"] == 1 and settings["torch"] == 1
    assert os.environ.get(RENDER_THREADS) == before


TIMING_KEYS = ("seconds", "phase_seconds", "phase_cpu_seconds")


def _without_timing(trial: dict) -> dict:
    return {k: (v["policy_calls"] if k == "controller" else v) for k, v in trial.items() if k not in TIMING_KEYS}


@pytest.mark.slow
def test_a_local_ray_cluster_gives_the_process_pool_table(context) -> None:
    pytest.importorskip("ray")
    specs = [TrialSpec("oracle", "seen", "bag04", "VC", 2), TrialSpec("random", "seen", "bag04", "VC", 0),
             TrialSpec("random", "unseen", "bag08", "TF", 0)]
    pool = run_trials(specs, context, workers=2, progress=False)
    on_ray = run_trials(specs, context, workers=2, progress=False, ray_address="local")
    assert [_without_timing(t) for t in on_ray] == [_without_timing(t) for t in pool]


def test_plan_ahead_steps_reach_the_controller() -> None:
    params = load_params("params.yaml", ORACLE_OVERRIDES + ["policy.control.plan_ahead_steps=3"])
    assert params_context(params, record_rollouts=False).plan_ahead_steps == 3
    commander = PolicyCommander(lambda history: np.zeros((4, 26), np.float32), None, 4, 2, 1, False, 10.0,
                                plan_ahead_steps=1)
    assert commander.controller.plan_ahead_steps == 1
    commander.controller.close()
