"""Closed-loop evaluation in the simulated world: trials, policies as commanders, the results.

One trial (:func:`run_trial`) builds the world for a (bag, deformation) start state drawn
from ``attempt_seed(seed, "<bag>_<deformation>", trial)`` (the expert's attempt seeds, so
the same trial index gives every method the same start state), then runs
``evaluate.steps`` control steps at ``synth.demos.fps`` through the shared episode loop
(:func:`dexknot.sim.demonstration.simulate_episode`). A trained policy is driven by the
:class:`~dexknot.policy.controller.RecedingHorizonController` from the rendered head
camera through the demos stage's perception code: online keypoints (DexKnot), the DP3
cloud, the DP image (:mod:`dexknot.policy.demo_preprocess`). ``oracle`` is the scripted
expert (true state) and ``random`` a policy of uniform random joint targets, both through
the same loop. Success = the staged knot check reached S4 with stable physics; the trial
ends at success or instability.

:func:`run_trials` runs the trials in a spawn process pool (progress bar); results are
sorted by trial, so they do not depend on the worker count.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import multiprocessing
import os
import time
import zlib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from dexknot.config import EvaluateParams, KnotParams, RobotParams, SynthParams
from dexknot.policy.demo_preprocess import EpisodeInputs, identify_rng, load_identifier, policy_cloud, policy_image
from dexknot.policy.online_keypoints import Camera, KeypointPerceptionError, OnlineKeypoints
from dexknot.robot.joints import JOINT_LIMITS
from dexknot.sim.catalog import CatalogError, load_catalog
from dexknot.sim.demonstration import ExpertCommander, HeadCameraInfo, StepObservation, simulate_episode
from dexknot.sim.demos import attempt_seed
from dexknot.sim.knot_check import STAGES

log = logging.getLogger(__name__)

TRAINED_METHODS = ("dexknot", "dp3", "dp")
SPLITS = ("seen", "unseen")


class EvaluationError(RuntimeError):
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
    robot: RobotParams
    knot: KnotParams
    catalog: str
    steps: int
    seed: int
    perception: EpisodeInputs
    policy_dir: str
    num_inference_steps: int
    temporal_ensemble: bool
    rollout_size: tuple[int, int]
    rollout_stride: int
    record_rollouts: bool = True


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
    from dexknot.models.checkpoint import CheckpointError, load_policy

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

    Builds the policy's observation of each step the way the demos stage stored it:
    ``state`` (26,) float32 and one of ``keypoints`` (10, 3) float32 from the online
    provider, ``pointcloud`` (n, 3) float32, ``image`` (3, h, w) uint8.
    """

    def __init__(self, chunk_policy, obs_type: str | None, horizon: int, n_action_steps: int, n_obs_steps: int,
                 temporal_ensemble: bool, budget_s: float, perception: EpisodeInputs | None = None,
                 camera: HeadCameraInfo | None = None, trial_id: str = "", recorder: FrameRecorder | None = None):
        from dexknot.policy.controller import RecedingHorizonController

        self.obs_type, self.perception, self.camera, self.trial_id = obs_type, perception, camera, trial_id
        self.recorder = recorder
        self.online = None
        if obs_type == "keypoints":
            encoder, reference = load_identifier(perception.encoder_checkpoint, perception.reference)
            self.online = OnlineKeypoints(encoder, reference, Camera(camera.intrinsics, camera.depth_scale,
                                                                     camera.camera_to_base),
                                          perception.keypoint_settings())
        self.keypoint_errors: list[float] = []
        self._observation: dict[str, np.ndarray] = {}
        self.controller = RecedingHorizonController(chunk_policy, lambda step: self._observation, horizon=horizon,
                                                    n_action_steps=n_action_steps, n_obs_steps=n_obs_steps,
                                                    temporal_ensemble=temporal_ensemble, budget_s=budget_s)

    def _observe(self, observation: StepObservation) -> dict[str, np.ndarray]:
        obs = {"state": observation.qpos.astype(np.float32)}
        if self.obs_type is None:
            return obs
        if observation.rgb is None:
            raise EvaluationError(f"{self.trial_id}: the policy needs rendered observations")
        if self.obs_type == "keypoints":
            try:
                found = self.online.step(observation.rgb, observation.depth,
                                         identify_rng(self.perception.seed, self.trial_id, observation.step),
                                         observation.qpos)
            except KeypointPerceptionError as exc:
                raise EvaluationError(f"{self.trial_id}: {exc} (demos.identify_cloud)") from exc
            keypoints = found.positions
            self.keypoint_errors.append(float(np.linalg.norm(keypoints - observation.keypoints_gt, axis=1).mean()))
            obs["keypoints"] = keypoints.astype(np.float32)
        elif self.obs_type == "pointcloud":
            camera = self.camera
            cloud = policy_cloud(observation.depth, camera.intrinsics, camera.depth_scale, camera.camera_to_base,
                                 self.perception, self.trial_id, observation.step)
            obs["pointcloud"] = cloud.points.astype(np.float32)
        else:
            obs["image"] = np.ascontiguousarray(policy_image(observation.rgb, self.perception).transpose(2, 0, 1))
        return obs

    def command(self, observation: StepObservation) -> np.ndarray:
        if self.recorder is not None:
            self.recorder.add(observation)
        self._observation = self._observe(observation)
        return np.asarray(self.controller.step(), np.float64)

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


