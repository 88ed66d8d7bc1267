"""Closed-loop evaluation in the simulated world: trials, policies as commanders, the results.

One trial (:func:`run_trial`) builds the world for a (bag, deformation) start state drawn
from ``attempt_seed(seed, "<bag>_<deformation>", trial)`` (the expert's attempt seeds, so
the same trial index gives every method the same start state), then runs
``evaluate.steps`` control steps at ``robot.control_rate`` through the shared episode loop
(:func:`dexknot.sim.episode.simulate_episode`). A trained policy is driven by the
:class:`~dexknot.policy.controller.RecedingHorizonController` from the rendered head
camera through the demos stage's perception code: online keypoints (DexKnot), the DP3
cloud, the DP image, with the robot runtime's per-step code
(:mod:`dexknot.policy.closed_loop_inputs`: the same observation and, from the trial's
:func:`episode_seed`, the same random draws, so the robot client's run of a trial through
the runtime repeats it; ``deploy.safety.max_joint_step`` adds the runtime's safety filter).
:func:`simulate_trial` is that episode with any commander (the robot client passes the
runtime's). ``oracle`` is the scripted expert (true state) and ``random`` a policy of
uniform random joint targets, both through the same loop. Success = the knot holds the tug at the end of
the trial (S4) with stable physics; a trial runs all its steps unless the physics goes unstable.

:func:`run_trials` runs the trials on local processes or Ray (:mod:`dexknot.core.parallel`,
progress bar); results are sorted by trial, so they depend on neither the worker count nor the backend.
Each worker's thread pools are pinned (:func:`worker_environment`): workers x render threads <=
cores (a worker with one core renders in its own thread), one BLAS/torch thread.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dexknot.config import EvaluateParams, ExpertScriptParams, KnotParams, Params, RobotParams, SynthParams
from dexknot.config.policy import METHODS
from dexknot.core.errors import DexKnotError
from dexknot.core.joints import JOINT_LIMITS
from dexknot.core.keypoints import N_KEYPOINTS
from dexknot.core.parallel import n_workers, run_tasks
from dexknot.core.seeds import stage_seed
from dexknot.perception.geometry import keypoint_visibility
from dexknot.perception.online_keypoints import Camera, KeypointPerceptionError, OnlineKeypoints
from dexknot.policy.closed_loop_inputs import diffusion_generator, limit_actions, policy_field
from dexknot.policy.diffusion_policy import VALIDITY_FIELD
from dexknot.policy.demo_preprocess import EpisodeInputs, episode_inputs, load_identifier
from dexknot.sim.catalog import CatalogError, load_catalog
from dexknot.sim.episode import (CommanderFactory, ExpertCommander, HeadCameraInfo, SimulatedEpisode,
                                       StepObservation, simulate_episode)
from dexknot.sim.expert_demos import attempt_seed
from dexknot.sim.knot_check import STAGES

log = logging.getLogger(__name__)

TRAINED_METHODS = METHODS
SPLITS = ("seen", "unseen")


class EvaluationError(DexKnotError, RuntimeError):
    """The evaluation cannot run (missing policy, unknown bag, bad catalog)."""


@dataclass(frozen=True)
class TrialSpec:
    """One trial: a method on one start state of one (bag, deformation) cell."""

    method: str
    split: str
    bag_id: str
    deformation: str
    trial: int

    @property
    def cell(self) -> str:
        return f"{self.bag_id}_{self.deformation}"

    @property
    def trial_id(self) -> str:
        return f"{self.method}_{self.cell}_{self.trial:03d}"


@dataclass(frozen=True)
class EvalContext:
    """Everything a worker needs besides the trial (picklable)."""

    synth: SynthParams
    expert: ExpertScriptParams
    robot: RobotParams
    knot: KnotParams
    catalog: str
    steps: int
    seed: int
    perception: EpisodeInputs
    policy_dir: str
    temporal_ensemble: bool
    rollout_size: tuple[int, int]
    rollout_stride: int
    record_rollouts: bool = True
    max_joint_step: float = 0.0
    num_inference_steps: int = 0  # 0 = the policy's own (the robot client sets the runtime's)
    plan_ahead_steps: int = 0  # policy.control.plan_ahead_steps: chunks planned on a thread k steps early
    policy_paths: tuple[tuple[str, str], ...] = ()  # (method, folder) read instead of policy_dir/<method>

    def policy_path(self, method: str) -> str:
        """The folder the trained ``method`` is loaded from."""
        return dict(self.policy_paths).get(method, str(Path(self.policy_dir) / method))


def plan_trials(params: EvaluateParams) -> list[TrialSpec]:
    """Every trial of the protocol: methods x (seen, unseen) bags x deformations x trials.

    Raises:
        CatalogError: bad catalog or unknown set.
    """
    catalog = load_catalog(params.catalog)
    specs = []
    for split, set_name in (("seen", params.seen_set), ("unseen", params.unseen_set)):
        bag_ids = catalog.bag_ids(set_name)
        if params.bags_per_set:
            bag_ids = bag_ids[: params.bags_per_set]
        for method in params.methods:
            for bag_id in bag_ids:
                for label in params.deformations:
                    if label not in catalog.bags[bag_id].deformations:
                        continue
                    specs.extend(TrialSpec(method, split, bag_id, label, t) for t in range(params.trials))
    return specs


@functools.lru_cache(maxsize=4)
def _load_policy(path: str):
    from dexknot.core.errors import CheckpointError
    from dexknot.training.checkpoint import load_policy

    try:
        return load_policy(path)
    except CheckpointError as exc:
        raise EvaluationError(f"{path}: cannot load the trained policy ({exc}); run the train_policy stages "
                              "(see evaluate.policy_dir)") from exc


class FrameRecorder:
    """Downsized RGB frames of a rollout, every ``stride``-th step ((h, w, 3) uint8 each)."""

    def __init__(self, size: tuple[int, int], stride: int):
        self.size, self.stride = size, stride
        self.frames: list[np.ndarray] = []

    def add(self, observation: StepObservation) -> None:
        if observation.rgb is not None and observation.step % self.stride == 0:
            height, width = self.size
            self.frames.append(cv2.resize(observation.rgb, (width, height), interpolation=cv2.INTER_AREA))


class PolicyCommander:
    """A chunking policy driven by the receding-horizon controller from the head camera.

    Builds the policy's observation of each step the way the demos stage stored it, with the
    runtime's own code (:func:`dexknot.policy.closed_loop_inputs.policy_field`): ``state`` (26,)
    float32 and one of ``keypoints`` (10, 3) float32 from the online provider (with
    ``keypoints_valid`` (10,) float32 0/1), ``pointcloud``
    (n, 3) float32, ``image`` (3, h, w) uint8; the random cloud fills come from ``episode_seed``.
    ``max_joint_step`` > 0 applies the runtime's safety filter to each command (joint limits, at
    most that change from the measured state, rad), as a deployed bundle does.
    """

    def __init__(self, chunk_policy, obs_type: str | None, horizon: int, n_action_steps: int, n_obs_steps: int,
                 temporal_ensemble: bool, budget_s: float, perception: EpisodeInputs | None = None,
                 camera: HeadCameraInfo | None = None, trial_id: str = "", recorder: FrameRecorder | None = None,
                 episode_seed: int = 0, max_joint_step: float = 0.0, plan_ahead_steps: int = 0):
        from dexknot.policy.controller import RecedingHorizonController

        self.obs_type, self.perception, self.trial_id = obs_type, perception, trial_id
        self.recorder, self.episode_seed, self.max_joint_step = recorder, episode_seed, max_joint_step
        self.camera = None if camera is None else Camera(camera.intrinsics, camera.depth_scale, camera.camera_to_base)
        self.online = None
        # ground_truth hands the policy the simulator's keypoints: it separates perception errors
        # from policy errors and is never a reported result.
        self.true_keypoints = obs_type == "keypoints" and perception.keypoint_source == "ground_truth"
        if obs_type == "keypoints" and not self.true_keypoints:
            self.online = OnlineKeypoints(load_identifier(perception.encoder_checkpoint, perception.reference),
                                          self.camera, perception.keypoint_settings())
        self.keypoint_errors: list[float] = []
        self.seen_keypoint_errors: list[float] = []  # (m) of each true keypoint the camera saw, all steps
        self.keypoints_seen: list[int] = []  # how many true keypoints the camera saw, per step
        self._observation: dict[str, np.ndarray] = {}
        self.controller = RecedingHorizonController(chunk_policy, lambda step: self._observation, horizon=horizon,
                                                    n_action_steps=n_action_steps, n_obs_steps=n_obs_steps,
                                                    temporal_ensemble=temporal_ensemble, budget_s=budget_s,
                                                    plan_ahead_steps=plan_ahead_steps)

    def _observe(self, observation: StepObservation) -> dict[str, np.ndarray]:
        if self.obs_type is not None and observation.rgb is None:
            raise EvaluationError(f"{self.trial_id}: the policy needs rendered observations")
        perception = self.perception
        if self.true_keypoints:
            # All valid, as the demos stage stores ground-truth keypoints.
            obs = {"state": np.asarray(observation.qpos).astype(np.float32),
                   "keypoints": np.asarray(observation.keypoints_gt).astype(np.float32),
                   VALIDITY_FIELD: np.ones(len(observation.keypoints_gt), np.float32)}
        else:
            try:
                obs = policy_field(self.obs_type, observation.qpos, observation.rgb, observation.depth, self.camera,
                                   self.online, perception.policy_cloud if perception else None,
                                   perception.image_size if perception else None, self.episode_seed,
                                   observation.step)
            except KeypointPerceptionError as exc:
                raise EvaluationError(f"{self.trial_id}: {exc} (demos.identify_cloud)") from exc
        if "keypoints" in obs:
            errors = np.linalg.norm(obs["keypoints"] - observation.keypoints_gt, axis=1)
            self.keypoint_errors.append(float(errors.mean()))
            if self.camera is not None and perception is not None:
                # What the camera sees of the true keypoints: the error there is what perception can be held to.
                seen = keypoint_visibility(observation.keypoints_gt, observation.depth, self.camera.intrinsics,
                                           self.camera.depth_scale, self.camera.camera_to_base,
                                           perception.keypoints.depth_window_radius, perception.visibility_tolerance_m)
                self.keypoints_seen.append(int(seen.sum()))
                if seen.any():
                    self.seen_keypoint_errors.extend(errors[seen].tolist())
        return obs

    def command(self, observation: StepObservation) -> np.ndarray:
        if self.recorder is not None:
            self.recorder.add(observation)
        self._observation = self._observe(observation)
        action = self.controller.step()
        if self.max_joint_step > 0:
            action = limit_actions(np.asarray(action)[None], observation.qpos, JOINT_LIMITS, self.max_joint_step)[0]
        return np.asarray(action, np.float64)

    def after_step(self, world) -> None:
        """Nothing to record after the physics (the policy only sees observations)."""


class RecordingExpert(ExpertCommander):
    """The oracle: the scripted expert, with rollout frames recorded like a policy's."""

    def __init__(self, *args, recorder: FrameRecorder | None = None):
        super().__init__(*args)
        self.recorder = recorder
        self.keypoint_errors: list[float] = []

    def command(self, observation: StepObservation) -> np.ndarray:
        if self.recorder is not None:
            self.recorder.add(observation)
        return super().command(observation)


