"""Policy cost on CPU: DDIM inference latency per re-plan (10 and 16 steps) and training throughput,
for DexKnot (keypoints), DP3 (point cloud) and DP (image), at paper sizes (D = 256, H = 16).
Writes reports/bench/policy.json.

Runs with torch.set_num_threads(2) on a machine whose 2 cores may be shared with other
work: the numbers are upper bounds on a dedicated 2-core machine.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import write_result  # noqa: E402

from dexknot.models.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig  # noqa: E402

THREADS = 2
N_POINTS = 1024
IMAGE_SHAPE = (3, 96, 128)
TRAIN_BATCH = 16
TRAIN_STEPS = 3
INFERENCE_REPEATS = 7
DDIM_STEPS = (10, 16)
DEPTHS = (4, 6, 8)
METHODS = {"dexknot": {"obs_type": "keypoints"},
           "dp3": {"obs_type": "pointcloud", "n_points": N_POINTS},
           "dp3_unet": {"obs_type": "pointcloud", "n_points": N_POINTS, "head": "unet"},
           "dp": {"obs_type": "image", "image_shape": IMAGE_SHAPE}}
LIMITS = np.stack([np.full(26, -np.pi), np.full(26, np.pi)], axis=1)


def make_obs(config: DiffusionPolicyConfig, batch: int) -> dict[str, torch.Tensor]:
    obs = {"state": torch.randn(batch, config.n_obs_steps, config.state_dim)}
    if config.obs_type == "image":
        obs["image"] = torch.randint(0, 256, (batch, config.n_obs_steps, *config.image_shape), dtype=torch.uint8)
    else:
        obs[config.obs_type] = torch.randn(batch, config.n_obs_steps, *config.obs_shape)
    return obs


def median_ms(fn, repeats: int) -> dict[str, float]:
    fn()  # warm-up: first-call allocations and kernel selection
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"median_ms": round(1e3 * float(np.median(times)), 2), "min_ms": round(1e3 * min(times), 2)}


def bench_method(config: DiffusionPolicyConfig) -> dict:
    torch.manual_seed(0)
    policy = DiffusionPolicy(config, LIMITS)
    result: dict = {"parameters_M": round(sum(p.numel() for p in policy.parameters()) / 1e6, 2)}
    policy.eval()
    obs = make_obs(config, 1)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        result["encoder"] = median_ms(lambda: policy.encoder(policy.normalize_obs(obs)), INFERENCE_REPEATS)
    for steps in DDIM_STEPS:
        timing = median_ms(lambda: policy.predict_action_chunk(obs, generator=generator, num_inference_steps=steps),
                           INFERENCE_REPEATS)
        timing["per_control_step_amortised_ms"] = round(timing["median_ms"] / config.n_action_steps, 2)
        result[f"inference_ddim{steps}"] = timing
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


def main() -> None:
    torch.set_num_threads(THREADS)
    default = DiffusionPolicyConfig()
    results = {name: bench_method(DiffusionPolicyConfig(**overrides)) for name, overrides in METHODS.items()}
    depth_sweep = {}
    for depth in DEPTHS:
        config = DiffusionPolicyConfig(n_layers=depth)
        policy = DiffusionPolicy(config, LIMITS).eval()
        obs = make_obs(config, 1)
        depth_sweep[f"n_layers_{depth}"] = {
            f"ddim{steps}": median_ms(lambda: policy.predict_action_chunk(obs, num_inference_steps=steps),
                                      INFERENCE_REPEATS)
            for steps in DDIM_STEPS}
    path = write_result("policy", {
        "torch_threads": THREADS,
        "caveat": "2 CPU cores shared with other engineers' jobs while measured: timings are noisy upper bounds",
        "defaults": {"d_model": default.d_model, "horizon": default.horizon, "n_layers": default.n_layers,
                     "n_heads": default.n_heads, "n_action_steps": default.n_action_steps,
                     "unet_down_dims": list(default.unet_down_dims)},
        "inputs": {"n_points": N_POINTS, "image_shape": list(IMAGE_SHAPE), "inference_batch": 1},
        "methods": results, "dexknot_depth_sweep": depth_sweep})
    print(path.read_text())


if __name__ == "__main__":
    main()
