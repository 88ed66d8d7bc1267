"""Benchmark of the closed-loop evaluation: per-step cost breakdown, trials per hour, the DP3 cloud.

Run as ``python bench/bench_eval.py [--params params.yaml] [--steps 40] [--trial-steps N]``;
writes ``reports/bench/eval.json``. A step includes physics (50 substeps), head RGB-D rendering
(one lit pass) with depth noise, the method's perception (online keypoints / DP3 cloud / DP
image), the controller and DDIM sampling of a chunk every ``n_action_steps`` steps, and the
knot check, as the ``evaluate`` stage runs them (the robot's self-filter in the perception, the
safety filter, ``policy.control.plan_ahead_steps``). Policies and the encoder have the default
params' architecture; their weights are
untrained (the speed does not depend on them) unless ``--policy-dir`` and the demos encoder
files point at trained ones.

Measured: each method's per-step milliseconds by phase on one core (one ``--steps`` trial,
:data:`dexknot.sim.episode.PHASES`; world building and the tugs per trial); DexKnot's
throughput with one worker per core (``--throughput-trials`` trials of ``--trial-steps``
steps, default ``evaluate.steps``, process start-up included; by the wall clock, and from the
pool's CPU time, which other processes on the cores do not inflate much); a robot frame rendered with
and without labels, and its DP3 cloud (``demos.policy_cloud``). The default and the
paper-scale evaluation (3 methods x 2 splits x 5 states x 50 trials) are estimated from the
CPU time per trial.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from common import write_result  # noqa: E402

from dexknot.config import load_params  # noqa: E402
from dexknot.core.seeds import stage_seed  # noqa: E402
from dexknot.evaluation.closed_loop import TrialSpec, eval_context, plan_trials, run_trials  # noqa: E402
from dexknot.policy.demo_preprocess import episode_inputs  # noqa: E402
from dexknot.sim.episode import PHASES  # noqa: E402


def untrained_models(params, folder: Path) -> tuple[str, str, str]:
    """Default-architecture policies of the three methods and an encoder + reference, untrained."""
    import torch

    from dexknot.core.joints import JOINT_LIMITS
    from dexknot.correspondence.identification import ReferenceObservation
    from dexknot.correspondence.bundle import REFERENCE_FILE, WEIGHTS_FILE, TrainingCloud, save_bundle
    from dexknot.correspondence.pointnet2 import PointNet2Encoder
    from dexknot.policy.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
    from dexknot.training.checkpoint import save_policy
    from dexknot.training.train_encoder import model_config

    torch.manual_seed(0)
    net, demos = params.policy.network, params.demos
    height, width = demos.image_size
    for method in ("dexknot", "dp3", "dp"):
        choice = getattr(params.policy, method)
        config = DiffusionPolicyConfig(
            obs_type=choice.obs_type, head=choice.head, n_points=demos.policy_cloud.n_points,
            image_shape=(3, int(height), int(width)), n_obs_steps=net.n_obs_steps, horizon=net.horizon,
            n_action_steps=net.n_action_steps, d_model=net.d_model, n_layers=net.n_layers, n_heads=net.n_heads,
            unet_down_dims=tuple(net.unet_down_dims), image_base_width=net.image_base_width,
            image_crop_fraction=net.image_crop_fraction,
            num_train_timesteps=net.num_train_timesteps, num_inference_steps=net.num_inference_steps)
        policy = DiffusionPolicy(config, JOINT_LIMITS)
        shapes = {"state": (26,), "action": (26,), "keypoints": (10, 3), "pointcloud": (3,)}
        stats = {name: {"min": -np.ones(shape), "max": np.ones(shape)} for name, shape in shapes.items()}
        stats["action"] = stats["state"] = {"min": JOINT_LIMITS[:, 0], "max": JOINT_LIMITS[:, 1]}
        policy.set_normalizer_stats({k: v for k, v in stats.items() if k in policy.normalizer.fields})
        save_policy(policy, folder / "policy" / method)
    encoder = PointNet2Encoder(model_config(params.encoder)).eval()
    cloud = np.random.default_rng(0).uniform([0.4, -0.2, 0.76], [0.8, 0.2, 0.9],
                                             (params.encoder.model.n_points, 3)).astype(np.float32)
    reference = ReferenceObservation.from_encoder(encoder, cloud, np.arange(10) * 7)
    # The bundle the train_encoder stage writes: weights, reference and the cloud it was trained on.
    bundle = save_bundle(folder / "encoder", encoder, reference, {"encoder": {}, "reference": {}, "training": {}},
                         training_cloud=TrainingCloud(params.track.cloud, params.encoder.model.n_points))
    return str(folder / "policy"), str(bundle / WEIGHTS_FILE), str(bundle / REFERENCE_FILE)


def measure(params, specs, policy_dir, checkpoint, reference, steps, workers) -> dict:
    """Run ``specs`` (``steps`` control steps each) on ``workers`` processes; rates and per-step phase costs."""
    demos = replace(params.demos, encoder_checkpoint=checkpoint, reference=reference)
    # The evaluate stage's setup: the robot's self-filter in the perception, its planning ahead.
    inputs = episode_inputs(demos, params.track.tracker, params.track.keypoints, 0, params.robot,
                            similarity_threshold=params.encoder.similarity_threshold)
    cfg = replace(params.evaluate, policy_dir=policy_dir, steps=steps)
    ctx = eval_context(cfg, params.synth, params.expert.script, params.robot, params.knot, inputs,
                       stage_seed(params.seed, "evaluate"), record_rollouts=False,
                       max_joint_step=params.deploy.safety.max_joint_step,
                       plan_ahead_steps=params.policy.control.plan_ahead_steps)
    start, load_before, children_before = time.perf_counter(), os.getloadavg()[0], os.times()
    results = run_trials(specs, ctx, workers, progress=False)
    wall = time.perf_counter() - start
    children = os.times()
    n_steps = sum(r["steps"] for r in results)
    plan = [r["controller"]["step_s_max"] for r in results if "controller" in r]
    # World building and the tugs (mostly the one after the last step) are per trial, the rest per step.
    out = {"trials": len(results), "workers": workers, "steps": n_steps, "wall_seconds": round(wall, 2),
           "control_steps_per_second": round(n_steps / wall, 3),
           # 1-minute load average before and after (other processes sharing the cores slow the wall clock).
           "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)]}
    if workers > 1:
        # The pool's processes, start-up (imports, models, GL) included: the CPU a quiet machine would need.
        out["pool_cpu_seconds"] = round(children.children_user + children.children_system
                                        - children_before.children_user - children_before.children_system, 2)
    for key, field in (("cpu", "phase_cpu_seconds"), ("wall", "phase_seconds")):
        phases = {phase: sum(r[field][phase] for r in results) for phase in PHASES}
        step_ms = {phase: round(1e3 * phases[phase] / max(n_steps, 1), 2) for phase in PHASES
                   if phase not in ("world", "tug")}
        out[f"{key}_step_ms"] = {**step_ms, "total": round(sum(step_ms.values()), 2)}
        out[f"{key}_seconds_per_trial"] = {"world": round(phases["world"] / len(results), 3),
                                           "tug": round(phases["tug"] / len(results), 3)}
    return {**out,
            "controller_step_ms_max": round(1e3 * float(np.max(plan)), 2) if plan else None}


def frame_costs(params, repeats: int) -> dict:
    """Milliseconds (wall and CPU, all threads) of one head-camera frame of the robot world rendered with labels
    (two passes) and without (one lit pass, the episodes'), and of DP3's cloud (``demos.policy_cloud``) of it."""
    from dexknot.perception.geometry import build_cloud
    from dexknot.sim.camera import HeadCamera, camera_to_base
    from dexknot.sim.catalog import load_catalog
    from dexknot.sim.depth_noise import apply_depth_noise, to_depth_units
    from dexknot.sim.manual_video import DEPTH_SCALE
    from dexknot.sim.robot_world import build_robot_world

    def median_ms(work) -> dict:
        times, cpu_times = [], []
        for _ in range(repeats + 1):
            start, cpu_start = time.perf_counter(), time.process_time()
            work()
            times.append(time.perf_counter() - start)
            cpu_times.append(time.process_time() - cpu_start)
        return {"median_ms": round(1e3 * float(np.median(times[1:])), 2),
                "median_cpu_ms": round(1e3 * float(np.median(cpu_times[1:])), 2)}

    synth = params.synth
    world = build_robot_world(load_catalog(params.evaluate.catalog).bags["bag04"], "VC", synth, params.robot,
                              params.knot, np.random.default_rng(0))
    camera = HeadCamera(world.model, "head", synth.world.zfar)
    try:
        render = {"two_passes_with_labels": median_ms(lambda: camera.render(world.data)),
                  "one_pass": median_ms(lambda: camera.render(world.data, labels=False))}
        frame = camera.render(world.data, labels=False)
    finally:
        camera.close()
    rng = np.random.default_rng(0)
    depth = to_depth_units(apply_depth_noise(frame.depth, camera.intrinsics.fx, synth.depth_noise, rng), DEPTH_SCALE)
    to_base = camera_to_base(world.data, "head")
    cloud = build_cloud(depth, None, camera.intrinsics, DEPTH_SCALE, to_base, params.demos.policy_cloud, rng)
    timed = median_ms(lambda: build_cloud(depth, None, camera.intrinsics, DEPTH_SCALE, to_base,
                                          params.demos.policy_cloud, rng))
    return {"repeats": repeats, "render": render, "dp3_cloud": {**timed, "counts": cloud.counts}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--steps", type=int, default=40, help="control steps of each method's one-core trial")
    parser.add_argument("--trial-steps", type=int, help="control steps of the throughput trials "
                                                        "(default evaluate.steps)")
    parser.add_argument("--throughput-trials", type=int, help="DexKnot trials on all cores (default 2 per core)")
    parser.add_argument("--frame-repeats", type=int, default=20, help="repeats of the render and cloud timings")
    parser.add_argument("--policy-dir", help="trained policies (default: untrained, default architecture)")
    args = parser.parse_args()
    params = load_params(args.params)
    cores = os.cpu_count() or 1
    trial_steps = args.trial_steps or params.evaluate.steps
    n_throughput = args.throughput_trials or 2 * cores
    with tempfile.TemporaryDirectory() as tmp:
        policy_dir, checkpoint, reference = untrained_models(params, Path(tmp))
        if args.policy_dir:
            policy_dir, checkpoint, reference = args.policy_dir, params.demos.encoder_checkpoint, params.demos.reference
        per_method = {method: {"one_core": measure(params, [TrialSpec(method, "seen", "bag04", "VC", 0)], policy_dir,
                                                   checkpoint, reference, args.steps, 1)}
                      for method in ("dexknot", "dp3", "dp")}
        specs = [TrialSpec("dexknot", "seen", "bag04", "VC", t) for t in range(n_throughput)]
        throughput = measure(params, specs, policy_dir, checkpoint, reference, trial_steps, cores)
    # Trials that stop early (instability, an untrained policy) are shorter: the full-length rate is the bound.
    throughput["trials_per_hour"] = round(3600 * throughput["trials"] / throughput["wall_seconds"], 1)
    throughput["trials_per_hour_full_length"] = round(
        3600 * throughput["control_steps_per_second"] / params.evaluate.steps, 1)

    def trial_cpu_seconds(method: str, steps: int) -> float:
        one = per_method[method]["one_core"]
        return sum(one["cpu_seconds_per_trial"].values()) + steps * one["cpu_step_ms"]["total"] / 1e3

    # CPU time, unlike wall time, does not count waiting for a shared core: the estimate of a quiet machine.
    per_method_cpu = {method: round(trial_cpu_seconds(method, params.evaluate.steps), 2) for method in per_method}
    throughput["trials_per_hour_from_cpu"] = round(3600 * cores / per_method_cpu["dexknot"], 1)
    if "pool_cpu_seconds" in throughput:
        # The same from the throughput pool's own CPU time (worker start-up included, the trials' real lengths).
        throughput["trials_per_hour_from_pool_cpu"] = round(
            3600 * throughput["trials"] * cores / max(throughput["pool_cpu_seconds"], 1e-9), 1)

    def estimate(specs: list[TrialSpec]) -> dict:
        core_seconds = sum(per_method_cpu[s.method] for s in specs if s.method in per_method)
        return {"trials": len(specs), "steps": params.evaluate.steps, "core_seconds_estimate": round(core_seconds, 1),
                "wall_hours_estimate": round(core_seconds / min(cores, len(specs)) / 3600, 2)}

    paper = replace(params.evaluate, methods=["dexknot", "dp3", "dp"], deformations=["VC", "HC", "DC", "TF", "IF"],
                    trials=50)
    result = {"steps_per_trial": args.steps, "trained_weights": bool(args.policy_dir), "methods": per_method,
              "full_trial_cpu_seconds": per_method_cpu,
              "dexknot_throughput": throughput, "frame": frame_costs(params, args.frame_repeats),
              "default_evaluation": estimate(plan_trials(params.evaluate)),
              "paper_evaluation": {**estimate(plan_trials(paper)),
                                   "overrides": "evaluate.methods=[dexknot,dp3,dp] "
                                                "evaluate.deformations=[VC,HC,DC,TF,IF] evaluate.trials=50"},
              "note": "estimates: full-length trials at the one-core CPU costs (world, steps, tugs), spread over the "
                      "cores (oracle and random rows at zero cost); no process start-up"}
    print(write_result("eval", result))


if __name__ == "__main__":
    main()
