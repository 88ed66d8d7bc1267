"""Small synthetic demonstration episodes, written through the project's own HDF5 writer.

The scene: a head camera 0.75 m above a plain table (looking straight down), and a textured
"bag" blob 10 cm above the table that slides by ``SHIFT_PX`` pixels per step, so the
blob's points move by a known base-frame distance. Ground-truth keypoints are ten points
of the blob, moving with it.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from dexknot.config.perception import CloudParams
from dexknot.config.policy import DemosParams
from dexknot.core.camera import Intrinsics
from dexknot.core.joints import JOINT_LIMITS, N_JOINTS
from dexknot.correspondence.identification import ReferenceObservation
from dexknot.correspondence.bundle import REFERENCE_FILE, WEIGHTS_FILE, TrainingCloud, save_bundle
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder
from dexknot.correspondence.track_pairs import subsample_index
from dexknot.io.demo_episode import DemoEpisode, DemoEpisodeMeta, write_demo_episode
from dexknot.perception.geometry import build_cloud

WIDTH, HEIGHT, FOCAL = 64, 48, 60.0
TABLE_MM, BLOB_MM = 750, 650
SHIFT_PX = 1
CONSTANT_JOINT = 12  # left hand little finger: never moves in the test demonstrations
# Camera 1.5 m above the base origin's table point, optical axis down: x_cam = -y_base, y_cam = -x_base.
CAMERA_TO_BASE = np.array([[0.0, -1.0, 0.0, 0.6], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.5], [0, 0, 0, 1]])
INTRINSICS = Intrinsics(fx=FOCAL, fy=FOCAL, cx=WIDTH / 2, cy=HEIGHT / 2, width=WIDTH, height=HEIGHT)
SMALL_IDENTIFY_CLOUD = CloudParams(n_points=128, workspace_min=[0.15, -0.6, 0.755], workspace_max=[1.05, 0.6, 1.5],
                                   max_points_before_filter=512, min_points=64)
SMALL_POLICY_CLOUD = replace(SMALL_IDENTIFY_CLOUD, n_points=32, min_points=16)
# The test encoder's training clouds: SMALL_IDENTIFY_CLOUD's points, 96 of them drawn uniformly.
SMALL_TRAINING_CLOUD = TrainingCloud(replace(SMALL_IDENTIFY_CLOUD, workspace_min=[0.15, -0.6, 0.74]), n_points=96)
TINY_ENCODER = PointNet2Config(feature_dim=16, sa_npoints=(64, 16), sa_radii=(0.2, 0.4), sa_nsamples=(16, 16),
                               sa_mlps=((16, 16), (32, 32)), fp_mlps=((32,), (32,)), head_hidden=32)


def base_metres_per_px(depth_mm: float = BLOB_MM) -> float:
    """Base-frame distance (m) of one pixel of blob motion."""
    return depth_mm / 1000.0 / FOCAL


def _texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    noise = rng.integers(0, 256, size=(height, width, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 1.2) * 2.5 - 190, 0, 255).astype(np.uint8)


def _blob_mask(shift: int) -> np.ndarray:
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    return ((u - 26 - shift) / 13.0) ** 2 + ((v - HEIGHT / 2) / 10.0) ** 2 <= 1.0


def _to_base(u: np.ndarray, v: np.ndarray, depth_m: float) -> np.ndarray:
    cam = np.stack([(u - INTRINSICS.cx) * depth_m / FOCAL, (v - INTRINSICS.cy) * depth_m / FOCAL,
                    np.full(len(u), depth_m)], axis=1)
    return cam @ CAMERA_TO_BASE[:3, :3].T + CAMERA_TO_BASE[:3, 3]


def make_episode(n_steps: int, seed: int, deformation: str = "VC") -> DemoEpisode:
    """One episode: textured blob sliding right on a textured table, random joints within limits."""
    rng = np.random.default_rng(seed)
    # A plain table: only the blob carries texture, so tracked blob points cannot stick to the table.
    table = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
    blob = _texture(rng, HEIGHT, WIDTH + SHIFT_PX * n_steps)
    rgb = np.empty((n_steps, HEIGHT, WIDTH, 3), np.uint8)
    depth = np.full((n_steps, HEIGHT, WIDTH), TABLE_MM, np.uint16)
    key_u = 26 + np.array([-9, -6, -3, 0, 3, 6, 9, -4, 0, 4], np.float64)
    key_v = HEIGHT / 2 + np.array([0, -3, 3, 0, -3, 3, 0, 5, -5, 5], np.float64)
    truth = np.empty((n_steps, 10, 3))
    for t in range(n_steps):
        shift = SHIFT_PX * t
        mask = _blob_mask(shift)
        moved = blob[:, SHIFT_PX * n_steps - shift: SHIFT_PX * n_steps - shift + WIDTH]
        rgb[t] = np.where(mask[..., None], moved, table)
        depth[t][mask] = BLOB_MM
        truth[t] = _to_base(key_u + shift, key_v, BLOB_MM / 1000.0)
    low, high = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    qpos = low + (high - low) * np.clip(0.5 + np.cumsum(rng.normal(0, 0.02, (n_steps + 1, N_JOINTS)), 0), 0.1, 0.9)
    qpos[:, CONSTANT_JOINT] = 0.3
    meta = DemoEpisodeMeta(bag_id="bag01", deformation=deformation, success=True, fps=10.0, intrinsics=INTRINSICS,
                           depth_scale=0.001, camera_to_base=CAMERA_TO_BASE, source="test")
    return DemoEpisode(meta=meta, qpos=qpos[:-1], action=qpos[1:], head_rgb=rgb, head_depth=depth,
                       timestamps=np.arange(n_steps) / meta.fps, keypoints_3d_gt=truth)


def write_episodes(folder: Path, n_episodes: int = 3, n_steps: int = 6) -> list[Path]:
    """``episode_000.hdf5`` ... in ``folder``, alternating VC and HC."""
    return [write_demo_episode(folder / f"episode_{i:03d}.hdf5", make_episode(n_steps, seed=i,
                                                                             deformation=("VC", "HC")[i % 2]))
            for i in range(n_episodes)]


def write_encoder(folder: Path, episode: DemoEpisode,
                  training_cloud: TrainingCloud | None = None) -> tuple[Path, Path]:
    """A freshly initialised (untrained) encoder and a reference observation on ``episode``'s frame 0,
    as an encoder bundle folder (the train_encoder stage's save path) recorded as trained on
    ``training_cloud`` (default :data:`SMALL_TRAINING_CLOUD`; its ``n_points`` must be 96).

    Returns the paths of its weights and reference files.
    """
    torch.manual_seed(0)
    encoder = PointNet2Encoder(TINY_ENCODER).eval()
    cloud = build_cloud(episode.head_depth[0], None, INTRINSICS, 0.001, CAMERA_TO_BASE, SMALL_IDENTIFY_CLOUD,
                        np.random.default_rng(0))
    kept = subsample_index(len(cloud.points), SMALL_TRAINING_CLOUD.n_points, np.random.default_rng(0),
                           np.arange(0, 100, 10))
    reference = ReferenceObservation.from_encoder(encoder, cloud.points[kept],
                                                  np.searchsorted(kept, np.arange(0, 100, 10)))
    save_bundle(folder, encoder, reference, {"encoder": {}, "reference": {}, "training": {}},
                training_cloud=training_cloud or SMALL_TRAINING_CLOUD)
    return folder / WEIGHTS_FILE, folder / REFERENCE_FILE


def demos_params(root: Path, **overrides) -> DemosParams:
    """Demos params for the small scene: demos in ``root/demos``, encoder files in ``root/encoder``."""
    values = {"demos_dir": str(root / "demos"), "encoder_checkpoint": str(root / "encoder" / "encoder.safetensors"),
              "reference": str(root / "encoder" / "reference.npz"), "identify_cloud": SMALL_IDENTIFY_CLOUD,
              "policy_cloud": SMALL_POLICY_CLOUD, "image_size": [24, 32], "val_fraction": 0.34, "workers": 1,
              "chunk_steps": 4, "out_dir": str(root / "out"), "report": str(root / "reports" / "demos.json"),
              "figures_dir": str(root / "figures"), "metrics": str(root / "metrics.json")}
    return DemosParams(**{**values, **overrides})
