"""Keypoint error, stale share and per-step cost of track (+ guard) along seeded expert episodes.

Usage: ``python scripts/measure_guard.py DEMOS_DIR OUT.json [variant ...]`` (variants: no_guard,
guard_checks_only, guard_reidentify; default all), on expert episodes with ground truth
(``dexknot.sim.expert_demos``), one torch and OpenCV thread.

Without a trained encoder at hand it uses an untrained default encoder (``PointNet2Config()``)
whose reference is frame 0 of the same episode (the ground-truth keypoints attached to the
frame-0 identification cloud): the first frame is identified through the real path at the
cloud's discretisation error, and later re-identifications use untrained features (a lower
bound on a trained encoder's). Timings exclude the first step; re-identification steps apart.
"""
import json
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from dexknot.config import RobotParams
from dexknot.config.encoder import EncoderParams
from dexknot.config.perception import KeypointGuardParams, KeypointParams, TrackerParams
from dexknot.config.policy import DemosParams
from dexknot.correspondence.bundle import EncoderBundle, TrainingCloud
from dexknot.correspondence.identification import ReferenceObservation
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder
from dexknot.io.atomic import atomic_write_json
from dexknot.io.demo_episode import DemoEpisodeFile
from dexknot.perception.identification_cloud import identification_cloud
from dexknot.perception.online_keypoints import Camera, KeypointSettings, OnlineKeypoints
from dexknot.policy.demo_preprocess import identify_rng

log = logging.getLogger("measure_guard")
torch.set_num_threads(1)
cv2.setNumThreads(1)

logging.basicConfig(level=logging.INFO, format="%(message)s")
demos, enc = DemosParams(), EncoderParams()
record = TrainingCloud(replace(demos.identify_cloud, workspace_min=[0.15, -0.6, 0.74]), enc.model.n_points)
variants = {"no_guard": KeypointGuardParams(enabled=False),
            "guard_checks_only": KeypointGuardParams(enabled=True, reidentify_every=10**6),
            "guard_reidentify": KeypointGuardParams()}
only = sys.argv[3:] or list(variants)
results = {}
for name in only:
    guard = variants[name]
    errors, valid_all, first, step_ms, reid_ms = [], [], [], [], []
    for path in sorted(Path(sys.argv[1]).glob("*.hdf5")):
        with DemoEpisodeFile(path) as ep:
            meta, n = ep.meta, ep.n_steps
            cam = Camera(meta.intrinsics, meta.depth_scale, np.asarray(meta.camera_to_base, float))
            settings = KeypointSettings("track", demos.identify_cloud, TrackerParams(), KeypointParams(),
                                        enc.similarity_threshold, RobotParams(), demos.robot_self_filter_margin_m,
                                        demos.identify_min_component_px, guard)
            torch.manual_seed(0)
            encoder = PointNet2Encoder(PointNet2Config()).eval()
            # Reference: frame 0's identification cloud (as OnlineKeypoints builds it) with GT attached.
            placeholder = ReferenceObservation(np.zeros((record.n_points, 3), np.float32), np.zeros(10, np.int64),
                                               np.zeros((10, 512), np.float32))
            probe = OnlineKeypoints(EncoderBundle(encoder, placeholder, record, {}), cam, settings)
            rgb0, depth0 = ep.rgb(0), ep.depth(0)
            cloud = identification_cloud(record, depth0, probe.identification_mask(depth0, ep.qpos[0]), cam.intrinsics,
                                         cam.depth_scale, cam.camera_to_base, identify_rng(0, path.stem, 0),
                                         demos.identify_cloud.workspace_min, demos.identify_cloud.workspace_max)
            gt = ep.keypoints_3d_gt
            idx = np.linalg.norm(cloud.points[None] - gt[0][:, None], axis=-1).argmin(axis=1)
            reference = ReferenceObservation.from_encoder(encoder, cloud.points, idx)
            online = OnlineKeypoints(EncoderBundle(encoder, reference, record, {}), cam, settings)
            for t in range(n):
                rgb, depth = ep.rgb(t), ep.depth(t)
                before = online.n_reidentifications
                start = time.perf_counter()
                found = online.step(rgb, depth, identify_rng(0, path.stem, t), ep.qpos[t])
                ms = 1e3 * (time.perf_counter() - start)
                if t > 0:
                    (reid_ms if online.n_reidentifications > before else step_ms).append(ms)
                e = np.linalg.norm(found.positions - gt[t], axis=1)
                errors.append(e)
                valid_all.append(found.valid)
                if t == 0:
                    first.append(e.mean())
    errors, valid_all = np.concatenate(errors), np.concatenate(valid_all)
    stale = ~valid_all
    results[name] = {
        "first_frame_mean_cm": round(100 * float(np.mean(first)), 2),
        "mean_cm": round(100 * float(errors.mean()), 2), "median_cm": round(100 * float(np.median(errors)), 2),
        "within_2cm": round(float((errors <= 0.02).mean()), 3),
        "within_5cm": round(float((errors <= 0.05).mean()), 3),
        "stale_share": round(float(stale.mean()), 3),
        "valid_median_cm": round(100 * float(np.median(errors[valid_all])), 2),
        "stale_median_cm": round(100 * float(np.median(errors[stale])), 2) if stale.any() else None,
        "track_guard_ms_median": round(float(np.median(step_ms)), 2) if step_ms else None,
        "reidentify_step_ms_median": round(float(np.median(reid_ms)), 1) if reid_ms else None,
        "reidentify_steps": len(reid_ms), "steps": len(errors) // 10}
    log.info("%s %s", name, json.dumps(results[name]))
atomic_write_json(sys.argv[2], results)
