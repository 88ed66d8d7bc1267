"""The robot client example (``dexknot robot-client --sim``): the simulated robot driven through the runtime.

A real robot's control loop in small: every control step it reads the joint encoders and the
head RGB-D camera, sends them to a running ``dexknot serve`` over the openpi websocket protocol
with the unmodified ``openpi-client`` (:class:`openpi_client.websocket_client_policy.WebsocketClientPolicy`),
and applies row 0 of the returned action chunk as the joint position targets of this step. The
runtime plans the chunks (receding horizon), so the client sends every step and never
executes stale rows itself; that is exactly how the in-process evaluation's controller
applies its chunks. Here the robot and camera are the simulated world of the closed-loop
evaluation, through the same episode loop (:func:`dexknot.evaluation.closed_loop.simulate_trial`):
the start state and the policy seed (sent as ``episode_seed`` on the first frame) are those of the
evaluation trial (bag, deformation, trial index), and the knot check (the tug) scores the episode.
So :func:`compare_in_process` can run that trial in process, with the runtime's DDIM steps and
safety filter, and check that both give the same actions, joint trajectory and knot result.

On a real robot, replace the simulated world by the robot's driver: the observation keys
and units are in :mod:`dexknot.runtime.protocol`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dexknot.config import Params, RobotClientParams
from dexknot.core.errors import DexKnotError
from dexknot.core.joints import N_JOINTS
from dexknot.evaluation.closed_loop import (EvalContext, TrialSpec, commander_factory, episode_seed, init_worker,
                                            params_context, simulate_trial, trial_result)
from dexknot.sim.catalog import load_catalog
from dexknot.sim.episode import HeadCameraInfo, SimulatedEpisode, StepObservation

log = logging.getLogger(__name__)


class RobotClientError(DexKnotError, RuntimeError):
    """The runtime's reply cannot be applied, or the episode cannot be set up (names what is wrong)."""


def wire_observation(observation: StepObservation, camera: HeadCameraInfo, seed: int) -> dict[str, Any]:
    """The protocol observation of one step (:mod:`dexknot.runtime.protocol`); the first step starts the
    episode and carries ``episode_seed``. The state goes as float64, so the runtime's safety filter starts
    from the same measured state as the in-process one."""
    intrinsics = camera.intrinsics
    obs = {"state": np.asarray(observation.qpos, np.float64), "episode_start": observation.step == 0,
           "rgb": observation.rgb, "depth": observation.depth,
           "intrinsics": np.array([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy], np.float64),
           "depth_scale": float(camera.depth_scale), "camera_to_base": np.asarray(camera.camera_to_base, np.float64)}
    if observation.step == 0:
        obs["episode_seed"] = int(seed)
    return obs


class RuntimeCommander:
    """A commander of the shared episode loop that asks the runtime for each step's action.

    ``policy``: anything with openpi's ``infer(obs) -> reply`` (a ``WebsocketClientPolicy``).
    ``rate_hz`` > 0 paces the steps (a step that starts late is counted in ``late_steps`` and the
    schedule restarts from it, so there are no catch-up bursts); 0 runs as fast as replies come.
    Records the round-trip time of every step (``latencies_s``: pack, send, server, receive, unpack),
    the hold replies and the bundle versions that answered.
    """

    def __init__(self, policy: Any, camera: HeadCameraInfo, seed: int, rate_hz: float,
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep):
        self.policy, self.camera, self.seed = policy, camera, seed
        self.period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.clock, self.sleep = clock, sleep
        self.keypoint_errors: list[float] = []  # the runtime does not send its keypoints back
        self.latencies_s: list[float] = []
        self.holds = 0
        self.late_steps = 0
        self.versions: list[str] = []
        self._due: float | None = None

    def _pace(self) -> None:
        if not self.period:
            return
        now = self.clock()
        if self._due is not None and now < self._due:
            self.sleep(self._due - now)
            now = self._due
        elif self._due is not None:
            self.late_steps += 1
        self._due = now + self.period

    def command(self, observation: StepObservation) -> np.ndarray:
        self._pace()
        obs = wire_observation(observation, self.camera, self.seed)
        start = self.clock()
        reply = self.policy.infer(obs)
        self.latencies_s.append(self.clock() - start)
        actions = np.asarray(reply.get("actions")) if isinstance(reply, dict) else None
        if actions is None or actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] != N_JOINTS \
                or not np.isfinite(actions).all():
            raise RobotClientError(f"step {observation.step}: the runtime's reply has no finite (n, {N_JOINTS}) "
                                   f"'actions' (got {None if actions is None else actions.shape})")
        self.holds += bool(reply.get("hold", False))
        version = str(reply.get("bundle_version", ""))
        if not self.versions or self.versions[-1] != version:
            self.versions.append(version)
        return actions[0].astype(np.float64)

    def after_step(self, world: Any) -> None:
        """Nothing to record after the physics (the runtime only sees observations)."""

    def summary(self) -> dict[str, Any]:
        """Round-trip latency p50/p99/max (ms) over the steps, holds, late steps, bundle versions."""
        latencies = 1e3 * np.asarray(self.latencies_s or [np.nan])
        return {"latency_ms_p50": float(np.percentile(latencies, 50)),
                "latency_ms_p99": float(np.percentile(latencies, 99)), "latency_ms_max": float(latencies.max()),
                "holds": self.holds, "late_steps": self.late_steps,
                "rate_hz": 1.0 / self.period if self.period else 0.0, "bundle_versions": self.versions}