def random_chunk_policy(horizon: int, rng: np.random.Generator):
    """A chunk policy of joint targets drawn uniformly within the joint limits ((H, 26) rad)."""

    def predict(history: dict[str, np.ndarray]) -> np.ndarray:
        return rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], size=(horizon, len(JOINT_LIMITS)))

    return predict


def episode_seed(ctx: EvalContext, spec: TrialSpec) -> int:
    """The trial's policy seed (DDIM noise, cloud fills; random actions): per root seed, cell, trial, method."""
    sequence = np.random.SeedSequence([ctx.seed, zlib.crc32(spec.cell.encode()), spec.trial,
                                       zlib.crc32(spec.method.encode())])
    return int(sequence.generate_state(1)[0])


def commander_factory(spec: TrialSpec, ctx: EvalContext, recorder: FrameRecorder | None) -> CommanderFactory:
    """The in-process commander of ``spec.method``: the oracle, random targets or a trained policy."""
    budget_s = 1.0 / ctx.robot.control_rate
    if spec.method == "oracle":
        return lambda world, rng, camera: RecordingExpert(world, ctx.expert, ctx.steps, rng,
                                                          recorder=recorder)
    if spec.method == "random":
        horizon = 16  # any chunk length: the actions are independent draws
        return lambda world, rng, camera: PolicyCommander(
            random_chunk_policy(horizon, np.random.default_rng(episode_seed(ctx, spec))), None, horizon, horizon,
            1, False, budget_s, recorder=recorder)
    from dexknot.policy.controller import policy_chunk_fn

    policy = _load_policy(ctx.policy_path(spec.method))
    config = policy.config
    seed = episode_seed(ctx, spec)
    chunk_policy = policy_chunk_fn(policy, diffusion_generator(seed), ctx.num_inference_steps or None)
    return lambda world, rng, camera: PolicyCommander(
        chunk_policy, config.obs_type, config.horizon, config.n_action_steps, config.n_obs_steps,
        ctx.temporal_ensemble, budget_s, ctx.perception, camera, spec.trial_id, recorder, seed, ctx.max_joint_step,
        ctx.plan_ahead_steps)


