"""Perception speed at 640x480: ms/frame for LK tracking of 10 points (with depth and mask
checks), bag cloud construction to 4096 points, and classical mask propagation; frames/s of
the whole ``track`` stage's work (segment, track, clouds, 3-D keypoints, store, quality) on
simulated videos, with one worker and with all cores; and, on rendered frames of the simulated
robot reaching over a bag, the online keypoints' costs on one thread: the robot self-filter's
mask (every pixel, and the default stride), one re-identification (mask, identification cloud,
encoder, match) at 1024 and 4096 points, and a control step of track + guard without one (with and without
the guard's robot checks: the hand motion prior and the robot occlusion test).
Goals (issues 4, 19): tracking <= 3 ms/frame, cloud <= 25 ms/frame, track + guard <= 15 ms a
step. Writes reports/bench/perception.json. Usage: python bench/bench_perception.py [--robot-frames N]

The knobs are the params.yaml schema defaults (track.tracker.lk, track.cloud,
track.segmentation.classical); the synthetic scene is a textured bag 5 cm above a tilted table.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cv2  # noqa: E402
import fpsample  # noqa: E402
import numpy as np  # noqa: E402
from common import write_result  # noqa: E402

from dexknot.config import SynthParams, TrackParams  # noqa: E402
from dexknot.config.perception import CloudParams  # noqa: E402
from dexknot.core.camera import Intrinsics  # noqa: E402
from dexknot.io.ingest import discover_recordings, ingest_recordings  # noqa: E402
from dexknot.perception.geometry import build_cloud  # noqa: E402
from dexknot.perception.point_tracking import LKTrackerParams, LucasKanadeTracker  # noqa: E402
from dexknot.perception.segmentation import ClassicalSegmenterParams, SegmentationPrompt, classical_segmenter  # noqa: E402
from dexknot.perception.video_tracks import track_videos  # noqa: E402
from dexknot.sim.synth import run_synth  # noqa: E402

H, W = 480, 640
N_FRAMES = 60
SCALE = 0.001
K = Intrinsics(615.0, 615.0, 319.5, 239.5, W, H)
# The shipped params.yaml defaults (schema defaults); only the workspace box is the bench
# scene's (a table at z = 0 under a camera 0.6 m above it), not the simulated world's.
LK = LKTrackerParams()
SEG = ClassicalSegmenterParams()
CLOUD = dataclasses.replace(CloudParams(), workspace_min=[-1.0, -1.0, -0.05], workspace_max=[1.0, 1.0, 1.0])
# The whole-stage run: default synth and track params on a few short simulated videos.
STAGE_BAGS, STAGE_DEFORMATIONS, STAGE_FRAMES = ["bag01", "bag04"], ["VC", "TF"], 20
REPO = Path(__file__).resolve().parents[1]


def camera_to_base(height_m: float, tilt_deg: float) -> np.ndarray:
    a = np.deg2rad(tilt_deg)
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = down @ tilt
    T[:3, 3] = [0.0, 0.0, height_m]
    return T


def texture(seed: int) -> np.ndarray:
    noise = np.random.default_rng(seed).random((H, W, 3)).astype(np.float32)
    img = cv2.GaussianBlur(noise, (0, 0), 1.5)
    return ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)


def scene(t: int, T: np.ndarray, table_tex: np.ndarray, bag_tex: np.ndarray):
    """rgb, depth (uint16 mm), bag mask of frame t: the bag slides 2 px/frame."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    z = (0.0 - T[2, 3]) / (rays @ T[2, :3])
    depth = np.rint(z / SCALE).astype(np.int32)
    mask = np.zeros((H, W), np.uint8)
    cv2.ellipse(mask, (300 + 2 * t, 240), (160, 110), 10, 0, 360, 1, -1)
    shifted = np.roll(bag_tex, 2 * t, axis=1)
    rgb = (0.35 * table_tex + 90).astype(np.uint8)
    rgb[mask == 1] = np.clip(shifted[mask == 1] * np.array([0.4, 0.2, 0.2]) + [150, 20, 40], 0, 255).astype(np.uint8)
    depth[mask == 1] -= 50
    return rgb, depth.astype(np.uint16), mask


def stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "mean_ms": float(a.mean())}


