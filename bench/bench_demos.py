"""Benchmark of the scripted expert: seconds per episode (expert.steps) with and without head RGB-D rendering.

Run as ``python bench/bench_demos.py [--params params.yaml] [--episodes 2]``; writes
``reports/bench/demos.json``. One core: physics (50 substeps per 10 Hz control step with
finger-rope contact), IK of both arms, the staged knot check, and (when rendering) two GL
passes and depth noise per step. Also reports the parts: physics steps per second and IK
milliseconds per solve.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from common import write_result  # noqa: E402

from dexknot.config import load_params  # noqa: E402
from dexknot.core.joints import joint_slice  # noqa: E402
from dexknot.sim.catalog import load_catalog  # noqa: E402
from dexknot.sim.episode import run_expert_episode  # noqa: E402
from dexknot.sim.robot_world import build_robot_world  # noqa: E402


def parts(params, bag) -> dict:
    world = build_robot_world(bag, "VC", params.synth, params.robot, params.knot, np.random.default_rng(0))
    m, d = world.model, world.data
    t = time.perf_counter()
    for _ in range(2000):
        mujoco.mj_step(m, d)
    steps_per_second = 2000 / (time.perf_counter() - t)
    ik = world.ik["right"]
    q0 = world.robot.qpos(d)[joint_slice("right", "arm")]
    target = d.site("right_pinch").xpos + np.array([0.08, 0.1, -0.05])
    t = time.perf_counter()
    results = [ik.solve(target, None, q0, d.qpos) for _ in range(50)]
    ik_ms = (time.perf_counter() - t) / 50 * 1000
    return {"physics_steps_per_second_robot_idle": round(steps_per_second, 1), "ik_ms_per_solve": round(ik_ms, 3),
            "ik_iterations": results[0].iterations, "ik_error_m": results[0].position_error}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args(argv)
    params = load_params(args.params)
    catalog = load_catalog(params.synth.catalog)
    bag = catalog.bags[catalog.bag_ids(params.expert.bag_set)[0]]
    out = {"bag": bag.bag_id, "steps": params.expert.steps, "width": params.synth.width,
           "height": params.synth.height, "parts": parts(params, bag)}
    for render in (True, False):
        seconds, successes = [], 0
        for k in range(args.episodes):
            t = time.perf_counter()
            result = run_expert_episode(bag, "VC", params.synth, params.expert, params.robot, params.knot,
                                        np.random.SeedSequence([k, 1]), render=render)
            seconds.append(time.perf_counter() - t)
            successes += bool(result.episode.meta.success)
        out["rendered" if render else "physics_only"] = {
            "episodes": args.episodes, "seconds_per_episode": round(float(np.mean(seconds)), 2),
            "control_steps_per_second": round(params.expert.steps / float(np.mean(seconds)), 2),
            "successes": successes}
    path = write_result("demos", out)
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