def simulate_trial(spec: TrialSpec, ctx: EvalContext, make_commander: CommanderFactory,
                   render: bool) -> SimulatedEpisode:
    """The trial's episode through the shared loop, from its start state (``attempt_seed(ctx.seed, cell, trial)``),
    commanded by ``make_commander``: an in-process policy here, the runtime in :mod:`dexknot.runtime.robot_client`."""
    catalog = load_catalog(ctx.catalog)
    if spec.bag_id not in catalog.bags:
        raise EvaluationError(f"{ctx.catalog}: bag {spec.bag_id!r} not in the catalog")
    return simulate_episode(catalog.bags[spec.bag_id], spec.deformation, ctx.synth, ctx.robot, ctx.knot,
                            attempt_seed(ctx.seed, spec.cell, spec.trial), make_commander, ctx.steps, render=render,
                            record_images=False)


def trial_result(spec: TrialSpec, episode: SimulatedEpisode, keypoint_errors: Sequence[float],
                 seconds: float) -> dict[str, Any]:
    """A trial's result: ``success`` (the knot held the tug, stable physics), ``stage_reached``, ``reached`` per
    stage, ``unstable``, ``steps``, ``tug`` (the last tug's measurements), ``start_rejections``, ``grasps`` (the
    hands' welds, releases and misses in order: :class:`dexknot.sim.grasp.GraspEvent` as dicts),
    ``keypoint_error_m`` (mean, or None), ``seconds``, ``phase_seconds`` and ``phase_cpu_seconds`` (where the wall
    and CPU time went: :data:`dexknot.sim.episode.PHASES`)."""
    knot = episode.knot
    error = float(np.mean(keypoint_errors)) if keypoint_errors else None
    return {**dataclasses.asdict(spec), "trial_id": spec.trial_id,
            "success": bool(episode.unstable is None and knot.success), "stage_reached": knot.stage_reached,
            "reached": {s: knot.reached[s] is not None for s in STAGES}, "unstable": episode.unstable,
            "steps": len(episode.action), "tug": knot.tug, "start_rejections": episode.start_rejections,
            "grasps": [dataclasses.asdict(event) for event in episode.grasp_events],
            "keypoint_error_m": error, "seconds": seconds, "phase_seconds": episode.phase_seconds,
            "phase_cpu_seconds": episode.phase_cpu_seconds}


