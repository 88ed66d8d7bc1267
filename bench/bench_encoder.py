"""Correspondence encoder on CPU: identification latency on one 4096-point cloud (d = 512,
goal <= 100 ms), training throughput (pairs/s), peak memory; the same at the default scale of
params.yaml (``encoder.model``, 1024 points). Writes reports/bench/encoder.json.

The numbers depend on other load on the machine: the load average before and after is
recorded with them. Usage: python bench/bench_encoder.py [--threads 2] [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import write_result  # noqa: E402

from dexknot.config import load_params  # noqa: E402
from dexknot.correspondence.dataset import AugmentationConfig, PairDataset, synthetic_pairs  # noqa: E402
from dexknot.correspondence.identification import ReferenceObservation, identify_keypoints  # noqa: E402
from dexknot.correspondence.infonce import InfoNCEConfig, pair_info_nce  # noqa: E402
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder  # noqa: E402
from dexknot.training.encoder_module import make_dataloader  # noqa: E402
from dexknot.training.train_encoder import model_config  # noqa: E402

PAPER_POINTS = 4096
GOAL_MS = 100.0


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_identification(encoder: PointNet2Encoder, n_points: int, repeats: int) -> dict:
    pair = synthetic_pairs(1, n_points, seed=0)[0]
    reference = ReferenceObservation.from_encoder(encoder, pair.cloud1, pair.kp_idx1)
    identify_keypoints(encoder, reference, pair.cloud2, similarity_threshold=0.5)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        identify_keypoints(encoder, reference, pair.cloud2, similarity_threshold=0.5)
        times.append((time.perf_counter() - start) * 1000.0)
    return {"median_ms": round(statistics.median(times), 1), "min_ms": round(min(times), 1),
            "max_ms": round(max(times), 1), "repeats": repeats, "goal_ms": GOAL_MS,
            "meets_goal_median": statistics.median(times) <= GOAL_MS,
            "peak_rss_mib_after": round(peak_rss_mib(), 1)}


def bench_training(config: PointNet2Config, n_points: int, batch_size: int, steps: int) -> dict:
    torch.manual_seed(0)
    encoder = PointNet2Encoder(config).train()
    optimizer = torch.optim.AdamW(encoder.parameters(), lr=1e-3)
    loss_config = InfoNCEConfig()
    pairs = synthetic_pairs(batch_size * (steps + 1), n_points, seed=1)
    loader = make_dataloader(PairDataset(pairs, AugmentationConfig(), seed=0), batch_size, True, 0, 0)
    generator = torch.Generator().manual_seed(0)
    times = []
    for step, batch in enumerate(loader):
        start = time.perf_counter()
        feats = encoder(torch.cat([batch["cloud1"], batch["cloud2"]]))
        b = batch["cloud1"].shape[0]
        loss = pair_info_nce(feats[:b], feats[b:], batch["cloud1"], batch["cloud2"], batch["kp_idx1"],
                             batch["kp_idx2"], batch["valid"], loss_config, generator)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step > 0:  # the first step pays one-off allocation costs
            times.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    return {"batch_pairs": batch_size, "steps_timed": len(times), "median_step_s": round(seconds, 3),
            "pairs_per_s": round(batch_size / seconds, 2), "peak_rss_mib_after": round(peak_rss_mib(), 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=10, help="timed identification calls")
    parser.add_argument("--batch", type=int, default=4, help="pairs per training step")
    parser.add_argument("--steps", type=int, default=4, help="timed training steps")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    default = load_params(Path(__file__).resolve().parents[1] / "params.yaml").encoder
    # Smaller scale first: peak RSS is per process and only grows.
    scales = {"default": (model_config(default), default.model.n_points), "paper": (PointNet2Config(), PAPER_POINTS)}
    result: dict = {"torch_threads": args.threads}
    for name, (config, n_points) in scales.items():
        torch.manual_seed(0)
        encoder = PointNet2Encoder(config).eval()
        result[name] = {
            "config": config.to_dict(),
            "n_points": n_points,
            "n_parameters": sum(p.numel() for p in encoder.parameters()),
            "identification": bench_identification(encoder, n_points, args.repeats),
            "training": bench_training(config, n_points, args.batch, args.steps),
        }
    result.update({
        "load_average_1min_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
        "caveat": "2-core machine shared with other engineers' jobs while measured; see the load average",
    })
    path = write_result("encoder", result)
    print(path.read_text())


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