def client_trial(params: Params, client: RobotClientParams, method: str) -> tuple[TrialSpec, EvalContext]:
    """The evaluation trial the episode repeats and its context (``evaluate`` params and seeds, ``client.steps``)."""
    catalog = load_catalog(params.evaluate.catalog)
    if client.bag_id not in catalog.bags:
        raise RobotClientError(f"{params.evaluate.catalog}: bag {client.bag_id!r} not in the catalog "
                               "(robot_client.bag_id)")
    split = "seen" if client.bag_id in catalog.bag_ids(params.evaluate.seen_set) else "unseen"
    ctx = dataclasses.replace(params_context(params, record_rollouts=False), steps=client.steps)
    return TrialSpec(method, split, client.bag_id, client.deformation, client.trial), ctx


def run_sim_episode(params: Params, client: RobotClientParams, policy: Any,
                    rate_hz: float) -> tuple[dict[str, Any], SimulatedEpisode]:
    """One simulated episode through the runtime behind ``policy`` (a connected ``WebsocketClientPolicy``),
    paced at ``rate_hz`` (``robot.control_rate`` on a robot; 0 = as fast as the runtime answers).

    Returns the result (the evaluation's :func:`trial_result` fields plus ``runtime``: the server
    metadata's bundle version and method, :meth:`RuntimeCommander.summary`) and the episode arrays.
    """
    metadata = policy.get_server_metadata()
    spec, ctx = client_trial(params, client, str(metadata["method"]))
    seed = episode_seed(ctx, spec)
    commanders: list[RuntimeCommander] = []

    def make_commander(world: Any, rng: np.random.Generator, camera: HeadCameraInfo) -> RuntimeCommander:
        commanders.append(RuntimeCommander(policy, camera, seed, rate_hz))
        return commanders[-1]

    start = time.perf_counter()
    episode = simulate_trial(spec, ctx, make_commander, render=True)
    result = trial_result(spec, episode, [], time.perf_counter() - start)
    result["runtime"] = {"bundle_version": metadata.get("bundle_version"), "method": metadata.get("method"),
                         "episode_seed": seed, **commanders[0].summary()}
    return result, episode


def deployed_context(ctx: EvalContext, safety: dict[str, Any]) -> EvalContext:
    """The in-process context that runs what the runtime runs: its DDIM steps and safety filter, no ensembling."""
    return dataclasses.replace(ctx, num_inference_steps=int(safety["num_inference_steps"]),
                               max_joint_step=float(safety["max_joint_step"]), temporal_ensemble=False,
                               plan_ahead_steps=int(safety.get("plan_ahead_steps", 0)))


def compare_in_process(params: Params, client: RobotClientParams, safety: dict[str, Any],
                       remote: SimulatedEpisode, method: str) -> dict[str, Any]:
    """Run the client's trial in process (``evaluate.policy_dir``, the demos perception settings, the runtime's
    ``safety``) and compare it with the runtime's episode ``remote``. Runs torch single-threaded, like the
    evaluation workers and the runtime at its default ``deploy.server.torch_threads: 1``.

    Returns the in-process result and ``actions_equal`` / ``qpos_equal`` (bitwise, over the common
    steps), their largest absolute differences (rad), ``same_steps``, ``same_success`` and ``same_stage``.
    """
    spec, ctx = client_trial(params, client, method)
    ctx = deployed_context(ctx, safety)
    init_worker()  # single-threaded torch, as the runtime's default torch_threads: bitwise equal actions
    start = time.perf_counter()
    local = simulate_trial(spec, ctx, commander_factory(spec, ctx, None), render=True)
    result = trial_result(spec, local, local.commander.keypoint_errors, time.perf_counter() - start)
    n = min(len(local.action), len(remote.action))

    def max_diff(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.abs(a[:n] - b[:n]).max()) if n else 0.0

    remote_success = remote.unstable is None and remote.knot.success
    return {"in_process": result, "actions_equal": bool(np.array_equal(local.action[:n], remote.action[:n])),
            "qpos_equal": bool(np.array_equal(local.qpos[:n], remote.qpos[:n])),
            "actions_max_abs_diff": max_diff(local.action, remote.action),
            "qpos_max_abs_diff": max_diff(local.qpos, remote.qpos),
            "same_steps": len(local.action) == len(remote.action),
            "same_success": result["success"] == bool(remote_success),
            "same_stage": result["stage_reached"] == remote.knot.stage_reached}