def run_trial(spec: TrialSpec, ctx: EvalContext, record: bool | None = None) -> dict[str, Any]:
    """Run one trial; returns its :func:`trial_result` with the controller timing and ``frames``.

    ``record`` (default ``ctx.record_rollouts``) keeps rollout frames; oracle and random trials
    are rendered only then (their commands do not need the camera).
    """
    start = time.perf_counter()
    record = ctx.record_rollouts if record is None else record
    recorder = FrameRecorder(ctx.rollout_size, ctx.rollout_stride) if record else None
    episode = simulate_trial(spec, ctx, commander_factory(spec, ctx, recorder),
                             render=spec.method in TRAINED_METHODS or record)
    commander = episode.commander
    result = trial_result(spec, episode, commander.keypoint_errors, time.perf_counter() - start)
    if isinstance(commander, PolicyCommander):
        if commander.keypoints_seen:
            seen = commander.seen_keypoint_errors
            result["keypoint_error_seen_m"] = float(np.mean(seen)) if seen else None
            result["keypoint_seen_share"] = float(np.mean(commander.keypoints_seen)) / N_KEYPOINTS
        result["controller"] = {k: v for k, v in commander.controller.report.summary().items()
                                if k != "over_budget_steps"}
    result["frames"] = recorder.frames if recorder is not None else []
    return result


