"""Real bundles for the deploy and runtime tests: freshly initialised models saved through the project's
own save paths (``save_policy``, ``encoder_bundle.save_bundle``), exported by ``export_bundle``, and
observations of the small demo scene of :mod:`tests.policy.demo_data`."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from dexknot.config import load_params
from dexknot.config.perception import CloudParams
from dexknot.core.joints import JOINT_LIMITS
from dexknot.correspondence.bundle import TrainingCloud, save_bundle
from dexknot.correspondence.identification import ReferenceObservation
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder
from dexknot.deploy.bundle import export_bundle
from dexknot.deploy.settings import runtime_settings
from dexknot.perception.geometry import build_cloud
from dexknot.policy.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from dexknot.training.checkpoint import save_policy
from tests.policy.demo_data import (CAMERA_TO_BASE, INTRINSICS, SMALL_IDENTIFY_CLOUD, TINY_ENCODER, make_episode)

REPO = Path(__file__).resolve().parents[2]
TINY_POLICY = DiffusionPolicyConfig(d_model=32, n_layers=2, n_heads=2, keypoint_hidden=(32,), state_hidden=(32,),
                                    keypoint_validity=True,
                                    horizon=8, n_action_steps=4, num_inference_steps=4)


def _policy(config: DiffusionPolicyConfig, seed: int) -> DiffusionPolicy:
    torch.manual_seed(seed)
    policy = DiffusionPolicy(config, JOINT_LIMITS)
    low, high = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    mid = (low + high) / 2
    policy.set_normalizer_stats({
        "action": {"min": mid - 0.3, "max": mid + 0.3}, "state": {"min": low, "max": high},
        "keypoints": {"min": np.full((10, 3), -1.0), "max": np.full((10, 3), 2.0)}})
    return policy


def _frames(episode: Any, scale: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB (T, H, W, 3), depth (T, H, W) and intrinsics (fx, fy, cx, cy) of the scene upscaled ``scale`` times."""
    def up(image: np.ndarray) -> np.ndarray:
        return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST) if scale > 1 else image

    rgb = np.stack([up(frame) for frame in episode.head_rgb])
    depth = np.stack([up(frame) for frame in episode.head_depth])
    intrinsics = scale * np.array([INTRINSICS.fx, INTRINSICS.fy, INTRINSICS.cx, INTRINSICS.cy])
    return rgb, depth, intrinsics


def make_bundle(root: Path, seed: int = 0, policy_config: DiffusionPolicyConfig = TINY_POLICY,
                safety: dict[str, Any] | None = None, encoder_config: PointNet2Config = TINY_ENCODER,
                identify_cloud: CloudParams = SMALL_IDENTIFY_CLOUD, scale: int = 1,
                reference_cloud: np.ndarray | None = None, guard: dict[str, Any] | None = None) -> Path:
    """Export a keypoint (DexKnot) bundle into ``root/bundle``; ``seed`` changes the weights (and the version);
    ``guard`` overrides fields of the runtime's keypoint guard (``demos.guard``).

    The reference observation is ``reference_cloud`` ((n, 3) metres, base frame) or else frame 0 of the small
    scene upscaled ``scale`` times (see :func:`observations`). The policy and encoder exports stay in
    ``root/policy_export`` and ``root/encoder``.
    """
    episode = make_episode(4, seed=0)
    save_policy(_policy(policy_config, seed), root / "policy_export", metadata={"method": "dexknot", "seed": seed})
    torch.manual_seed(seed)
    encoder = PointNet2Encoder(encoder_config).eval()
    if reference_cloud is None:
        _, depth, (fx, fy, cx, cy) = _frames(episode, scale)
        intrinsics = dataclasses.replace(INTRINSICS, fx=fx, fy=fy, cx=cx, cy=cy, width=depth.shape[2],
                                         height=depth.shape[1])
        reference_cloud = build_cloud(depth[0], None, intrinsics, 0.001, CAMERA_TO_BASE, identify_cloud,
                                      np.random.default_rng(0)).points
    reference = ReferenceObservation.from_encoder(encoder, reference_cloud, np.arange(0, 100, 10))
    # The encoder's training clouds are the runtime's identification clouds (no subsampling).
    save_bundle(root / "encoder", encoder, reference, {"encoder": {}, "reference": {}, "training": {}},
                training_cloud=TrainingCloud(identify_cloud, len(reference.cloud)))
    runtime = runtime_settings(load_params(REPO / "params.yaml"), "dexknot")
    runtime["identify_cloud"] = dataclasses.asdict(identify_cloud)
    runtime["safety"].update(safety or {})
    runtime["guard"].update(guard or {})
    export_bundle(root / "bundle", root / "policy_export", root / "encoder", runtime,
                  {"git_commit": None, "dvc_exp_name": None, "mlflow_run_ids": {}})
    return root / "bundle"


def observations(n_steps: int, seed: int = 0, scale: int = 1) -> list[dict[str, Any]]:
    """``n_steps`` protocol observations of one episode of the small scene (first one starts the episode),
    upscaled ``scale`` times (``scale=10``: 640 x 480, f = 600 px, like the head camera)."""
    episode = make_episode(n_steps, seed=seed)
    rgb, depth, intrinsics = _frames(episode, scale)
    return [{"state": episode.qpos[t].astype(np.float32), "episode_start": t == 0, "rgb": rgb[t],
             "depth": depth[t], "intrinsics": intrinsics, "depth_scale": 0.001,
             "camera_to_base": CAMERA_TO_BASE} for t in range(n_steps)]
