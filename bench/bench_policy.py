"""Policy cost per control step on CPU, for DexKnot (keypoints), DP3 (point cloud) and DP (image).

Per method, at paper sizes (D = 256, H = 16, 640x480 RGB-D head camera):
- observation processing: DexKnot = one step of the runtime keypoint provider
  (``OnlineKeypoints``: LK tracking of the 10 keypoints + 3-D lifting); DP3 = workspace crop + FPS to 1024 points
  (``demos.policy_cloud``); DP = resize of the RGB to 96x128; and, for the "w/o TAP"
  ablation, re-identification every step (4096-point cloud + PointNet++ encoder at its
  default size, untrained: the cost does not depend on the weights);
- policy inference (DDIM 10 and 16 steps, one chunk per re-plan) and the control step it
  gives: ``replan_step_ms`` = observation + inference (the step that re-plans, the one that
  must fit the budget) and ``amortised_step_ms`` = observation + inference / n_action_steps;
- training throughput (samples/s, batch 16; not for the U-Net variant of DP3);
- training (issue 18, block ``training``): Lightning steps/s and samples/s of the stage's own
  ``PolicyModule`` (fused AdamW, warm-up + cosine, EMA, params' knobs) per trained method at
  ``policy.train.batch_size``, 1 and 2 intra-op threads, on in-memory windows (the demo store's
  loader is not the bottleneck); and each ``train_policy@<method>`` stage's fit time from its
  metrics file (``reports/metrics/train_policy_<method>.json``: the last default-scale run) with
  the stage run's wall time when its MLflow store is on this machine;
- fast against reference inference (issue 20): one DDIM-10 re-plan through ``predict_action_chunk``
  (the fast sampler, ``dexknot.policy.fast_inference``) and with ``reference=True`` (the head's
  ``forward`` and diffusers' ``step`` at every step), at 1 and 2 intra-op threads, and their ratio.
Goals for DexKnot: a full re-planning step <= 25 ms on 2 CPU cores (the 10 Hz loop allows 100 ms);
a DDIM-10 re-plan <= 35 ms on one core.
Writes reports/bench/policy.json.

Runs with torch and OpenCV on ``BENCH_THREADS`` threads (default 2). On a machine whose 2 cores
are shared with other work, 2 threads make each parallel region wait for a descheduled
thread (measured: DDIM 10 of the DexKnot DiT took 1.9-6.4 s with 2 threads against
0.28-0.44 s with 1 thread under the same load), so the shared development machine is
measured with ``BENCH_THREADS=1``; the numbers are upper bounds on a dedicated machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytorch_lightning as pl  # noqa: E402
import torch  # noqa: E402
from common import cpu_model, write_result  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from dexknot.config.encoder import EncoderParams  # noqa: E402
from dexknot.config.perception import KeypointParams, TrackerParams  # noqa: E402
from dexknot.config.policy import METHODS as POLICY_METHODS  # noqa: E402
from dexknot.config.policy import DemosParams, PolicyParams  # noqa: E402
from dexknot.core.camera import Intrinsics  # noqa: E402
from dexknot.core.joints import JOINT_LIMITS  # noqa: E402
from dexknot.correspondence.bundle import EncoderBundle, TrainingCloud  # noqa: E402
from dexknot.correspondence.identification import ReferenceObservation  # noqa: E402
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder  # noqa: E402
from dexknot.perception.geometry import build_cloud  # noqa: E402
from dexknot.perception.identification_cloud import identification_cloud  # noqa: E402
from dexknot.perception.online_keypoints import Camera, KeypointSettings, OnlineKeypoints  # noqa: E402
from dexknot.policy.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig  # noqa: E402
from dexknot.training.policy_module import ChunkDataset, PolicyModule  # noqa: E402
from dexknot.training.train_policy import train_config  # noqa: E402

THREADS = int(os.environ.get("BENCH_THREADS", "2"))  # intra-op threads (torch and OpenCV)
DEPTH_SWEEP = (2, 4)  # DiT depths also timed for DexKnot (inference only), to show what fits the goal
WIDTH, HEIGHT = 640, 480
IMAGE_SHAPE = (3, 96, 128)
TRAIN_BATCH = 16
TRAIN_STEPS = 2
REPEATS = 5
DDIM_STEPS = (10, 16)
GOAL_MS = 25.0
FAST_GOAL_MS = 35.0  # issue 20: DDIM-10 re-plan of the DexKnot DiT on one core
FAST_THREADS = (1, 2)
FAST_STEPS = 10
TRAINING_THREADS = (1, 2)
TRAINING_STEPS = 4  # timed optimiser steps per method and thread count (after 1 warm-up step)
REPO = Path(__file__).resolve().parents[1]
METHODS = {"dexknot": {"obs_type": "keypoints"},
           "dp3": {"obs_type": "pointcloud", "n_points": 1024},
           "dp3_unet": {"obs_type": "pointcloud", "n_points": 1024, "head": "unet"},
           "dp": {"obs_type": "image", "image_shape": IMAGE_SHAPE}}
# Head camera 0.75 m above the table looking down (as the simulated world's demonstration camera).
CAMERA_TO_BASE = np.array([[0.0, -1.0, 0.0, 0.6], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.5], [0, 0, 0, 1]])
log = logging.getLogger("bench_policy")
INTRINSICS = Intrinsics(fx=615.0, fy=615.0, cx=WIDTH / 2, cy=HEIGHT / 2, width=WIDTH, height=HEIGHT)


def scene(n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """A textured bag-sized blob (about 60k pixels) sliding 2 px per frame over a plain table: RGB, depth mm."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (HEIGHT, WIDTH + 2 * n_frames, 3)).astype(np.float32), (0, 0), 2)
    texture = np.clip(texture * 3 - 250, 0, 255).astype(np.uint8)
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    rgb = np.empty((n_frames, HEIGHT, WIDTH, 3), np.uint8)
    depth = np.full((n_frames, HEIGHT, WIDTH), 750, np.uint16)
    for t in range(n_frames):
        blob = ((u - 300 - 2 * t) / 160.0) ** 2 + ((v - 240) / 120.0) ** 2 <= 1.0
        rgb[t] = np.where(blob[..., None], texture[:, 2 * n_frames - 2 * t: 2 * n_frames - 2 * t + WIDTH], 90)
        depth[t][blob] = 650
    return rgb, depth


