"""Receding-horizon execution of action chunks, the same in simulation and on the robot.

Every ``n_action_steps`` control steps the controller asks the policy for a chunk of
``H`` actions from the latest observation(s) and executes the next ones from it
("predict H, execute n, re-plan"). With temporal ensembling (ACT, Zhao et al. 2023)
the action for step t is instead a weighted mean of every stored chunk that covers t,
weights ``exp(-k * i)`` with i = 0 for the oldest prediction, so older predictions
count more and the executed trajectory changes smoothly (ACT queries every step:
``n_action_steps = 1``).

The controller gets its observation from a provider callable per step (keypoint
tracker, re-identification, simulator), keeps the last ``n_obs_steps`` of them, and
times each step (observation + planning + ensembling, not the execution callback,
which is the simulator's or the robot driver's business); steps over ``budget_s`` are
logged and reported.

Planning ahead (``plan_ahead_steps = k > 0``): the chunk that takes over at a boundary step
``b`` (a multiple of ``n_action_steps``, as without planning ahead) is planned from the
observation history of step ``b - k``, on a planner thread that starts at step ``b - k`` and runs
while steps ``b - k .. b - 1`` execute the previous chunk; step ``b`` collects it (waiting only if it
is not done) and executes its row ``k``, the action for step ``b`` counted from the observation
the chunk was planned on (as Diffusion Policy skips the actions whose time has passed). So a
control step costs observation plus bookkeeping, the chunk boundaries are the same as with
``k = 0``, and the result depends on ``k`` but not on thread timing: the history is copied at
``b - k``, one plan is in flight at a time and the policy (with its seeded generator) is called in
the same order, so two runs with the same ``k`` and seed (the evaluation and the runtime) give the
same actions bit for bit. ``k = 0`` is the synchronous behaviour (the plan at ``b`` sees ``b``'s
observation). The first chunk (step 0) is always planned synchronously: there is no earlier
observation.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from dexknot.policy.diffusion_policy import DiffusionPolicy

logger = logging.getLogger(__name__)

Observation = Mapping[str, np.ndarray]
# obs history (each field stacked to (n_obs_steps, ...)) -> chunk (H, action_dim)
ChunkPolicy = Callable[[dict[str, np.ndarray]], np.ndarray]


def ensemble_weights(n: int, k: float) -> np.ndarray:
    """ACT's normalised weights for ``n`` predictions of one step, oldest first: ``exp(-k i) / sum``."""
    if n < 1:
        raise ValueError(f"ensemble_weights: need n >= 1, got {n}")
    weights = np.exp(-k * np.arange(n, dtype=np.float64))
    return weights / weights.sum()


def policy_chunk_fn(policy: DiffusionPolicy, generator: torch.Generator | None = None,
                    num_inference_steps: int | None = None, device: str | torch.device = "cpu") -> ChunkPolicy:
    """Adapt a :class:`DiffusionPolicy` to the controller: unbatched numpy history in, ``(H, A)`` numpy out."""

    def predict(history: dict[str, np.ndarray]) -> np.ndarray:
        obs = {name: torch.as_tensor(np.asarray(value), device=device)[None] for name, value in history.items()}
        chunk = policy.predict_action_chunk(obs, generator=generator, num_inference_steps=num_inference_steps)
        return chunk[0].cpu().numpy()

    return predict


# Steps whose timings a report keeps: a robot's episode may run for hours at 10 Hz, and the runtime
# must not grow with it. The counts stay exact; the lists hold the latest steps.
TIMED_STEPS_KEPT = 10_000


