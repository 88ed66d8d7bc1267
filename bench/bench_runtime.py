"""Robot runtime cost: round trip of one control step through ``dexknot serve`` over the openpi protocol,
and bundle push + verify + activate. Writes reports/bench/runtime.json.

The runtime runs as its own process on loopback with the paper-size DexKnot policy (D = 256,
H = 16, 6 DiT blocks, DDIM-10, re-plan every 8 steps) and the default encoder architecture;
observations are 640 x 480 RGB-D frames of a small test scene (keypoints identified at the
episode start on the default 4096-point cloud, then tracked with Lucas-Kanade and lifted).
One client sends observations at 10 Hz. ``--cpus 0,1`` pins the server to two cores
(``taskset``); the goal is p99 <= 50 ms of the re-planning steps, half the 10 Hz budget.

Push + verify + activate: ``PUT /deploy`` of a second bundle to the running runtime (upload,
every sha256, model build, warm-up, atomic switch), and a push to a local target folder.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from common import write_result  # noqa: E402

from dexknot.config import load_params  # noqa: E402
from dexknot.deploy.targets import HttpTarget, LocalTarget, push  # noqa: E402
from dexknot.policy.diffusion_policy import DiffusionPolicyConfig  # noqa: E402
from dexknot.training.train_encoder import model_config  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EPISODES, EPISODE_STEPS, RATE_HZ, SCALE = 3, 40, 10.0, 10


def _percentiles(values_ms: list[float]) -> dict[str, float]:
    values = np.asarray(values_ms)
    return {"n": int(values.size), "p50_ms": round(float(np.percentile(values, 50)), 2),
            "p99_ms": round(float(np.percentile(values, 99)), 2), "max_ms": round(float(values.max()), 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cpus", default="", help="taskset CPU list for the server, e.g. 0,1")
    args = parser.parse_args()
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from tests.deploy.bundle_data import make_bundle, observations
    from tests.runtime.server_process import TOKEN, ServerProcess

    params = load_params(REPO / "params.yaml")
    policy = DiffusionPolicyConfig()
    encoder = model_config(params.encoder)
    identify = params.demos.identify_cloud
    work = Path(tempfile.mkdtemp(prefix="bench_runtime."))
    try:
        bundles = [make_bundle(work / str(seed), seed=seed, policy_config=policy, encoder_config=encoder,
                               identify_cloud=identify, scale=SCALE) for seed in (0, 1)]
        bundle_bytes = sum(p.stat().st_size for p in bundles[0].rglob("*") if p.is_file())
        start = time.perf_counter()
        push(LocalTarget(work / "deployed"), bundles[0])
        local_push_s = time.perf_counter() - start
        prefix = ("taskset", "-c", args.cpus) if args.cpus else ()
        server = ServerProcess(work / "deployed", work / "server.log", prefix=prefix)
        try:
            server.wait_ready()
            client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
            steps, replans, starts, server_ms, perception_ms, policy_ms = [], [], [], [], [], []
            for episode in range(EPISODES):
                frames = observations(EPISODE_STEPS, seed=episode, scale=SCALE)
                begin = time.monotonic()
                for t, obs in enumerate(frames):
                    sent = time.perf_counter()
                    reply = client.infer(obs)
                    round_trip = 1e3 * (time.perf_counter() - sent)
                    timing = reply["timing"]
                    (starts if t == 0 else replans if t % policy.n_action_steps == 0 else steps).append(round_trip)
                    server_ms.append(timing["server_ms"])
                    perception_ms.append(timing["perception_ms"])
                    if t % policy.n_action_steps == 0:
                        policy_ms.append(timing["policy_ms"])
                    time.sleep(max(0.0, begin + (t + 1) / RATE_HZ - time.monotonic()))
            os.environ["DEXKNOT_DEPLOY_TOKEN"] = TOKEN
            start = time.perf_counter()
            result = HttpTarget(server.deploy_url).push(bundles[1], timeout_s=600)
            http_push_s = time.perf_counter() - start
            assert result.active_version == server.health()["bundle_version"]
        finally:
            server.kill()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    replan_and_track = replans + steps
    result_doc = {
        "setup": {"policy": "DexKnot keypoints, DiT D=256 x 6, H=16, n_action_steps=8, DDIM-10",
                  "encoder": "default encoder.model architecture", "frames": "640x480 RGB-D",
                  "server_cpus": args.cpus or "all", "torch_threads": params.deploy.server.torch_threads,
                  "load_average_1m_at_end": round(os.getloadavg()[0], 2), "rate_hz": RATE_HZ,
                  "episodes": EPISODES, "episode_steps": EPISODE_STEPS},
        "round_trip": {"replan_steps": _percentiles(replans), "tracking_only_steps": _percentiles(steps),
                       "all_steps_after_start": _percentiles(replan_and_track),
                       "episode_start_identification": _percentiles(starts)},
        "server_side": {"server": _percentiles(server_ms), "perception": _percentiles(perception_ms),
                        "policy_ddim10": _percentiles(policy_ms)},
        "goal_p99_ms": 50.0,
        "goal_met_replan_p99": _percentiles(replans)["p99_ms"] <= 50.0,
        "bundle": {"local_push_verify_activate_s": round(local_push_s, 3),
                   "http_push_verify_warmup_activate_s": round(http_push_s, 3),
                   "bundle_bytes": bundle_bytes},
    }
    print(write_result("runtime", result_doc))


if __name__ == "__main__":
    main()