def median_ms(fn, repeats: int = REPEATS) -> dict[str, float]:
    """Wall time (median, min) and process CPU time (median, all threads) of ``fn`` in ms.

    On a shared machine the wall time includes waiting for a core; the CPU time does not.
    """
    fn()  # warm-up: first-call allocations and kernel selection
    times, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return {"median_ms": round(1e3 * float(np.median(times)), 2), "min_ms": round(1e3 * min(times), 2),
            "cpu_median_ms": round(1e3 * float(np.median(cpu)), 2)}


def observation_costs() -> dict[str, dict[str, float]]:
    """Median ms of each method's per-step observation processing on 640x480 RGB-D."""
    demos = DemosParams()
    rgb, depth = scene(2 * REPEATS + 4)
    torch.manual_seed(0)
    encoder = PointNet2Encoder(PointNet2Config()).eval()
    # The encoder as trained: identification clouds of demos.identify_cloud reduced to encoder.model.n_points.
    record = TrainingCloud(demos.identify_cloud, EncoderParams().model.n_points)
    first_cloud = identification_cloud(record, depth[0], None, INTRINSICS, 0.001, CAMERA_TO_BASE,
                                       np.random.default_rng(0)).points
    reference = ReferenceObservation.from_encoder(encoder, first_cloud, np.arange(10) * (record.n_points // 10))
    bundle = EncoderBundle(encoder, reference, record, {})

    def provider(source: str) -> tuple[OnlineKeypoints, Iterator[int]]:
        settings = KeypointSettings(source, demos.identify_cloud, TrackerParams(), KeypointParams(),
                                    EncoderParams().similarity_threshold)
        online = OnlineKeypoints(bundle, Camera(INTRINSICS, 0.001, CAMERA_TO_BASE), settings)
        online.step(rgb[0], depth[0], np.random.default_rng(0))  # the first step identifies (once per episode)
        return online, iter(range(1, len(rgb)))

    tracked, tracked_frames = provider("track")
    reidentified, reidentified_frames = provider("reidentify")

    def online_step(online: OnlineKeypoints, frames: Iterator[int]) -> None:
        t = next(frames)
        online.step(rgb[t], depth[t], np.random.default_rng(t))

    height, width = IMAGE_SHAPE[1:]
    return {"dexknot": median_ms(lambda: online_step(tracked, tracked_frames)),
            "dp3": median_ms(lambda: build_cloud(depth[1], None, INTRINSICS, 0.001, CAMERA_TO_BASE,
                                                 demos.policy_cloud, np.random.default_rng(0))),
            "dp": median_ms(lambda: torch.from_numpy(cv2.resize(rgb[1], (width, height),
                                                                interpolation=cv2.INTER_AREA)).permute(2, 0, 1)),
            "dexknot_reidentify": median_ms(lambda: online_step(reidentified, reidentified_frames), repeats=2)}


def make_obs(config: DiffusionPolicyConfig, batch: int) -> dict[str, torch.Tensor]:
    obs = {"state": torch.randn(batch, config.n_obs_steps, config.state_dim)}
    if config.obs_type == "image":
        obs["image"] = torch.randint(0, 256, (batch, config.n_obs_steps, *config.image_shape), dtype=torch.uint8)
    else:
        obs[config.obs_type] = torch.randn(batch, config.n_obs_steps, *config.obs_shape)
    return obs


def bench_method(config: DiffusionPolicyConfig, observation_ms: float, train: bool = True,
                 compare: bool = True) -> dict:
    torch.manual_seed(0)
    policy = DiffusionPolicy(config, JOINT_LIMITS)
    result: dict = {"parameters_M": round(sum(p.numel() for p in policy.parameters()) / 1e6, 2),
                    "observation_ms": observation_ms}
    policy.eval()
    obs = make_obs(config, 1)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        result["encoder"] = median_ms(lambda: policy.encoder(policy.normalize_obs(obs)))
    for steps in DDIM_STEPS:
        timing = median_ms(lambda: policy.predict_action_chunk(obs, generator=generator, num_inference_steps=steps))
        timing["replan_step_ms"] = round(observation_ms + timing["median_ms"], 2)
        timing["amortised_step_ms"] = round(observation_ms + timing["median_ms"] / config.n_action_steps, 2)
        result[f"ddim{steps}"] = timing
    if compare:
        result["fast_vs_reference"] = fast_vs_reference(policy, obs)
    log.info("inference of %s/%s done", config.obs_type, config.head)
    if not train:
        return result
    policy.train()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    batch = {"obs": make_obs(config, TRAIN_BATCH), "action": torch.randn(TRAIN_BATCH, config.horizon, config.action_dim)}

    def train_step() -> None:
        loss = policy.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    timing = median_ms(train_step, TRAIN_STEPS)
    result["train"] = {"batch": TRAIN_BATCH, **timing,
                       "samples_per_s": round(TRAIN_BATCH / (timing["median_ms"] / 1e3), 1)}
    return result


def fast_vs_reference(policy: DiffusionPolicy, obs: dict[str, torch.Tensor]) -> dict[str, dict]:
    """DDIM-10 re-plan ms, fast sampler and reference loop, per intra-op thread count (``THREADS`` restored after)."""
    out = {}
    repeats = REPEATS if policy.config.head == "dit" else 3  # the U-Net's reference re-plan takes about 1 s
    try:
        for threads in FAST_THREADS:
            torch.set_num_threads(threads)
            timings = {}
            variants = [("reference", True, False), ("fast", False, False)]
            if policy.config.head == "dit":
                variants.append(("fast_traced", False, True))  # opt-in torch.jit.trace of the loop
            for name, reference, trace in variants:
                policy.fast_sampler.trace = trace
                generator = torch.Generator().manual_seed(0)
                timings[name] = median_ms(lambda: policy.predict_action_chunk(  # noqa: B023
                    obs, generator=generator, num_inference_steps=FAST_STEPS, reference=reference),  # noqa: B023
                    repeats)
            fast, reference = timings["fast"], timings["reference"]
            out[f"threads_{threads}"] = {
                **timings, "fast_over_reference": round(fast["median_ms"] / reference["median_ms"], 3),
                "fast_over_reference_cpu": round(fast["cpu_median_ms"] / reference["cpu_median_ms"], 3)}
    finally:
        torch.set_num_threads(THREADS)
        policy.fast_sampler.trace = False
    return out


def dit_matmul_floor(policy: DiffusionPolicy) -> dict[str, float]:
    """DDIM-10 re-plan ms of the DiT's GEMMs alone, in the fast sampler's layout, at 1 thread.

    Every projection of every block at every step (``addmm`` on the (in, out) weights the fast
    path uses, 16 action tokens), nothing else: what the same math cannot go below. With weights
    of all blocks in turn (``distinct_weights``) they stream from L3 or memory, as in a re-plan;
    with one block's weights repeated (``cache_resident``) they stay in L2: the gap is memory traffic.
    """
    plan, fast, _ = policy.fast_sampler.prepare(policy.net, policy.inference_scheduler, FAST_STEPS,
                                                torch.device("cpu"))
    rows = policy.config.horizon
    x, hidden = torch.randn(rows, fast.d_model), torch.randn(rows, 4 * fast.d_model)
    projections = [[(block[name], hidden if name == "fc2" else x) for name in ("self_in", "self_out", "fc1", "fc2")]
                   for block in fast.blocks]

    def gemms(blocks: list) -> None:
        for _ in range(len(plan.timesteps)):
            for block in blocks:
                for (bias, weight), inputs in block:
                    torch.addmm(bias, inputs, weight)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            return {"distinct_weights": median_ms(lambda: gemms(projections))["cpu_median_ms"],
                    "cache_resident": median_ms(lambda: gemms([projections[0]] * len(projections)))["cpu_median_ms"],
                    "weights_MB": round(sum(w.numel() * 4 for block in projections for (_, w), _ in block) / 1e6, 1)}
    finally:
        torch.set_num_threads(threads)


class _StepTimer(pl.Callback):
    """Wall and process CPU time at each training batch's start: consecutive starts bound one whole step."""

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def on_train_batch_start(self, trainer: pl.Trainer, module: pl.LightningModule, batch: object,
                             batch_idx: int) -> None:
        self.wall.append(time.perf_counter())
        self.cpu.append(time.process_time())


def method_config(method: str, params: PolicyParams) -> DiffusionPolicyConfig:
    """The stage's network of ``method`` (``train_policy.policy_config`` without a demo store)."""
    demos, net, choice = DemosParams(), params.network, getattr(params, method)
    return DiffusionPolicyConfig(
        obs_type=choice.obs_type, head=choice.head, n_points=demos.policy_cloud.n_points,
        image_shape=(3, *demos.image_size), n_obs_steps=net.n_obs_steps, horizon=net.horizon,
        n_action_steps=net.n_action_steps, d_model=net.d_model, n_layers=net.n_layers, n_heads=net.n_heads,
        mlp_ratio=net.mlp_ratio, dropout=net.dropout, attn_dropout=net.attn_dropout,
        unet_down_dims=tuple(net.unet_down_dims), image_base_width=net.image_base_width,
        num_train_timesteps=net.num_train_timesteps, num_inference_steps=net.num_inference_steps)


def training_rate(config: DiffusionPolicyConfig, params: PolicyParams, batch: int, steps: int) -> dict[str, float]:
    """Optimiser steps/s and samples/s of a Lightning fit of the stage's module (median of ``steps`` steps).

    A step is batch start to next batch start: loading, forward, backward, AdamW, scheduler, EMA.
    """
    torch.manual_seed(0)
    module = PolicyModule(DiffusionPolicy(config, JOINT_LIMITS), train_config(params))
    n = batch * (steps + 2)  # step 0 warms up; the last batch's start closes the last timed step
    windows = ChunkDataset(make_obs(config, n), torch.randn(n, config.horizon, config.action_dim))
    timer = _StepTimer()
    trainer = pl.Trainer(max_steps=steps + 2, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         limit_val_batches=0, callbacks=[timer])
    trainer.fit(module, DataLoader(windows, batch_size=batch, shuffle=True,
                                   generator=torch.Generator().manual_seed(0)))
    wall = float(np.median(np.diff(timer.wall)[1:]))
    cpu = float(np.median(np.diff(timer.cpu)[1:]))
    return {"step_median_ms": round(1e3 * wall, 1), "step_cpu_median_ms": round(1e3 * cpu, 1),
            "steps_per_s": round(1.0 / wall, 3), "samples_per_s": round(batch / wall, 1)}


def stage_times(params: PolicyParams) -> dict[str, dict]:
    """Fit time of each method's last default-scale ``train_policy`` run, from its metrics file; None if absent.

    ``stage_wall_s`` (setup, fit, plot and export) comes from the stage's MLflow run when the
    default sqlite store exists here; it is never created by this benchmark.
    """
    import mlflow
    from mlflow.exceptions import MlflowException

    from dexknot.experiment_tracking import resolve_tracking_uri

    uri = resolve_tracking_uri(REPO)
    store = Path(uri.removeprefix("sqlite:///")) if uri.startswith("sqlite:///") else None
    client = None
    if store is not None and store.is_file():
        client = mlflow.MlflowClient(tracking_uri=uri)
    out: dict[str, dict] = {}
    for method in POLICY_METHODS:
        path = REPO / params.metrics_dir / f"train_policy_{method}.json"
        if not path.is_file():
            out[method] = None
            continue
        metrics = json.loads(path.read_text())
        row = {"metrics_file": str(path.relative_to(REPO)), "fit_seconds": metrics.get("train_seconds"),
               "global_step": metrics.get("global_step"), "samples_per_s": metrics.get("train_samples_per_s"),
               "stage_wall_s": None}
        run_id = metrics.get("mlflow_run_id")
        if client is not None and run_id:
            try:
                info = client.get_run(run_id).info
                if info.end_time:
                    row["stage_wall_s"] = round((info.end_time - info.start_time) / 1e3, 1)
            except MlflowException as exc:  # a store that lacks the run: the fit time still stands
                log.info("no MLflow run %s for %s: %s", run_id, method, exc)
        out[method] = row
    return out


def training_block(batch: int, steps: int) -> dict:
    """Issue 18's training bench: steps/s and samples/s per method and thread count, and the stages' times."""
    params = PolicyParams()
    bf16_native = bool({"avx512_bf16", "amx_bf16"} & set(cpu_model().get("vector_flags", [])))
    bf16_params = replace(params, train=replace(params.train, bf16=True))
    rates: dict[str, dict] = {}
    try:
        for method in POLICY_METHODS:
            config = method_config(method, params)
            rates[method] = {}
            for threads in TRAINING_THREADS:
                torch.set_num_threads(threads)
                rates[method][f"threads_{threads}"] = training_rate(config, params, batch, steps)
            if bf16_native:
                torch.set_num_threads(1)
                rates[method]["threads_1_bf16"] = training_rate(config, bf16_params, batch, steps)
            log.info("training %s: %s", method, rates[method])
    finally:
        torch.set_num_threads(THREADS)
    return {"batch_size": batch, "params_batch_size": params.train.batch_size, "timed_steps": steps,
            "bf16": params.train.bf16, "optimizer": "AdamW fused",
            # bf16 autocast pays on a CPU only with AVX512-BF16 or AMX (19x slower than fp32 at batch 256 on
            # AVX2), so its rate (`threads_1_bf16`) is measured only there.
            "bf16_native": bf16_native, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "data": "in-memory random windows", "rates": rates, "stages": stage_times(params)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--train-batch", type=int, default=PolicyParams().train.batch_size,
                        help="batch of the training block (default: policy.train.batch_size)")
    parser.add_argument("--train-steps", type=int, default=TRAINING_STEPS, help="timed steps per training rate")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    load_before = os.getloadavg()[0]
    torch.set_num_threads(THREADS)
    cv2.setNumThreads(THREADS)
    observation = observation_costs()
    log.info("observation processing: %s", {k: v["median_ms"] for k, v in observation.items()})
    # The U-Net head variant of DP3: inference only (its training cost is far above the DiT's on 2 cores).
    results = {name: bench_method(DiffusionPolicyConfig(**overrides), observation[name.split("_")[0]]["median_ms"],
                                  train=name != "dp3_unet")
               for name, overrides in METHODS.items()}
    dexknot = results["dexknot"]
    depth_sweep = {f"n_layers_{depth}": bench_method(DiffusionPolicyConfig(n_layers=depth),
                                                     observation["dexknot"]["median_ms"], train=False,
                                                     compare=False)
                   for depth in DEPTH_SWEEP}
    reidentify_ms = observation["dexknot_reidentify"]["median_ms"]
    training = training_block(args.train_batch, args.train_steps)
    default = DiffusionPolicyConfig()
    path = write_result("policy", {
        "threads": THREADS,
        "caveat": "2 CPU cores shared with other engineers' jobs while measured (see the load average): wall "
                  "times are upper bounds; cpu_median_ms is the process CPU time (all threads) per call",
        "load_average_1min_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "defaults": {"d_model": default.d_model, "horizon": default.horizon, "n_layers": default.n_layers,
                     "n_heads": default.n_heads, "n_action_steps": default.n_action_steps,
                     "unet_down_dims": list(default.unet_down_dims)},
        "inputs": {"camera": f"{WIDTH}x{HEIGHT} RGB-D", "n_points": 1024, "image_shape": list(IMAGE_SHAPE),
                   "inference_batch": 1},
        "observation": observation,
        "methods": results,
        "dexknot_depth_sweep": depth_sweep,
        "dexknot_reidentify_replan_step_ms": {f"ddim{s}": round(reidentify_ms + dexknot[f"ddim{s}"]["median_ms"], 2)
                                              for s in DDIM_STEPS},
        "fast_inference": {
            "ddim_steps": FAST_STEPS,
            "replan_ms": {name: {key: {"reference_ms": v["reference"]["median_ms"], "fast_ms": v["fast"]["median_ms"],
                                       "fast_traced_ms": v.get("fast_traced", {}).get("median_ms"),
                                       "fast_over_reference": v["fast_over_reference"]}
                                 for key, v in result["fast_vs_reference"].items()}
                          for name, result in results.items()},
            "dexknot_matmul_floor_1_thread_ms": dit_matmul_floor(DiffusionPolicy(DiffusionPolicyConfig(
                **METHODS["dexknot"]), JOINT_LIMITS).eval()),
            "goal_dexknot_1_thread_ms_max": FAST_GOAL_MS,
            "met": dexknot["fast_vs_reference"]["threads_1"]["fast"]["median_ms"] <= FAST_GOAL_MS},
        "goal": {"dexknot_replan_step_ms_max": GOAL_MS,
                 "met_ddim10": dexknot["ddim10"]["replan_step_ms"] <= GOAL_MS,
                 "met_ddim16": dexknot["ddim16"]["replan_step_ms"] <= GOAL_MS},
        "training": training})
    log.info("wrote %s", path)


if __name__ == "__main__":
    main()
