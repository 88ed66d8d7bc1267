"""Robot runtime cost: round trip of one control step through ``dexknot serve`` over the openpi protocol,
and bundle push + verify + activate. Writes reports/bench/runtime.json.

The runtime runs as its own process on loopback with the paper-size DexKnot policy (D = 256,
H = 16, 6 DiT blocks, DDIM-10, re-plan every 8 steps) and the default encoder architecture;
observations are 640 x 480 RGB-D frames of a small test scene (keypoints identified at the
episode start on the default 4096-point cloud, then tracked with Lucas-Kanade and lifted).
Three rows on the same machine, each its own server process:

- reference: one robot, the bundle re-plans synchronously (``plan_ahead_steps`` 0): a boundary
  step waits for its DDIM-10 plan;
- one robot with a bundle that plans ``--plan-ahead`` steps ahead (the chunk for boundary b is
  planned on a thread from step b - k's observation, see ``dexknot.policy.controller``), so no
  step waits for a plan: what planning ahead alone changes;
- target: ``--robots`` robots (4) at 10 Hz with that bundle, their starts spread over one chunk
  (robots are not in phase). Every robot's episode starts (a whole-cloud identification) run in
  the same server. The robots send frames packed before the clock starts (on a robot, that
  work is the robot computer's); the server decodes them.

Steps are counted by kind: the episode start, the boundary (collects or computes a chunk), the
launch (plan ahead starts, k steps before a boundary) and tracking-only. ``--cpus 0,1`` pins the
server to two cores (``taskset``). Goal: p99 of every step after the start <= 50 ms in the
target row, half the 10 Hz budget.

Push + verify + activate: ``PUT /deploy`` of a second bundle to the running runtime (upload,
every sha256, model build, warm-up, atomic switch), and a push to a local target folder.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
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
EPISODES, EPISODE_STEPS, RATE_HZ, SCALE = 2, 100, 10.0, 10
ROBOTS, PLAN_AHEAD = 4, 2  # the load: 4 robots; the target row's bundle plans 2 steps ahead
GOAL_P99_MS = 50.0


def _percentiles(values_ms: list[float]) -> dict[str, float]:
    values = np.asarray(values_ms)
    return {"n": int(values.size), "p50_ms": round(float(np.percentile(values, 50)), 2),
            "p99_ms": round(float(np.percentile(values, 99)), 2), "max_ms": round(float(values.max()), 2)}


def _robot(uri: str, packed_episodes: list[list[bytes]], n_action_steps: int, plan_ahead: int,
           start_delay_s: float, record: dict[str, list[float]]) -> None:
    """One robot: its pre-packed episodes at ``RATE_HZ`` over one websocket, each step's round trip by kind.

    The frames are packed (openpi's msgpack_numpy) before the clock starts: on a real robot that
    work runs on the robot's computer, here it would take the server's cores.
    """
    import websockets.sync.client
    from openpi_client import msgpack_numpy

    time.sleep(start_delay_s)
    with websockets.sync.client.connect(uri, compression=None, max_size=None) as connection:
        msgpack_numpy.unpackb(connection.recv())  # the server's metadata
        for frames in packed_episodes:
            begin = time.monotonic()
            for t, message in enumerate(frames):
                sent = time.perf_counter()
                connection.send(message)
                answer = connection.recv()
                round_trip = 1e3 * (time.perf_counter() - sent)
                if isinstance(answer, str):
                    raise RuntimeError(f"runtime bench: the server refused a step: {answer}")
                timing = msgpack_numpy.unpackb(answer)["timing"]
                boundary = t % n_action_steps == 0
                kind = ("starts" if t == 0 else "boundary" if boundary
                        else "launch" if plan_ahead and (t + plan_ahead) % n_action_steps == 0 else "tracking")
                record[kind].append(round_trip)
                record["server_ms"].append(timing["server_ms"])
                record["perception_ms"].append(timing["perception_ms"])
                if boundary:
                    record["policy_ms"].append(timing["policy_ms"])
                time.sleep(max(0.0, begin + (t + 1) / RATE_HZ - time.monotonic()))


def serve_robots(bundle: Path, work: Path, robots: int, episodes: int, steps: int, n_action_steps: int,
                 plan_ahead: int, cpus: str) -> dict:
    """``robots`` clients at ``RATE_HZ`` on one ``dexknot serve``; round trips per step kind, in ms."""
    from openpi_client import msgpack_numpy

    from tests.deploy.bundle_data import observations
    from tests.runtime.server_process import ServerProcess

    deployed = work / f"deployed_{robots}_{plan_ahead}"
    push(LocalTarget(deployed), bundle)
    prefix = ("taskset", "-c", cpus) if cpus else ()
    server = ServerProcess(deployed, work / f"server_{robots}_{plan_ahead}.log", prefix=prefix)
    kinds = ("starts", "boundary", "launch", "tracking", "server_ms", "perception_ms", "policy_ms")
    records = [{kind: [] for kind in kinds} for _ in range(robots)]
    try:
        server.wait_ready()
        # Each robot its own scene seeds. Robots are not in phase: their starts are spread over one
        # chunk (n_action_steps control periods), so their re-plans do not all fall on the same step.
        packer = msgpack_numpy.Packer()
        packed = [[[packer.pack(obs) for obs in observations(steps, seed=100 * robot + episode, scale=SCALE)]
                   for episode in range(episodes)] for robot in range(robots)]
        threads = [threading.Thread(target=_robot, args=(
            server.ws_url, packed[robot], n_action_steps, plan_ahead, robot * n_action_steps / (RATE_HZ * robots),
            records[robot]), daemon=True) for robot in range(robots)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        if any(len(record["starts"]) != episodes for record in records):
            raise RuntimeError(f"runtime bench: a robot did not finish its episodes (see {server.log_path})")
    finally:
        server.kill()
    merged = {kind: [v for record in records for v in record[kind]] for kind in kinds}
    after_start = merged["boundary"] + merged["launch"] + merged["tracking"]
    return {"robots": robots, "plan_ahead_steps": plan_ahead, "episodes_per_robot": episodes,
            "episode_steps": steps,
            "round_trip": {"all_steps_after_start": _percentiles(after_start),
                           "boundary_steps": _percentiles(merged["boundary"]),
                           **({"plan_launch_steps": _percentiles(merged["launch"])} if plan_ahead else {}),
                           "tracking_only_steps": _percentiles(merged["tracking"]),
                           "episode_start_identification": _percentiles(merged["starts"])},
            "server_side": {"server": _percentiles(merged["server_ms"]),
                            "perception": _percentiles(merged["perception_ms"]),
                            "policy_at_boundary": _percentiles(merged["policy_ms"])}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cpus", default="", help="taskset CPU list for the server, e.g. 0,1")
    parser.add_argument("--robots", type=int, default=ROBOTS, help="robots of the target row")
    parser.add_argument("--plan-ahead", type=int, default=PLAN_AHEAD,
                        help="policy.control.plan_ahead_steps of the target row's bundle")
    parser.add_argument("--episodes", type=int, default=EPISODES, help="episodes per robot and row")
    parser.add_argument("--steps", type=int, default=EPISODE_STEPS, help="control steps per episode")
    args = parser.parse_args()
    from tests.deploy.bundle_data import make_bundle

    params = load_params(REPO / "params.yaml")
    policy = DiffusionPolicyConfig()
    encoder = model_config(params.encoder)
    identify = params.demos.identify_cloud
    work = Path(tempfile.mkdtemp(prefix="bench_runtime."))
    try:
        def bundle(seed: int, plan_ahead: int) -> Path:
            return make_bundle(work / f"{seed}_{plan_ahead}", seed=seed, policy_config=policy,
                               encoder_config=encoder, identify_cloud=identify, scale=SCALE,
                               safety={"plan_ahead_steps": plan_ahead})

        reference_bundle = bundle(0, 0)
        bundle_bytes = sum(p.stat().st_size for p in reference_bundle.rglob("*") if p.is_file())
        start = time.perf_counter()
        push(LocalTarget(work / "deployed"), reference_bundle)
        local_push_s = time.perf_counter() - start
        ahead_bundle = bundle(0, args.plan_ahead)
        rows = {"reference_1_robot_synchronous": serve_robots(
                    reference_bundle, work, 1, args.episodes, args.steps, policy.n_action_steps, 0, args.cpus),
                f"1_robot_plan_ahead_{args.plan_ahead}": serve_robots(
                    ahead_bundle, work, 1, args.episodes, args.steps, policy.n_action_steps, args.plan_ahead,
                    args.cpus),
                f"target_{args.robots}_robots_plan_ahead_{args.plan_ahead}": serve_robots(
                    ahead_bundle, work, args.robots, args.episodes, args.steps, policy.n_action_steps,
                    args.plan_ahead, args.cpus)}
        http_push_s = _http_push(work, bundle(1, 0), args.cpus)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    target = rows[f"target_{args.robots}_robots_plan_ahead_{args.plan_ahead}"]
    target_p99 = target["round_trip"]["all_steps_after_start"]["p99_ms"]
    result_doc = {
        "setup": {"policy": "DexKnot keypoints, DiT D=256 x 6, H=16, n_action_steps=8, DDIM-10",
                  "encoder": "default encoder.model architecture", "frames": "640x480 RGB-D",
                  "server_cpus": args.cpus or "all", "torch_threads": params.deploy.server.torch_threads,
                  "inference_threads": params.deploy.server.inference_threads,
                  "load_average_1m_at_end": round(os.getloadavg()[0], 2), "rate_hz": RATE_HZ},
        "rows": rows,
        "goal_p99_ms": GOAL_P99_MS,
        "goal": f"p99 of every step after the episode start <= {GOAL_P99_MS} ms with {args.robots} robots at "
                f"{RATE_HZ:g} Hz",
        "goal_met": target_p99 <= GOAL_P99_MS,
        "bundle": {"local_push_verify_activate_s": round(local_push_s, 3),
                   "http_push_verify_warmup_activate_s": round(http_push_s, 3),
                   "bundle_bytes": bundle_bytes},
    }
    print(write_result("runtime", result_doc))


def _http_push(work: Path, bundle: Path, cpus: str) -> float:
    """Seconds of ``PUT /deploy`` (upload, sha256, build, warm-up, switch) of ``bundle`` to a running runtime."""
    from tests.runtime.server_process import TOKEN, ServerProcess

    deployed = work / "deployed"
    server = ServerProcess(deployed, work / "server_push.log", prefix=("taskset", "-c", cpus) if cpus else ())
    try:
        server.wait_ready()
        os.environ["DEXKNOT_DEPLOY_TOKEN"] = TOKEN
        start = time.perf_counter()
        result = HttpTarget(server.deploy_url).push(bundle, timeout_s=600)
        seconds = time.perf_counter() - start
        if result.active_version != server.health()["bundle_version"]:
            raise RuntimeError("runtime bench: the pushed bundle is not the active one")
        return seconds
    finally:
        server.kill()


if __name__ == "__main__":
    main()
