"""One robot episode in the runtime: perception, receding-horizon planning and the safety filter.

A :class:`PolicySession` belongs to one websocket connection. Per observation it
1. checks the joint state against the limits (``safety.state_limit_tolerance``),
2. perceives the policy's observation field exactly as the in-process evaluation does
   (:func:`dexknot.policy.closed_loop_inputs.policy_field`, random draws from the episode seed):
   keypoints identified at episode start and tracked after
   (:class:`dexknot.perception.online_keypoints.OnlineKeypoints`), or the DP3 cloud, or the resized head image,
3. steps the :class:`dexknot.policy.controller.RecedingHorizonController` (a new chunk every
   ``n_action_steps`` steps, DDIM with ``safety.num_inference_steps``),
4. filters the remaining chunk: joint limits, then at most ``safety.max_joint_step`` change
   per step, starting from the measured state.
A gap between observations longer than ``safety.watchdog_s`` answers with a hold (the state
itself, so the robot stays put) and re-plans from the next observation; so does a chunk with a
non-finite value after the filter (a last check: ``np.clip`` keeps NaN).
"""

from __future__ import annotations

import logging
import queue
import time
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from copy import deepcopy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dexknot.core.camera import Intrinsics
from dexknot.core.joints import JOINT_LIMITS
from dexknot.deploy.bundle import LoadedBundle
from dexknot.deploy.settings import cloud_settings, keypoint_settings
from dexknot.perception.online_keypoints import Camera, KeypointPerceptionError, OnlineKeypoints
from dexknot.policy.closed_loop_inputs import diffusion_generator, limit_actions, policy_field
from dexknot.policy.controller import RecedingHorizonController, policy_chunk_fn
from dexknot.runtime.protocol import MAX_EPISODE_SEED, Observation, ProtocolError

log = logging.getLogger(__name__)

__all__ = ["ActiveBundle", "PolicyPool", "PolicySession", "limit_actions"]


class PolicyPool:
    """Independent copies of a bundle's policy, one per inference thread (the DDIM scheduler holds state)."""

    def __init__(self, policy: torch.nn.Module, copies: int) -> None:
        self._free: queue.Queue = queue.Queue()
        for i in range(copies):
            self._free.put(policy if i == 0 else deepcopy(policy))

    @contextmanager
    def borrow(self) -> Iterator[torch.nn.Module]:
        policy = self._free.get()
        try:
            yield policy
        finally:
            self._free.put(policy)


@dataclass
class ActiveBundle:
    """A loaded bundle with its policy pool: what sessions run."""

    bundle: LoadedBundle
    pool: PolicyPool

    @property
    def version(self) -> str:
        return self.bundle.version


