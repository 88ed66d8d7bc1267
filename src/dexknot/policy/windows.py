"""Training windows over the demo replay store (observation history + action chunk).

A window starting at step ``t`` of an episode holds the observations of steps
``t - n_obs_steps + 1 .. t`` (the first step repeated before the episode start) and the
actions of steps ``t .. t + horizon - 1`` (the last action held after the episode end), so
chunk[0] is the action at the step the policy observes, as the receding-horizon
controller executes it. As in diffusion_policy's sequence sampler, windows start at
``0 .. T - horizon + n_action_steps - 1`` (at least one per episode): a chunk runs past the
end by at most ``n_action_steps - 1`` padded actions.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from dexknot.io.demo_store import DemoStore
from dexknot.policy.diffusion_policy import VALIDITY_FIELD

# policy observation field -> store field
STORE_FIELD = {"keypoints": "keypoints", "pointcloud": "pointcloud", "image": "image"}


def window_indices(episode_ends: np.ndarray, episodes: Sequence[int], n_obs_steps: int, horizon: int,
                   n_action_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Store step indices of every window of the given episodes.

    Returns ``obs_index`` (W, n_obs_steps) and ``action_index`` (W, horizon) int64.
    """
    obs, act = [], []
    for episode in episodes:
        start = int(episode_ends[episode - 1]) if episode > 0 else 0
        end = int(episode_ends[episode])
        length = end - start
        n_windows = max(1, length - horizon + n_action_steps)
        steps = np.arange(min(n_windows, length))[:, None]
        obs.append(start + np.clip(steps + np.arange(-n_obs_steps + 1, 1), 0, length - 1))
        act.append(start + np.clip(steps + np.arange(horizon), 0, length - 1))
    if not obs:
        return np.zeros((0, n_obs_steps), np.int64), np.zeros((0, horizon), np.int64)
    return np.concatenate(obs).astype(np.int64), np.concatenate(act).astype(np.int64)


class WindowDataset(Dataset):
    """Windows of the policy's fields, read into memory once.

    Item: ``{"obs": {"state": (T_obs, 26) float32, <obs_type>: (T_obs, ...)}, "action": (H, 26) float32}``;
    images are (T_obs, 3, h, w) uint8 (the policy normalises 0..255), clouds and keypoints
    float32 metres. Keypoint windows also hold ``keypoints_valid`` (T_obs, 10) float32 0/1, the
    store's ``keypoints_valid`` flags, as :func:`dexknot.policy.closed_loop_inputs.policy_field`
    gives them in closed loop (a policy without ``keypoint_validity`` ignores the field).
    """

    def __init__(self, store: DemoStore, episodes: Sequence[int], obs_type: str, n_obs_steps: int, horizon: int,
                 n_action_steps: int) -> None:
        self.obs_type = obs_type
        self.obs_index, self.action_index = window_indices(store.episode_ends, episodes, n_obs_steps, horizon,
                                                           n_action_steps)
        needed = np.unique(np.concatenate([self.obs_index.ravel(), self.action_index.ravel()]))
        # Map store steps to rows of the in-memory copy, so only the used episodes are read.
        lookup = np.full(store.n_steps, -1, np.int64)
        lookup[needed] = np.arange(len(needed))
        self.obs_rows, self.action_rows = lookup[self.obs_index], lookup[self.action_index]
        self.state = torch.from_numpy(np.asarray(store.data["state"].get_orthogonal_selection((needed,)), np.float32))
        self.action = torch.from_numpy(np.asarray(store.data["action"].get_orthogonal_selection((needed,)),
                                                  np.float32))
        scene = np.asarray(store.data[STORE_FIELD[obs_type]].get_orthogonal_selection((needed,)))
        if obs_type == "image":
            scene = np.ascontiguousarray(scene.transpose(0, 3, 1, 2))
        self.scene = torch.from_numpy(scene)
        self.valid = None
        if obs_type == "keypoints":
            flags = np.asarray(store.data[VALIDITY_FIELD].get_orthogonal_selection((needed,)))
            self.valid = torch.from_numpy(flags.astype(np.float32))

    def __len__(self) -> int:
        return len(self.obs_rows)

    def __getitem__(self, index: int) -> dict[str, Any]:
        obs_rows = torch.from_numpy(self.obs_rows[index])
        action_rows = torch.from_numpy(self.action_rows[index])
        obs = {"state": self.state[obs_rows], self.obs_type: self.scene[obs_rows]}
        if self.valid is not None:
            obs[VALIDITY_FIELD] = self.valid[obs_rows]
        return {"obs": obs, "action": self.action[action_rows]}
