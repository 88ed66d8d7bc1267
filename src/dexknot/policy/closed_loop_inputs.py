"""One closed-loop policy step's inputs, the same in the in-process evaluation and in the robot runtime.

Both sides (:class:`dexknot.evaluation.closed_loop.PolicyCommander` and
:class:`dexknot.runtime.session.PolicySession`) build the policy's observation of a step with
:func:`policy_field` and draw every random number of an episode from one integer
``episode_seed``: the diffusion sampler's generator (:func:`diffusion_generator`) and, per
step, the small-cloud fills of the identification and the DP3 cloud (:func:`perception_rng`).
So an episode with the same start state and the same ``episode_seed`` gives the same actions
in process and through the runtime (the robot client sends the seed on the episode-start frame).
:func:`limit_actions` is the runtime's safety filter, here so the evaluation can apply it too.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from dexknot.config.perception import CloudParams
from dexknot.perception.geometry import build_cloud
from dexknot.perception.online_keypoints import Camera, OnlineKeypoints
from dexknot.policy.diffusion_policy import VALIDITY_FIELD

KEYPOINT_PURPOSE, CLOUD_PURPOSE = 0, 1  # SeedSequence keys: the two clouds draw independent fills


def diffusion_generator(episode_seed: int) -> torch.Generator:
    """The CPU generator of the episode's DDIM noise."""
    return torch.Generator().manual_seed(int(episode_seed))


def perception_rng(episode_seed: int, step: int, purpose: int) -> np.random.Generator:
    """The generator of one step's small-cloud fill (``purpose``: KEYPOINT_PURPOSE or CLOUD_PURPOSE)."""
    return np.random.default_rng(np.random.SeedSequence([int(episode_seed), int(step), int(purpose)]))


def policy_field(obs_type: str | None, state: np.ndarray, rgb: np.ndarray | None, depth: np.ndarray | None,
                 camera: Camera | None, keypoints: OnlineKeypoints | None, policy_cloud: CloudParams | None,
                 image_size: tuple[int, int] | None, episode_seed: int, step: int) -> dict[str, np.ndarray]:
    """The controller's observation of one step: ``state`` (26,) float32 rad and the policy's field.

    ``keypoints`` (10, 3) float32 metres base frame from the online provider (``obs_type``
    keypoints) with ``keypoints_valid`` (10,) float32, 1 where the keypoint was found this step
    and 0 where it holds its last value (as the demos store's ``keypoints_valid``; a policy with
    ``keypoint_validity`` reads it, others ignore it), ``pointcloud`` (n, 3) float32 metres base frame (pointcloud, ``policy_cloud``
    settings) or ``image`` (3, h, w) uint8, area-resized to ``image_size`` (h, w) (image);
    nothing else for ``obs_type`` None. Raises ``KeypointPerceptionError`` (first keypoint step
    without an identification cloud).
    """
    field = {"state": np.asarray(state).astype(np.float32)}
    if obs_type == "keypoints":
        found = keypoints.step(rgb, depth, perception_rng(episode_seed, step, KEYPOINT_PURPOSE), state)
        field["keypoints"] = found.positions.astype(np.float32)
        field[VALIDITY_FIELD] = found.valid.astype(np.float32)
    elif obs_type == "pointcloud":
        cloud = build_cloud(depth, None, camera.intrinsics, camera.depth_scale, camera.camera_to_base, policy_cloud,
                            perception_rng(episode_seed, step, CLOUD_PURPOSE))
        field["pointcloud"] = cloud.points.astype(np.float32)
    elif obs_type is not None:
        height, width = image_size
        field["image"] = np.ascontiguousarray(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
                                              .transpose(2, 0, 1))
    return field


def limit_actions(actions: np.ndarray, state: np.ndarray, limits: np.ndarray, max_step: float) -> np.ndarray:
    """``(n, A)`` actions within ``limits`` ``(A, 2)`` and within ``max_step`` rad of the previous row
    (row 0 of ``state``); float32."""
    out = np.empty_like(actions, dtype=np.float64)
    previous = np.clip(np.asarray(state, np.float64), limits[:, 0], limits[:, 1])
    for i, row in enumerate(np.clip(actions, limits[:, 0], limits[:, 1])):
        previous = np.clip(row, previous - max_step, previous + max_step)
        out[i] = previous
    return out.astype(np.float32)