@dataclass
class ControllerReport:
    """Timing of the steps since the last reset (seconds): exact counts, the latest
    :data:`TIMED_STEPS_KEPT` steps' times and plan / over-budget steps."""

    step_times: list[float] = field(default_factory=list)
    plan_steps: list[int] = field(default_factory=list)
    over_budget_steps: list[int] = field(default_factory=list)
    budget_s: float = 0.1
    n_steps: int = 0
    n_policy_calls: int = 0
    n_over_budget: int = 0

    def record_step(self, step: int, elapsed: float) -> bool:
        """Count step ``step`` that took ``elapsed`` seconds; True when it was over the budget."""
        self.n_steps += 1
        _append_bounded(self.step_times, elapsed)
        over = elapsed > self.budget_s
        if over:
            self.n_over_budget += 1
            _append_bounded(self.over_budget_steps, step)
        return over

    def record_plan(self, step: int) -> None:
        self.n_policy_calls += 1
        _append_bounded(self.plan_steps, step)

    def summary(self) -> dict[str, Any]:
        times = np.asarray(self.step_times) if self.step_times else np.zeros(1)
        return {"steps": self.n_steps, "policy_calls": self.n_policy_calls, "budget_s": self.budget_s,
                "over_budget": self.n_over_budget, "over_budget_steps": list(self.over_budget_steps),
                "step_s_median": float(np.median(times)), "step_s_p95": float(np.percentile(times, 95)),
                "step_s_max": float(times.max())}


def _append_bounded(values: list, value: Any) -> None:
    values.append(value)
    if len(values) > 2 * TIMED_STEPS_KEPT:  # trimmed in halves: amortised O(1) per step
        del values[:-TIMED_STEPS_KEPT]


