"""Benchmark of synth: frames per second per core (physics + RGB-D + segmentation at 640x480).

Run as ``python bench/bench_synth.py [--params params.yaml] [--videos N]``; writes reports/bench/synth.json.
Measures, on one core: (1) whole videos through ``simulate_video`` (physics, two render
passes, labels, depth noise, ground truth; no file writing), (2) the parts alone: physics
steps per second and milliseconds per rendered frame; and (3) ``run_synth`` end to end
(with PNG writing) on all cores. The goal (DESIGN.md) is >= 20 frames/s per core.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from common import write_result  # noqa: E402

from dexknot.config import load_params  # noqa: E402
from dexknot.sim.bag_model import build_world_spec  # noqa: E402
from dexknot.sim.camera import HeadCamera  # noqa: E402
from dexknot.sim.catalog import load_catalog  # noqa: E402
from dexknot.sim.deformation import handle_curves, sample_deformation  # noqa: E402
from dexknot.sim.manual_video import sample_pose  # noqa: E402
from dexknot.sim.synth import run_synth, simulate_with_retries  # noqa: E402

GOAL_FPS_PER_CORE = 20.0


def parts(params, bag, label: str, n: int = 300) -> dict:
    rng = np.random.default_rng(0)
    sample = sample_deformation(params.deformation, label, rng)
    curves = handle_curves(bag, sample, params.physics.n_segments, params.physics.rim_clearance)
    spec = build_world_spec(bag, curves, sample.section, sample_pose(params, rng), params.physics, params.world,
                            params.hand, params.width, params.height)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    t = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(model, data)
    steps_per_s = n / (time.perf_counter() - t)
    camera = HeadCamera(model, "head", params.world.zfar)
    camera.render(data)
    t = time.perf_counter()
    for _ in range(20):
        camera.render(data)
    render_ms = (time.perf_counter() - t) / 20 * 1000
    camera.close()
    return {"steps_per_second": steps_per_s, "render_ms_per_frame": render_ms}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--videos", type=int, default=5, help="videos for the single-core measurement")
    args = parser.parse_args(argv)
    params = load_params(args.params).synth
    catalog = load_catalog(params.catalog)
    bag_ids = list(params.bags) or list(catalog.bag_ids(params.bag_set))
    labels = list(params.deformations)
    steps_per_frame = max(1, int(round(1.0 / (params.fps * params.physics.timestep))))
    part_results = {label: parts(params, catalog.bags[bag_ids[0]], label) for label in labels}

    frames = 0
    t = time.perf_counter()
    for i in range(args.videos):
        bag = catalog.bags[bag_ids[i % len(bag_ids)]]
        label = labels[i % len(labels)]
        result, _ = simulate_with_retries(bag, label, params, 0, f"bench_{i}", params.markers)
        frames += len(result.rgb)
    single = frames / (time.perf_counter() - t)

    small = dataclasses.replace(params, bags=bag_ids[:2])
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_synth(small, Path(tmp), seed=0, progress=False)
    timing = summary["timing"]
    report = {
        "goal_frames_per_second_per_core": GOAL_FPS_PER_CORE,
        "frames_per_second_per_core": single,
        "meets_goal": bool(single >= GOAL_FPS_PER_CORE),
        "resolution": [params.width, params.height],
        "fps": params.fps,
        "physics_steps_per_frame": steps_per_frame,
        "frames_per_video": params.frames_per_video,
        "parts_by_deformation": part_results,
        "end_to_end_with_writing": {
            "videos": summary["n_videos"], "frames": summary["n_frames"], "workers": timing["workers"],
            "wall_seconds": timing["wall_seconds"], "frames_per_second": timing["frames_per_second"],
            "frames_per_second_per_worker": timing["frames_per_second_per_worker"]},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0],
                    "mujoco": mujoco.__version__, "gl": os.environ.get("MUJOCO_GL")},
    }
    print(write_result("synth", report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
