"""Benchmark of the closed-loop evaluation: simulated control steps per second per method.

Run as ``python bench/bench_eval.py [--params params.yaml] [--steps 40]``; writes
``reports/bench/eval.json``. A step includes physics (50 substeps), head RGB-D rendering
with depth noise, the method's perception (online keypoints / DP3 cloud / DP image), the
controller and DDIM sampling of a chunk every ``n_action_steps`` steps. Policies and the
encoder have the default params' architecture; their weights are untrained (the speed does
not depend on them) unless ``--policy-dir`` and the demos encoder files point at trained
ones. Measured on one core (one trial per method) and with every core (one trial per core
and method); the default evaluation's wall time is estimated from the one-core rates.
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


def untrained_models(params, folder: Path) -> tuple[str, str, str]:
    """Default-architecture policies of the three methods and an encoder + reference, untrained."""
    import torch

    from dexknot.core.joints import JOINT_LIMITS
    from dexknot.correspondence.identification import ReferenceObservation
    from dexknot.correspondence.pointnet2 import PointNet2Encoder, save_encoder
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
    checkpoint = save_encoder(folder / "encoder.safetensors", encoder)
    reference = ReferenceObservation.from_encoder(encoder, cloud, np.arange(10) * 7).save(folder / "reference.npz")
    return str(folder / "policy"), str(checkpoint), str(reference)


def measure(params, specs, policy_dir, checkpoint, reference, steps, workers) -> dict:
    demos = replace(params.demos, encoder_checkpoint=checkpoint, reference=reference)
    inputs = episode_inputs(demos, params.track.tracker, params.track.keypoints, 0, None,
                            similarity_threshold=params.encoder.similarity_threshold)
    cfg = replace(params.evaluate, policy_dir=policy_dir, steps=steps)
    ctx = eval_context(cfg, params.synth, params.expert.script, params.robot, params.knot, inputs, stage_seed(params.seed, "evaluate"),
                       record_rollouts=False, max_joint_step=params.deploy.safety.max_joint_step)
    start = time.perf_counter()
    results = run_trials(specs, ctx, workers, progress=False)
    wall = time.perf_counter() - start
    n_steps = sum(r["steps"] for r in results)
    plan = [r["controller"]["step_s_max"] for r in results if "controller" in r]
    return {"trials": len(results), "workers": workers, "steps": n_steps, "wall_seconds": round(wall, 2),
            "control_steps_per_second": round(n_steps / wall, 3),
            "controller_step_ms_max": round(1e3 * float(np.max(plan)), 2) if plan else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--steps", type=int, default=40, help="control steps per measured trial")
    parser.add_argument("--policy-dir", help="trained policies (default: untrained, default architecture)")
    args = parser.parse_args()
    params = load_params(args.params)
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        policy_dir, checkpoint, reference = untrained_models(params, Path(tmp))
        if args.policy_dir:
            policy_dir, checkpoint, reference = args.policy_dir, params.demos.encoder_checkpoint, params.demos.reference
        per_method = {}
        for method in ("dexknot", "dp3", "dp"):
            one = [TrialSpec(method, "seen", "bag04", "VC", 0)]
            every = [TrialSpec(method, "seen", "bag04", "VC", t) for t in range(cores)]
            per_method[method] = {"one_core": measure(params, one, policy_dir, checkpoint, reference, args.steps, 1),
                                  "all_cores": measure(params, every, policy_dir, checkpoint, reference, args.steps,
                                                       cores)}
    default = plan_trials(params.evaluate)
    # Core-seconds of the default evaluation at each method's one-core rate, spread over the cores.
    core_seconds = sum(params.evaluate.steps / per_method[s.method]["one_core"]["control_steps_per_second"]
                       for s in default if s.method in per_method)
    result = {"steps_per_trial": args.steps, "trained_weights": bool(args.policy_dir), "methods": per_method,
              "default_evaluation": {"trials": len(default), "steps": params.evaluate.steps,
                                     "core_seconds_estimate": round(core_seconds, 1),
                                     "wall_seconds_estimate": round(core_seconds / min(cores, len(default)), 1),
                                     "note": "full-length trials (failing ones may stop early on instability), "
                                             "one-core rates, no process start-up"}}
    print(write_result("eval", result))


if __name__ == "__main__":
    main()