def _policy_seed(ctx: EvalContext, spec: TrialSpec) -> int:
    sequence = np.random.SeedSequence([ctx.seed, zlib.crc32(spec.cell.encode()), spec.trial,
                                       zlib.crc32(spec.method.encode())])
    return int(sequence.generate_state(1)[0])


def _commander_factory(spec: TrialSpec, ctx: EvalContext, recorder: FrameRecorder | None):
    budget_s = 1.0 / ctx.synth.demos.fps
    if spec.method == "oracle":
        return lambda world, rng, camera: RecordingExpert(world, ctx.synth.demos.expert, ctx.steps, rng,
                                                          recorder=recorder)
    if spec.method == "random":
        horizon = 16  # any chunk length: the actions are independent draws
        return lambda world, rng, camera: PolicyCommander(
            random_chunk_policy(horizon, np.random.default_rng(_policy_seed(ctx, spec))), None, horizon, horizon,
            1, False, budget_s, recorder=recorder)
    import torch

    from dexknot.policy.controller import policy_chunk_fn

    policy = _load_policy(str(Path(ctx.policy_dir) / spec.method))
    config = policy.config
    generator = torch.Generator().manual_seed(_policy_seed(ctx, spec))
    chunk_policy = policy_chunk_fn(policy, generator, ctx.num_inference_steps or None)
    return lambda world, rng, camera: PolicyCommander(
        chunk_policy, config.obs_type, config.horizon, config.n_action_steps, config.n_obs_steps,
        ctx.temporal_ensemble, budget_s, ctx.perception, camera, spec.trial_id, recorder)