class PolicySession:
    """Closed-loop state of one connection (see the module docstring).

    ``active`` is called at each episode start to pick up the bundle active then, so a newly
    deployed bundle takes over between episodes, never inside one.
    """

    def __init__(self, active: Any, seed: int, clock: Any = time.monotonic) -> None:
        self._active_source = active
        self.seed = seed
        self.clock = clock
        self.active: ActiveBundle | None = None
        self.controller: RecedingHorizonController | None = None
        self.keypoints: OnlineKeypoints | None = None
        self.last_seen: float | None = None
        self.hold = False
        self.episode = 0
        self.episode_seed = 0
        self._latest: dict[str, dict[str, np.ndarray]] = {}  # the policy field of this step, for the controller

    def needs_episode_start(self, obs: Observation) -> bool:
        """True when ``obs`` starts an episode (keypoint identification: the costly step)."""
        return obs.episode_start or self.controller is None

    def close(self) -> None:
        """Drop the episode's state (controller, tracker, bundle reference) when the connection ends."""
        if self.controller is not None:
            self.controller.close()  # waits for a plan still in flight (plan_ahead_steps > 0)
        self.controller = None
        self.keypoints = None
        self.active = None
        self._latest.clear()

    def _start_episode(self, obs: Observation) -> None:
        self.active = self._active_source()
        self.episode += 1
        bundle = self.active.bundle
        config = bundle.policy.config
        safety = bundle.runtime["safety"]
        # The client's seed makes the episode repeat an in-process one; else one per session and episode.
        self.episode_seed = (obs.episode_seed if obs.episode_seed is not None
                             else zlib.crc32(f"{self.seed}/{self.episode}".encode()) % MAX_EPISODE_SEED)
        generator = diffusion_generator(self.episode_seed)
        # The controller's callables close over locals, never over ``self``: a session <-> controller
        # cycle outlives the connection until a full garbage collection, which torch-heavy sessions
        # (few Python objects, megabytes each) rarely trigger -- 8 MB per closed session.
        pool, steps, latest = self.active.pool, int(safety["num_inference_steps"]), self._latest

        def predict(history: dict[str, np.ndarray]) -> np.ndarray:
            with pool.borrow() as policy, torch.inference_mode():
                return policy_chunk_fn(policy, generator, steps)(history)

        if self.controller is not None:
            self.controller.close()
        # Bundles written before planning ahead existed plan at the boundary (0), as they were evaluated.
        self.controller = RecedingHorizonController(predict, lambda _t: latest["field"], config.horizon,
                                                    config.n_action_steps, config.n_obs_steps,
                                                    plan_ahead_steps=int(safety.get("plan_ahead_steps", 0)))
        self.keypoints = None
        if config.obs_type == "keypoints":
            settings = keypoint_settings(bundle.runtime)
            self.keypoints = OnlineKeypoints(bundle.encoder, self._camera(obs), settings)

    @staticmethod
    def _camera(obs: Observation) -> Camera:
        fx, fy, cx, cy = obs.intrinsics
        height, width = obs.depth.shape
        return Camera(Intrinsics(fx, fy, cx, cy, width, height), obs.depth_scale, obs.camera_to_base)

    def _perceive(self, obs: Observation) -> dict[str, np.ndarray]:
        runtime = self.active.bundle.runtime
        obs_type = self.active.bundle.policy.config.obs_type
        camera = self._camera(obs)
        try:
            return policy_field(obs_type, obs.state, obs.rgb, obs.depth, camera, self.keypoints,
                                cloud_settings(runtime) if obs_type == "pointcloud" else None,
                                tuple(runtime["image_size"]), self.episode_seed, self.controller.t)
        except KeypointPerceptionError as exc:
            raise ProtocolError(f"episode start: {exc}") from exc

    def state_violation(self, state: np.ndarray) -> str | None:
        tolerance = float(self.active_runtime()["safety"]["state_limit_tolerance"])
        bad = np.flatnonzero((state < JOINT_LIMITS[:, 0] - tolerance) | (state > JOINT_LIMITS[:, 1] + tolerance))
        if bad.size:
            return f"joint state out of range at indices {bad.tolist()} (limits +- {tolerance} rad)"
        return None

    def active_runtime(self) -> dict[str, Any]:
        return (self.active or self._active_source()).bundle.runtime

    def watchdog_expired(self, now: float | None = None) -> bool:
        """True when the session has an episode and no observation arrived for ``safety.watchdog_s``."""
        if self.last_seen is None or self.active is None:
            return False
        now = self.clock() if now is None else now
        return now - self.last_seen > float(self.active.bundle.runtime["safety"]["watchdog_s"])

    def step(self, obs: Observation, received: float | None = None) -> dict[str, Any]:
        """The reply to one observation (see :mod:`dexknot.runtime.protocol`); raises ``ProtocolError``.

        ``received``: when the frame arrived (``clock`` time); the watchdog measures the robot's
        silence up to then, not the time the frame waited for an inference thread.
        """
        start = time.perf_counter()
        violation = self.state_violation(obs.state)
        if violation:
            raise ProtocolError(violation)
        if self.needs_episode_start(obs):
            self._start_episode(obs)
            self.hold = False
        elif self.watchdog_expired(received):
            # Too long without observations: the plan is stale. Hold here, re-plan from the next one.
            self.hold = True
        runtime = self.active.bundle.runtime
        safety = runtime["safety"]
        limits = np.asarray(runtime["joint_limits"], np.float64)
        if self.hold:
            self.controller.reset()
            self.hold = False
            actions = limit_actions(obs.state[None], obs.state, limits, float(safety["max_joint_step"]))
            return self._reply(actions, True, start, 0.0, 0.0)
        t0 = time.perf_counter()
        self._latest["field"] = self._perceive(obs)
        t1 = time.perf_counter()
        self.controller.step()
        planned = self.controller.planned_actions()
        t2 = time.perf_counter()
        actions = limit_actions(planned, obs.state, limits, float(safety["max_joint_step"]))
        if not np.isfinite(actions).all():
            # np.clip keeps NaN: a policy that produced NaN must never move the robot. Hold and re-plan.
            log.error("episode %d step %d: the policy produced non-finite actions; holding", self.episode,
                      self.controller.t)
            self.controller.reset()
            actions = limit_actions(obs.state[None], obs.state, limits, float(safety["max_joint_step"]))
            return self._reply(actions, True, start, t1 - t0, t2 - t1)
        return self._reply(actions, False, start, t1 - t0, t2 - t1)

    def _reply(self, actions: np.ndarray, hold: bool, start: float, perception_s: float,
               policy_s: float) -> dict[str, Any]:
        # The watchdog counts from the reply: the client cannot send the next observation before it.
        self.last_seen = self.clock()
        return {"actions": actions, "bundle_version": self.active.version, "hold": hold,
                "step": int(self.controller.t), "episode": self.episode,
                "timing": {"perception_ms": 1e3 * perception_s, "policy_ms": 1e3 * policy_s,
                           "server_ms": 1e3 * (time.perf_counter() - start)}}