# Thread pools that a worker's libraries start by themselves (llvmpipe renders with one thread per
# core by default): read from the environment when each library starts, so set before the spawn.
RENDER_THREADS = "LP_NUM_THREADS"
LIBRARY_THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def worker_environment(n_workers: int, cores: int) -> dict[str, str]:
    """The thread counts of each of ``n_workers`` evaluation workers on ``cores`` cores: llvmpipe's
    render threads ``cores // n_workers``, so that workers x threads <= cores, and one thread for
    OpenMP and BLAS (torch and OpenCV are set to one thread by :func:`init_worker`).

    A worker with one core or less renders in its own thread (``LP_NUM_THREADS=0``): one render thread
    would only take each frame over from the worker and hand it back, which cost 0.8-2.5 ms of wall per
    640x480 frame and no less CPU (docs/decisions.md); the frames are the same bit for bit at any count."""
    render_threads = cores // max(1, n_workers)
    return {RENDER_THREADS: str(render_threads if render_threads > 1 else 0),
            **{name: "1" for name in LIBRARY_THREADS}}


def init_worker(environment: dict[str, str] | None = None) -> None:
    """One thread per library, as every evaluation worker runs (and the runtime, ``deploy.server.torch_threads``).

    One process per core: library thread pools would only oversubscribe the cores; and torch's
    CPU kernels reduce in a thread-count-dependent order, so only equal thread counts give
    bitwise equal actions in process and in the runtime. ``environment``
    (:func:`worker_environment`) is set before the worker's first GL context is created, which
    is when llvmpipe reads ``LP_NUM_THREADS``; the pool's workers also inherit it from the spawn.
    """
    import torch

    if environment:
        os.environ.update(environment)
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    # Simulated time does not pass while the policy plans: the budget is reported, not warned per step.
    logging.getLogger("dexknot.policy.controller").setLevel(logging.ERROR)


def run_trials(specs: Sequence[TrialSpec], ctx: EvalContext, workers: int = 0, progress: bool = True,
               ray_address: str = "") -> list[dict[str, Any]]:
    """Run every trial on ``workers`` processes (0 = one per core) or Ray (``ray_address``,
    :mod:`dexknot.core.parallel`); results in ``specs`` order, the same on every backend."""
    # Trained methods render anyway, so all their rollouts are kept; oracle and random are rendered
    # for their first trial only (rendering is most of a trial's cost without a policy).
    first = {}
    for index, spec in enumerate(specs):
        first.setdefault(spec.method, index)
    jobs = [(spec, ctx, ctx.record_rollouts and (spec.method in TRAINED_METHODS or first[spec.method] == index))
            for index, spec in enumerate(specs)]
    environment = worker_environment(n_workers(workers, len(specs)), os.cpu_count() or 1)
    return run_tasks(run_trial, jobs, workers=workers, ray_address=ray_address, initializer=init_worker,
                     environment=environment, desc="evaluate", unit="trial", progress=progress)


def eval_context(params: EvaluateParams, synth: SynthParams, expert: ExpertScriptParams, robot: RobotParams,
                 knot: KnotParams, perception: EpisodeInputs, seed: int, record_rollouts: bool = True, *,
                 max_joint_step: float, plan_ahead_steps: int = 0) -> EvalContext:
    """The worker context from the ``evaluate`` params (perception keypoint source set from them), the
    runtime's safety filter ``max_joint_step`` (``deploy.safety.max_joint_step``; 0 = off) and the
    controller's ``plan_ahead_steps`` (``policy.control.plan_ahead_steps``)."""
    try:
        load_catalog(params.catalog)
    except CatalogError as exc:
        raise EvaluationError(str(exc)) from exc
    return EvalContext(synth=synth, expert=expert, robot=robot, knot=knot, catalog=params.catalog, steps=params.steps, seed=seed,
                       perception=dataclasses.replace(perception, keypoint_source=params.keypoint_source),
                       policy_dir=params.policy_dir, temporal_ensemble=params.temporal_ensemble,
                       rollout_size=(int(params.rollout_size[0]), int(params.rollout_size[1])),
                       rollout_stride=params.rollout_stride, record_rollouts=record_rollouts,
                       max_joint_step=max_joint_step, plan_ahead_steps=plan_ahead_steps)


def params_context(params: Params, record_rollouts: bool = True) -> EvalContext:
    """The ``evaluate`` stage's context from the root params (the stage's seeds; raises EvaluationError)."""
    perception = episode_inputs(params.demos, params.track.tracker, params.track.keypoints,
                                stage_seed(params.seed, "evaluate.perception"), params.robot,
                                similarity_threshold=params.encoder.similarity_threshold)
    return eval_context(params.evaluate, params.synth, params.expert.script, params.robot, params.knot, perception,
                        stage_seed(params.seed, "evaluate"), record_rollouts,
                        max_joint_step=params.deploy.safety.max_joint_step,
                        plan_ahead_steps=params.policy.control.plan_ahead_steps)