def track_stage_speed() -> dict[str, dict[str, float]]:
    """Frames/s of :func:`track_videos` (the ``track`` stage's work) with 1 worker and all cores."""
    synth = SynthParams(catalog=str(REPO / "configs" / "bags.yaml"), bags=STAGE_BAGS, deformations=STAGE_DEFORMATIONS,
                        frames_per_video=STAGE_FRAMES)
    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        run_synth(synth, root / "raw", seed=0, progress=False)
        ingest_recordings(discover_recordings(root / "raw" / "recordings"), root / "ingested", progress=False)
        paths = sorted((root / "ingested" / "videos").glob("*.zarr"))
        for label, workers in (("one_worker", 1), ("all_cores", os.cpu_count() or 1)):
            params = dataclasses.replace(TrackParams(), workers=workers, max_unusable_video_share=1.0)
            start = time.perf_counter()
            report = track_videos(paths, root / f"tracks_{label}", params, seed=0, progress=False)
            seconds = time.perf_counter() - start
            frames = report.stats()["frames"]
            out[label] = {"workers": workers, "videos": len(paths), "frames": frames, "seconds": round(seconds, 2),
                          "frames_per_second": round(frames / seconds, 2)}
    return out


def robot_scene_keypoints(n_frames: int) -> dict:
    """Online keypoint costs on ``n_frames`` rendered frames of the robot's right hand sweeping over a bag."""
    import mujoco
    import torch

    import dexknot.sim  # noqa: F401  (MUJOCO_GL before mujoco renders)
    from dexknot.config import KnotParams, RobotParams
    from dexknot.config.policy import DemosParams
    from dexknot.core.joints import joint_slice
    from dexknot.correspondence.bundle import EncoderBundle, TrainingCloud
    from dexknot.correspondence.identification import ReferenceObservation
    from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder
    from dexknot.perception.identification_cloud import identification_cloud
    from dexknot.perception.online_keypoints import Camera, KeypointSettings, OnlineKeypoints
    from dexknot.perception.self_filter import RobotSelfFilter
    from dexknot.robot.model import home_posture
    from dexknot.sim.camera import HeadCamera
    from dexknot.sim.camera import camera_to_base as head_to_base
    from dexknot.sim.catalog import load_catalog
    from dexknot.sim.robot_world import build_robot_world

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    synth, robot, demos, track = SynthParams(catalog=str(REPO / "configs" / "bags.yaml")), RobotParams(), \
        DemosParams(), TrackParams()
    world = build_robot_world(load_catalog(synth.catalog).bags["bag01"], "VC", synth, robot, KnotParams(),
                              np.random.default_rng(5))
    camera = HeadCamera(world.model, "head", synth.world.zfar)
    frames, start = [], home_posture(robot)
    pitch = joint_slice("right", "arm").start + 1
    try:
        for t in range(n_frames):  # the shoulder pitch brings the right hand over the bag and back
            state = start.copy()
            state[pitch] += 0.6 * np.sin(np.pi * t / max(n_frames - 1, 1))
            world.robot.set_qpos(world.data, state)
            mujoco.mj_forward(world.model, world.data)
            frame = camera.render(world.data, labels=False)
            frames.append((frame.rgb, np.round(frame.depth * 1000.0).astype(np.uint16), state))
        cam = Camera(camera.intrinsics, 0.001, head_to_base(world.data, "head"))
    finally:
        camera.close()
    box = demos.identify_cloud
    lo, hi = np.asarray(box.workspace_min), np.asarray(box.workspace_max)
    out: dict = {"frames": n_frames, "threads": 1}
    masks = {}
    for stride in (1, demos.robot_self_filter_stride_px):
        robot_filter = RobotSelfFilter(robot, demos.robot_self_filter_margin_m, stride)
        ms = []
        for _, depth, state in frames:
            t0 = time.perf_counter()
            robot_filter.background_mask(depth, cam.intrinsics, cam.depth_scale, cam.camera_to_base, state, lo, hi)
            ms.append((time.perf_counter() - t0) * 1e3)
        masks[stride] = stats(ms)
    out["self_filter_mask"] = {f"stride_{k}": v for k, v in masks.items()}

    def online(n_points: int, guard: bool, robot_checks: bool = True) -> OnlineKeypoints:
        record = TrainingCloud(track.cloud, n_points)
        torch.manual_seed(0)
        encoder = PointNet2Encoder(PointNet2Config()).eval()  # point-count agnostic: the record sets the count
        settings = KeypointSettings("track", box, track.tracker, track.keypoints, 0.0, robot,
                                    demos.robot_self_filter_margin_m, demos.identify_min_component_px,
                                    dataclasses.replace(demos.guard, enabled=guard) if robot_checks else
                                    dataclasses.replace(demos.guard, enabled=guard, occlusion_step_m=0.0,
                                                        hand_motion_sigma_m=0.0),
                                    demos.robot_self_filter_stride_px)
        rgb, depth, state = frames[0]
        probe = OnlineKeypoints(EncoderBundle(encoder, ReferenceObservation(
            np.zeros((n_points, 3), np.float32), np.zeros(10, np.int64), np.zeros((10, 512), np.float32)),
            record, {}), cam, settings)
        cloud = identification_cloud(record, depth, probe.identification_mask(depth, state), cam.intrinsics,
                                     cam.depth_scale, cam.camera_to_base, np.random.default_rng(0), lo, hi)
        reference = ReferenceObservation.from_encoder(encoder, cloud.points,
                                                      np.linspace(0, n_points - 1, 10).astype(np.int64))
        return OnlineKeypoints(EncoderBundle(encoder, reference, record, {}), cam, settings)

    for n_points in (1024, 4096):
        keypoints, ms = online(n_points, True), []
        for t, (rgb, depth, state) in enumerate(frames):
            t0 = time.perf_counter()
            keypoints.identify(rgb, depth, np.random.default_rng(t), state, keypoints.last, 0.1)
            ms.append((time.perf_counter() - t0) * 1e3)
        out[f"reidentification_{n_points}"] = stats(ms)
    # The guard without and with what it knows of the robot (hand motion prior, robot occlusion).
    variants = {"track_only": (False, True), "track_and_guard_without_robot_checks": (True, False),
                "track_and_guard": (True, True)}
    for name, (guard, robot_checks) in variants.items():
        keypoints, ms, reidentified = online(1024, guard, robot_checks), [], 0
        for t, (rgb, depth, state) in enumerate(frames):
            before = keypoints.n_reidentifications
            t0 = time.perf_counter()
            keypoints.step(rgb, depth, np.random.default_rng(t), state)
            if t > 0 and keypoints.n_reidentifications == before:
                ms.append((time.perf_counter() - t0) * 1e3)
            reidentified += keypoints.n_reidentifications - before
        out[name] = {**(stats(ms) if ms else {}), "goal_ms": 15.0, "steps_with_reidentification": reidentified}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot-frames", type=int, default=30, help="rendered robot frames (default 30)")
    args = parser.parse_args()
    T = camera_to_base(0.6, 20.0)
    table_tex, bag_tex = texture(0), texture(1)
    frames = [scene(t, T, table_tex, bag_tex) for t in range(N_FRAMES)]

    seg = classical_segmenter(SEG, K, SCALE)
    kps = np.stack([np.linspace(220, 380, 10), np.full(10, 240.0)], axis=1)
    masks = [seg.first_frame(frames[0][0], frames[0][1], SegmentationPrompt(points_xy=kps))]
    seg_ms = []
    for rgb, depth, _ in frames[1:]:
        t0 = time.perf_counter()
        masks.append(seg.propagate(rgb, depth))
        seg_ms.append((time.perf_counter() - t0) * 1e3)
    iou = [float((m.astype(bool) & g.astype(bool)).sum() / (m.astype(bool) | g.astype(bool)).sum())
           for m, (_, _, g) in zip(masks, frames)]

    tracker = LucasKanadeTracker(LK, SCALE)
    tracker.init(frames[0][0], kps, frames[0][1], masks[0])
    track_ms = []
    for (rgb, depth, _), m in zip(frames[1:], masks[1:]):
        t0 = time.perf_counter()
        pts, vis = tracker.step(rgb, depth, m)
        track_ms.append((time.perf_counter() - t0) * 1e3)
    gt_last = kps + [2.0 * (N_FRAMES - 1), 0.0]
    track_err = float(np.linalg.norm(pts - gt_last, axis=1).max())

    cloud_ms, n_masked = [], []
    rng = np.random.default_rng(0)
    for _, depth, m in frames:
        t0 = time.perf_counter()
        cloud = build_cloud(depth, m, K, SCALE, T, CLOUD, rng)
        cloud_ms.append((time.perf_counter() - t0) * 1e3)
        n_masked.append(cloud.counts["masked"])

    write_result("perception", {
        "image": [W, H],
        "frames": N_FRAMES,
        "tracking_10_points": {**stats(track_ms), "goal_ms": 3.0, "final_max_error_px": track_err,
                               "visible_share_last": float(vis.mean())},
        "cloud_4096": {**stats(cloud_ms), "goal_ms": 25.0, "masked_points_median": int(np.median(n_masked)),
                       "max_points_before_filter": CLOUD.max_points_before_filter},
        "segmentation_propagation": {**stats(seg_ms), "iou_min": float(min(iou))},
        "track_stage": track_stage_speed(),
        "robot_scene_keypoints": robot_scene_keypoints(args.robot_frames),
        "versions": {"opencv": cv2.__version__, "fpsample": getattr(fpsample, "__version__", "unknown")},
    })


if __name__ == "__main__":
    main()