class RecedingHorizonController:
    """Closed-loop executor of a chunking policy.

    Args:
        policy: history dict (each field ``(n_obs_steps, ...)``) -> chunk ``(H, action_dim)``;
            see :func:`policy_chunk_fn`.
        observe: called once per step with the step index; returns the observation dict
            (``state`` plus the policy's observation field, unbatched).
        horizon: H, actions per chunk.
        n_action_steps: steps between re-plans (1 <= n <= H).
        n_obs_steps: observations the policy sees; at the start the first one is repeated.
        temporal_ensemble: average overlapping chunks (ACT) instead of executing the latest.
        ensemble_k: ACT's k in ``exp(-k i)``.
        budget_s: per-step time budget (default 100 ms = 10 Hz control).
        plan_ahead_steps: k, steps before each boundary at which its chunk is planned on the
            planner thread (0: at the boundary, synchronously); ``0 <= k < n_action_steps`` and
            ``k + n_action_steps <= horizon`` (the chunk must cover the steps it executes).
        clock: time source (seconds), replaceable for tests.

    With ``plan_ahead_steps > 0`` call :meth:`close` (or :meth:`reset`) when done, to wait for a plan in flight.
    """

    def __init__(self, policy: ChunkPolicy, observe: Callable[[int], Observation], horizon: int = 16,
                 n_action_steps: int = 8, n_obs_steps: int = 1, temporal_ensemble: bool = False,
                 ensemble_k: float = 0.01, budget_s: float = 0.1, plan_ahead_steps: int = 0,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        if not 1 <= n_action_steps <= horizon:
            raise ValueError(f"controller: n_action_steps must be in 1..horizon ({horizon}), got {n_action_steps}")
        if not 0 <= plan_ahead_steps < n_action_steps or plan_ahead_steps + n_action_steps > horizon:
            raise ValueError(f"controller: plan_ahead_steps must be in 0..n_action_steps - 1 ({n_action_steps - 1}) "
                             f"with plan_ahead_steps + n_action_steps <= horizon ({horizon}), got {plan_ahead_steps}")
        if n_obs_steps < 1:
            raise ValueError(f"controller: n_obs_steps must be >= 1, got {n_obs_steps}")
        if budget_s <= 0:
            raise ValueError(f"controller: budget_s must be > 0, got {budget_s}")
        self.policy = policy
        self.observe = observe
        self.horizon = horizon
        self.n_action_steps = n_action_steps
        self.n_obs_steps = n_obs_steps
        self.temporal_ensemble = temporal_ensemble
        self.ensemble_k = ensemble_k
        self.budget_s = budget_s
        self.plan_ahead_steps = plan_ahead_steps
        self.clock = clock
        self._planner = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="chunk-planner")
                         if plan_ahead_steps else None)
        self._pending: tuple[int, Future] | None = None
        self.reset()

    def _drop_pending(self) -> None:
        if self._pending is not None:
            _, future = self._pending
            self._pending = None
            future.cancel()
            # A plan already running is let finish (the policy is not thread-safe); its result is dropped.
            if not future.cancelled() and future.exception() is not None:
                logger.debug("dropped plan failed: %s", future.exception())

    def close(self) -> None:
        """Wait for a plan in flight and stop the planner thread."""
        self._drop_pending()
        if self._planner is not None:
            self._planner.shutdown(wait=True)
            self._planner = None

    def reset(self) -> None:
        """Forget observations, chunks and timings (start of an episode); a plan in flight is waited for and dropped."""
        self._drop_pending()
        self.t = 0
        self._history: deque[Observation] = deque(maxlen=self.n_obs_steps)
        # (planning step, chunk (H, A)) for every chunk that may still cover a future step
        self._chunks: deque[tuple[int, np.ndarray]] = deque()
        self.report = ControllerReport(budget_s=self.budget_s)

    def _stacked_history(self) -> dict[str, np.ndarray]:
        frames = list(self._history)
        frames = [frames[0]] * (self.n_obs_steps - len(frames)) + frames
        return {name: np.stack([np.asarray(frame[name]) for frame in frames]) for name in frames[-1]}

    def _checked(self, chunk: Any) -> np.ndarray:
        chunk = np.asarray(chunk)
        if chunk.ndim != 2 or chunk.shape[0] < self.horizon:
            raise ValueError(f"controller: policy returned shape {chunk.shape}, expected ({self.horizon}, action_dim)")
        return chunk[: self.horizon]

    def _plan(self) -> None:
        self._chunks.append((self.t, self._checked(self.policy(self._stacked_history()))))
        self.report.record_plan(self.t)

    def _plan_ahead(self) -> None:
        """At step ``b - k``: launch, on the planner thread, the plan of the chunk that takes over at ``b``."""
        if self._planner is None:
            raise RuntimeError("controller: closed; create a new one to plan ahead")
        self._pending = (self.t, self._planner.submit(self.policy, self._stacked_history()))

    def _collect(self) -> None:
        """At boundary ``b``: the chunk planned at ``b - k`` (waits if it is not done), indexed from ``b - k``."""
        if self._pending is None:
            raise RuntimeError(f"controller: no plan in flight at boundary step {self.t}")
        planned_at, future = self._pending
        self._pending = None
        self._chunks.append((planned_at, self._checked(future.result())))
        self.report.record_plan(self.t)

    def _action(self) -> np.ndarray:
        while self._chunks and self._chunks[0][0] + self.horizon <= self.t:
            self._chunks.popleft()
        if not self.temporal_ensemble:
            start, chunk = self._chunks[-1]
            return chunk[self.t - start]
        predictions = np.stack([chunk[self.t - start] for start, chunk in self._chunks])
        return ensemble_weights(len(predictions), self.ensemble_k) @ predictions

    def planned_actions(self) -> np.ndarray:
        """After :meth:`step`: the rest of the latest chunk from the step just taken on, ``(n, action_dim)``.

        Row 0 is the action :meth:`step` returned (ensembled when temporal ensembling is on).
        """
        if not self._chunks or self.t == 0:
            raise RuntimeError("controller: planned_actions() needs a step() first")
        start, chunk = self._chunks[-1]
        rest = np.array(chunk[self.t - 1 - start:], copy=True)
        rest[0] = self._last_action
        return rest

    def step(self) -> np.ndarray:
        """Observe, re-plan if due, and return the action ``(action_dim,)`` for this step."""
        start = self.clock()
        self._history.append(self.observe(self.t))
        boundary = self.t % self.n_action_steps == 0
        if boundary and (self.plan_ahead_steps == 0 or self.t == 0):
            self._plan()
        elif boundary:
            self._collect()
        if self.plan_ahead_steps and (self.t + self.plan_ahead_steps) % self.n_action_steps == 0:
            self._plan_ahead()
        action = self._action()
        self._last_action = action
        elapsed = self.clock() - start
        if self.report.record_step(self.t, elapsed):
            logger.warning("control step %d took %.1f ms (budget %.1f ms)", self.t, 1e3 * elapsed,
                           1e3 * self.budget_s)
        self.t += 1
        return action

    def run(self, n_steps: int, execute: Callable[[np.ndarray], Any],
            should_stop: Callable[[], bool] | None = None) -> ControllerReport:
        """Run ``n_steps`` steps (or until ``should_stop()``), handing each action to ``execute``."""
        for _ in range(n_steps):
            if should_stop is not None and should_stop():
                break
            execute(self.step())
        return self.report