def run_trial(spec: TrialSpec, ctx: EvalContext, record: bool | None = None) -> dict[str, Any]:
    """Run one trial; returns its result (``success``, ``stage_reached``, ``reached`` per stage,
    ``unstable``, ``steps``, ``keypoint_error_m`` (DexKnot), controller timing, ``frames``).

    ``record`` (default ``ctx.record_rollouts``) keeps rollout frames; oracle and random trials
    are rendered only then (their commands do not need the camera).
    """
    start = time.perf_counter()
    catalog = load_catalog(ctx.catalog)
    if spec.bag_id not in catalog.bags:
        raise EvaluationError(f"{ctx.catalog}: bag {spec.bag_id!r} not in the catalog")
    record = ctx.record_rollouts if record is None else record
    recorder = FrameRecorder(ctx.rollout_size, ctx.rollout_stride) if record else None
    render = spec.method in TRAINED_METHODS or record
    episode = simulate_episode(catalog.bags[spec.bag_id], spec.deformation, ctx.synth, ctx.robot, ctx.knot,
                               attempt_seed(ctx.seed, spec.cell, spec.trial), _commander_factory(spec, ctx, recorder),
                               ctx.steps, render=render, record_images=False, stop_on_success=True)
    knot = episode.knot
    commander = episode.commander
    errors = commander.keypoint_errors
    result = {**dataclasses.asdict(spec), "trial_id": spec.trial_id,
              "success": bool(episode.unstable is None and knot.success), "stage_reached": knot.stage_reached,
              "reached": {s: knot.reached[s] is not None for s in STAGES}, "unstable": episode.unstable,
              "steps": len(episode.action), "keypoint_error_m": float(np.mean(errors)) if errors else None,
              "seconds": time.perf_counter() - start}
    if isinstance(commander, PolicyCommander):
        result["controller"] = {k: v for k, v in commander.controller.report.summary().items()
                                if k != "over_budget_steps"}
    result["frames"] = recorder.frames if recorder is not None else []
    return result


def _init_worker() -> None:
    # One process per core: library thread pools would only oversubscribe the cores.
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    # Simulated time does not pass while the policy plans: the budget is reported, not warned per step.
    logging.getLogger("dexknot.policy.controller").setLevel(logging.ERROR)


def run_trials(specs: Sequence[TrialSpec], ctx: EvalContext, workers: int = 0,
               progress: bool = True) -> list[dict[str, Any]]:
    """Run every trial (spawn pool of ``workers`` processes, 0 = one per core); results in ``specs`` order."""
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(specs)))
    results: dict[int, dict[str, Any]] = {}
    # Trained methods render anyway, so all their rollouts are kept; oracle and random are rendered
    # for their first trial only (rendering is most of a trial's cost without a policy).
    first = {}
    for index, spec in enumerate(specs):
        first.setdefault(spec.method, index)
    record = [ctx.record_rollouts and (spec.method in TRAINED_METHODS or first[spec.method] == index)
              for index, spec in enumerate(specs)]
    with tqdm(total=len(specs), desc="evaluate", unit="trial", disable=not progress) as bar:
        if n_workers == 1:
            _init_worker()
            for index, spec in enumerate(specs):
                results[index] = run_trial(spec, ctx, record[index])
                bar.update()
        else:
            # spawn: a fresh interpreter per worker, so no GL or MuJoCo state is inherited by fork.
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=context, initializer=_init_worker) as pool:
                futures = {pool.submit(run_trial, spec, ctx, record[index]): index for index, spec in enumerate(specs)}
                for future in as_completed(futures):
                    results[futures[future]] = future.result()
                    bar.update()
    return [results[i] for i in range(len(specs))]


def eval_context(params: EvaluateParams, synth: SynthParams, robot: RobotParams, knot: KnotParams,
                 perception: EpisodeInputs, seed: int, record_rollouts: bool = True) -> EvalContext:
    """The worker context from the ``evaluate`` params (perception keypoint source set from them)."""
    try:
        load_catalog(params.catalog)
    except CatalogError as exc:
        raise EvaluationError(str(exc)) from exc
    return EvalContext(synth=synth, robot=robot, knot=knot, catalog=params.catalog, steps=params.steps, seed=seed,
                       perception=dataclasses.replace(perception, keypoint_source=params.keypoint_source),
                       policy_dir=params.policy_dir, num_inference_steps=params.num_inference_steps,
                       temporal_ensemble=params.temporal_ensemble,
                       rollout_size=(int(params.rollout_size[0]), int(params.rollout_size[1])),
                       rollout_stride=params.rollout_stride, record_rollouts=record_rollouts)
