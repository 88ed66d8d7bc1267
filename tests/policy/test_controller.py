"""Receding-horizon controller on a real (tiny) diffusion policy: re-planning, ensembling, timing."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from dexknot.policy.controller import RecedingHorizonController, ensemble_weights, policy_chunk_fn
from dexknot.policy.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig

LIMITS = np.stack([np.full(26, -3.0), np.full(26, 3.0)], axis=1)


class RecordingPolicy:
    """The real policy adapter, plus a log of what it was asked and what it answered."""

    def __init__(self, n_obs_steps: int = 1) -> None:
        torch.manual_seed(0)
        config = DiffusionPolicyConfig(d_model=16, n_layers=1, n_heads=2, keypoint_hidden=(16,), state_hidden=(16,),
                                       n_obs_steps=n_obs_steps, num_inference_steps=2)
        policy = DiffusionPolicy(config, LIMITS).eval()
        # Perturb the zero-initialised output so chunks differ from call to call.
        with torch.no_grad():
            policy.net.action_out.weight.normal_(0.0, 0.5)
        self.predict = policy_chunk_fn(policy, generator=torch.Generator().manual_seed(0))
        self.histories: list[dict[str, np.ndarray]] = []
        self.chunks: list[np.ndarray] = []

    def __call__(self, history: dict[str, np.ndarray]) -> np.ndarray:
        self.histories.append(history)
        self.chunks.append(self.predict(history))
        return self.chunks[-1]


def observe(t: int) -> dict[str, np.ndarray]:
    return {"state": np.full(26, 0.01 * t, np.float32), "keypoints": np.full((10, 3), 0.1 * t, np.float32)}


def test_executes_n_action_steps_then_replans() -> None:
    policy = RecordingPolicy()
    controller = RecedingHorizonController(policy, observe, horizon=16, n_action_steps=8, budget_s=10.0)
    executed: list[np.ndarray] = []
    report = controller.run(20, executed.append)
    assert report.n_policy_calls == 3 and report.plan_steps == [0, 8, 16]
    for t, action in enumerate(executed):
        chunk_index, offset = divmod(t, 8)
        assert np.array_equal(action, policy.chunks[chunk_index][offset])
    # each plan saw the observation of its own step
    assert [h["keypoints"][0, 0, 0] for h in policy.histories] == pytest.approx([0.0, 0.8, 1.6])
    assert report.over_budget_steps == [] and len(report.step_times) == 20


def test_observation_history_is_padded_then_rolled() -> None:
    policy = RecordingPolicy(n_obs_steps=2)
    controller = RecedingHorizonController(policy, observe, n_action_steps=4, n_obs_steps=2)
    controller.run(5, lambda action: None)
    first, second = policy.histories
    assert first["state"].shape == (2, 26)
    assert first["state"][:, 0] == pytest.approx([0.0, 0.0])  # start: the first observation repeated
    assert second["state"][:, 0] == pytest.approx([0.03, 0.04])


def test_ensemble_weights_follow_act() -> None:
    weights = ensemble_weights(3, k=0.5)
    raw = np.exp(-0.5 * np.arange(3))
    assert weights == pytest.approx(raw / raw.sum())
    assert weights[0] > weights[1] > weights[2]  # oldest prediction weighs most
    assert ensemble_weights(1, 0.01) == pytest.approx([1.0])
    assert ensemble_weights(4, 0.0) == pytest.approx([0.25] * 4)


def test_temporal_ensembling_averages_overlapping_chunks() -> None:
    policy = RecordingPolicy()
    controller = RecedingHorizonController(policy, observe, horizon=16, n_action_steps=4, temporal_ensemble=True,
                                           ensemble_k=0.3)
    executed: list[np.ndarray] = []
    controller.run(20, executed.append)
    assert controller.report.plan_steps == [0, 4, 8, 12, 16]
    # step 13 is covered by the chunks planned at 0, 4, 8 and 12 (oldest first)
    predictions = np.stack([policy.chunks[i][13 - 4 * i] for i in range(4)])
    assert executed[13] == pytest.approx(ensemble_weights(4, 0.3) @ predictions)
    # step 17: the chunk from step 0 has expired; chunks from 4, 8, 12, 16 remain
    predictions = np.stack([policy.chunks[i][17 - 4 * i] for i in range(1, 5)])
    assert executed[17] == pytest.approx(ensemble_weights(4, 0.3) @ predictions)
    assert executed[0] == pytest.approx(policy.chunks[0][0])


def test_over_budget_steps_are_reported() -> None:
    ticks = iter(np.arange(0.0, 100.0, 0.05))  # every clock read advances 50 ms: each step takes 50 ms
    controller = RecedingHorizonController(RecordingPolicy(), observe, budget_s=0.04, clock=lambda: next(ticks))
    controller.run(3, lambda action: None)
    assert controller.report.over_budget_steps == [0, 1, 2]
    assert controller.report.summary()["over_budget"] == 3
    ticks = iter(np.arange(0.0, 100.0, 0.05))
    controller = RecedingHorizonController(RecordingPolicy(), observe, budget_s=0.06, clock=lambda: next(ticks))
    controller.run(2, lambda action: None)
    assert controller.report.over_budget_steps == [] and controller.report.plan_steps == [0]


def test_controller_refuses_bad_settings() -> None:
    with pytest.raises(ValueError, match="n_action_steps"):
        RecedingHorizonController(RecordingPolicy(), observe, horizon=16, n_action_steps=17)
    with pytest.raises(ValueError, match="plan_ahead_steps"):
        RecedingHorizonController(RecordingPolicy(), observe, horizon=16, n_action_steps=8, plan_ahead_steps=8)
    with pytest.raises(ValueError, match="plan_ahead_steps"):
        RecedingHorizonController(RecordingPolicy(), observe, horizon=16, n_action_steps=12, plan_ahead_steps=5)


# planning ahead ------------------------------------------------------------------------
class SlowPolicy(RecordingPolicy):
    """The recording policy, taking ``delay_s`` per plan and logging the thread it ran on."""

    def __init__(self, delay_s: float) -> None:
        super().__init__()
        self.delay_s = delay_s
        self.threads: list[str] = []

    def __call__(self, history: dict[str, np.ndarray]) -> np.ndarray:
        import threading

        self.threads.append(threading.current_thread().name)
        time.sleep(self.delay_s)
        return super().__call__(history)


def test_plan_ahead_keeps_the_boundaries_and_indexes_from_the_planned_observation() -> None:
    policy = RecordingPolicy()
    controller = RecedingHorizonController(policy, observe, horizon=16, n_action_steps=8, plan_ahead_steps=3)
    executed: list[np.ndarray] = []
    report = controller.run(20, executed.append)
    controller.close()
    assert report.plan_steps == [0, 8, 16]
    # the chunks taking over at 8 and 16 were planned from the observations of steps 5 and 13
    assert [h["keypoints"][0, 0, 0] for h in policy.histories] == pytest.approx([0.0, 0.5, 1.3])
    starts = [0, 5, 13]
    for t, action in enumerate(executed):
        chunk_index = t // 8
        assert np.array_equal(action, policy.chunks[chunk_index][t - starts[chunk_index]])
    rest = controller.planned_actions()
    assert np.array_equal(rest[1:], policy.chunks[2][20 - 13:])


def test_plan_ahead_is_bitwise_reproducible_whatever_the_thread_timing() -> None:
    runs = []
    for delay_s, execute_s in ((0.0, 0.0), (0.05, 0.0), (0.0, 0.01)):
        policy = SlowPolicy(delay_s)
        controller = RecedingHorizonController(policy, observe, horizon=16, n_action_steps=4, n_obs_steps=1,
                                               plan_ahead_steps=2, budget_s=10.0)
        executed: list[np.ndarray] = []
        controller.run(18, lambda action: (executed.append(action), time.sleep(execute_s)))  # noqa: B023
        controller.close()
        runs.append(np.stack(executed))
        assert policy.threads[0] == "MainThread" and all(n.startswith("chunk-planner") for n in policy.threads[1:])
    assert np.array_equal(runs[0], runs[1]) and np.array_equal(runs[0], runs[2])


def test_plan_ahead_step_does_not_wait_for_the_plan() -> None:
    # A plan takes 0.15 s; each step's execution 0.06 s: 3 steps ahead leave 0.18 s for it.
    policy = SlowPolicy(0.15)
    controller = RecedingHorizonController(policy, observe, horizon=16, n_action_steps=8, plan_ahead_steps=3)
    report = controller.run(17, lambda action: time.sleep(0.06))
    controller.close()
    assert report.plan_steps == [0, 8, 16]
    assert report.step_times[0] >= 0.15  # the first plan is synchronous
    assert max(report.step_times[1:]) < 0.1, report.step_times
    synchronous = RecedingHorizonController(SlowPolicy(0.15), observe, horizon=16, n_action_steps=8)
    assert min(synchronous.run(9, lambda action: None).step_times[i] for i in (0, 8)) >= 0.15


def test_reset_drops_a_plan_in_flight() -> None:
    policy = SlowPolicy(0.05)
    controller = RecedingHorizonController(policy, observe, horizon=16, n_action_steps=4, plan_ahead_steps=1)
    controller.run(3, lambda action: None)  # step 3 launched the plan for step 4
    controller.reset()
    executed: list[np.ndarray] = []
    controller.run(5, executed.append)
    controller.close()
    assert controller.report.plan_steps == [0, 4]
    # a fresh synchronous first plan (the dropped one ran, or was cancelled before it started)
    assert len(policy.chunks) in (3, 4) and np.array_equal(executed[0], policy.chunks[-2][0])
    assert np.array_equal(executed[4], policy.chunks[-1][4 - 3])
    with pytest.raises(RuntimeError, match="closed"):
        controller.run(4, lambda action: None)


def test_a_long_episode_keeps_exact_counts_and_bounded_timings(monkeypatch) -> None:
    from dexknot.policy import controller as controller_module

    monkeypatch.setattr(controller_module, "TIMED_STEPS_KEPT", 5)
    report = controller_module.ControllerReport(budget_s=0.5)
    for step in range(23):
        report.record_step(step, 1.0 if step % 2 else 0.1)
        report.record_plan(step)
    summary = report.summary()
    assert summary["steps"] == 23 and summary["policy_calls"] == 23 and summary["over_budget"] == 11
    assert len(report.step_times) <= 10 and report.plan_steps[-1] == 22 and report.over_budget_steps[-1] == 21
