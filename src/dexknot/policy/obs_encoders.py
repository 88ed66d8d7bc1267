"""Observation encoders: the only part that differs between DexKnot, DP3 and DP.

Every encoder maps a normalised observation dict to conditioning tokens of shape
``(B, n_obs_steps * 2, d_model)``: per observation step one token for the scene
(keypoints, point cloud or image) followed by one token for the joint state, so
the action head (DiT cross-attention, or the U-Net's FiLM after flattening) is the
same for all three methods and the comparison is fair.

Inputs (already normalised by :class:`dexknot.policy.normalizer.PolicyNormalizer`):
- ``state``: ``(B, T_obs, state_dim)``.
- ``keypoints``: ``(B, T_obs, n_keypoints, 3)``; flattened to ``n_keypoints * 3``
  per step before its MLP, so each keypoint keeps its identity by position and all
  10 keypoints form one token, as in the paper's "two tokens".
- ``keypoints_valid``: ``(B, T_obs, n_keypoints)`` 0/1, not normalised; with ``validity`` the
  keypoint encoder appends it to each keypoint, ``(B, T_obs, n_keypoints, 4)``, so a stale
  keypoint (its last value held) is told apart from a tracked one.
- ``pointcloud``: ``(B, T_obs, N, 3)``, any N (512 or 1024 in DP3).
- ``image``: ``(B, T_obs, 3, H, W)`` in [-1, 1].
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, layer_norm: bool = False) -> nn.Sequential:
    """Linear layers with ReLU between them (and LayerNorm before each ReLU if asked); no activation at the end."""
    layers: list[nn.Module] = []
    prev = in_dim
    for width in hidden:
        layers.append(nn.Linear(prev, width))
        if layer_norm:
            layers.append(nn.LayerNorm(width))
        layers.append(nn.ReLU())
        prev = width
    layers.append(nn.Linear(prev, out_dim))
    return nn.Sequential(*layers)


def _check(obs: dict[str, torch.Tensor], key: str, ndim: int, tail: tuple[int | None, ...]) -> torch.Tensor:
    if key not in obs:
        raise KeyError(f"observation is missing field {key!r}; got {sorted(obs)}")
    x = obs[key]
    shape = tuple(x.shape)
    ok = x.ndim == ndim and all(t is None or t == s for t, s in zip(tail, shape[ndim - len(tail):], strict=True))
    if not ok:
        expected = "(B, T_obs, " + ", ".join("*" if t is None else str(t) for t in tail) + ")"
        raise ValueError(f"observation field {key!r}: shape {shape}, expected {expected}")
    return x


class ObsEncoder(nn.Module):
    """Base: a scene encoder (per step) plus a state MLP, giving two tokens per step."""

    obs_key: str = ""

    def __init__(self, state_dim: int, d_model: int, state_hidden: Sequence[int]) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.d_model = d_model
        self.state_mlp = mlp(state_dim, state_hidden, d_model)

    def encode_scene(self, x: torch.Tensor) -> torch.Tensor:
        """``(B * T_obs, *obs_shape)`` -> ``(B * T_obs, d_model)``."""
        raise NotImplementedError

    def check_scene(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised observation dict -> tokens ``(B, 2 * T_obs, d_model)`` ordered [scene_0, state_0, scene_1, ...]."""
        scene = self.check_scene(obs)
        state = _check(obs, "state", 3, (self.state_dim,))
        b, t = state.shape[:2]
        if scene.shape[:2] != (b, t):
            raise ValueError(f"observation fields {self.obs_key!r} and 'state' disagree on (B, T_obs): "
                             f"{tuple(scene.shape[:2])} vs {(b, t)}")
        scene_tokens = self.encode_scene(scene.flatten(0, 1)).view(b, t, self.d_model)
        state_tokens = self.state_mlp(state)
        return torch.stack([scene_tokens, state_tokens], dim=2).view(b, 2 * t, self.d_model)


class KeypointEncoder(ObsEncoder):
    """DexKnot: MLP over the flattened 10 x 3 keypoints (10 x 4 with ``validity``), MLP over the joint state."""

    obs_key = "keypoints"

    def __init__(self, n_keypoints: int = 10, state_dim: int = 26, d_model: int = 256,
                 hidden: Sequence[int] = (256, 256), state_hidden: Sequence[int] = (256,),
                 validity: bool = False) -> None:
        super().__init__(state_dim, d_model, state_hidden)
        self.n_keypoints = n_keypoints
        self.validity = validity
        self.keypoint_mlp = mlp(n_keypoints * (4 if validity else 3), hidden, d_model)

    def check_scene(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``(B, T_obs, n_keypoints, 3)`` positions, or ``(..., 4)`` with the validity flag appended."""
        positions = _check(obs, "keypoints", 4, (self.n_keypoints, 3))
        if not self.validity:
            return positions
        valid = _check(obs, "keypoints_valid", 3, (self.n_keypoints,))
        if valid.shape[:2] != positions.shape[:2]:
            raise ValueError(f"observation fields 'keypoints_valid' and 'keypoints' disagree on (B, T_obs): "
                             f"{tuple(valid.shape[:2])} vs {tuple(positions.shape[:2])}")
        return torch.cat([positions, valid.to(positions.dtype)[..., None]], dim=-1)

    def encode_scene(self, x: torch.Tensor) -> torch.Tensor:
        return self.keypoint_mlp(x.flatten(1))


class DP3PointEncoder(ObsEncoder):
    """DP3's point encoder: per-point MLP 3->64->128->256 (LayerNorm, ReLU), max-pool, Linear->64, LayerNorm.

    The 64-D cloud feature is projected to ``d_model`` so it can be a token like the others.
    """

    obs_key = "pointcloud"

    def __init__(self, state_dim: int = 26, d_model: int = 256, point_dims: Sequence[int] = (64, 128, 256),
                 out_dim: int = 64, state_hidden: Sequence[int] = (256,)) -> None:
        super().__init__(state_dim, d_model, state_hidden)
        layers: list[nn.Module] = []
        prev = 3
        for width in point_dims:
            layers += [nn.Linear(prev, width), nn.LayerNorm(width), nn.ReLU()]
            prev = width
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(prev, out_dim), nn.LayerNorm(out_dim))
        self.to_token = nn.Linear(out_dim, d_model)

    def check_scene(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return _check(obs, "pointcloud", 4, (None, 3))

    def encode_scene(self, x: torch.Tensor) -> torch.Tensor:
        features = self.point_mlp(x).amax(dim=1)
        return self.to_token(self.projection(features))


class SpatialSoftmax(nn.Module):
    """robomimic's spatial soft-argmax: 1x1 conv to K maps, softmax over space, expected (x, y) per map.

    ``(B, C, H, W)`` -> ``(B, 2 * K)`` with coordinates in [-1, 1].
    """

    def __init__(self, in_channels: int, n_keypoints: int = 32) -> None:
        super().__init__()
        self.n_keypoints = n_keypoints
        self.conv = nn.Conv2d(in_channels, n_keypoints, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.conv(x)
        b, k, h, w = maps.shape
        attention = F.softmax(maps.flatten(2), dim=-1).view(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=attention.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=attention.dtype)
        expected_x = (attention.sum(dim=2) * xs).sum(dim=-1)
        expected_y = (attention.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([expected_x, expected_y], dim=-1).flatten(1)


def _group_norm(channels: int, group_size: int) -> nn.GroupNorm:
    # diffusion_policy replaces ResNet BatchNorm with GroupNorm of channels // 16 groups.
    return nn.GroupNorm(max(1, channels // group_size), channels)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with GroupNorm."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, group_size: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _group_norm(out_channels, group_size)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.norm2 = _group_norm(out_channels, group_size)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                                          _group_norm(out_channels, group_size))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return F.relu(out + self.shortcut(x))


class ResNetImageEncoder(ObsEncoder):
    """DP: ResNet-18 layout (stem, 4 stages of 2 basic blocks) with GroupNorm, spatial softmax, Linear.

    Trained from scratch (no pretrained weights offline). ``base_width = 64`` is
    ResNet-18's; smaller widths give a cheaper network of the same shape.

    ``crop_fraction < 1`` is Diffusion Policy's crop augmentation (robomimic's ``CropRandomizer``,
    ``crop_shape`` 90 % of each side in its real-robot configs): in training every image is cut to
    ``round(fraction * H) x round(fraction * W)`` at a random position of its own, at inference at
    the centre, so the network always sees the crop size.
    """

    obs_key = "image"

    def __init__(self, image_shape: Sequence[int] = (3, 96, 128), state_dim: int = 26, d_model: int = 256,
                 base_width: int = 64, blocks_per_stage: Sequence[int] = (2, 2, 2, 2), group_size: int = 16,
                 n_spatial_keypoints: int = 32, feature_dim: int = 64,
                 state_hidden: Sequence[int] = (256,), crop_fraction: float = 1.0) -> None:
        super().__init__(state_dim, d_model, state_hidden)
        self.image_shape = tuple(int(s) for s in image_shape)
        if len(self.image_shape) != 3 or self.image_shape[0] != 3:
            raise ValueError(f"image_shape: expected (3, H, W), got {self.image_shape}")
        if not 0.0 < crop_fraction <= 1.0:
            raise ValueError(f"crop_fraction: expected in (0, 1], got {crop_fraction}")
        self.crop_shape = tuple(max(1, round(crop_fraction * s)) for s in self.image_shape[1:])
        self.stem = nn.Sequential(nn.Conv2d(3, base_width, 7, stride=2, padding=3, bias=False),
                                  _group_norm(base_width, group_size), nn.ReLU(),
                                  nn.MaxPool2d(3, stride=2, padding=1))
        stages: list[nn.Module] = []
        channels = base_width
        for index, n_blocks in enumerate(blocks_per_stage):
            width = base_width * 2 ** index
            for block in range(n_blocks):
                stride = 2 if index > 0 and block == 0 else 1
                stages.append(BasicBlock(channels, width, stride, group_size))
                channels = width
        self.stages = nn.Sequential(*stages)
        self.pool = SpatialSoftmax(channels, n_spatial_keypoints)
        self.feature = nn.Linear(2 * n_spatial_keypoints, feature_dim)
        self.to_token = nn.Linear(feature_dim, d_model)

    def check_scene(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return _check(obs, "image", 5, self.image_shape)

    def crop(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, 3, H, W)`` -> ``(N, 3, h, w)``: each image at its own random offset in training, centred otherwise."""
        (height, width), (h, w) = x.shape[-2:], self.crop_shape
        if (h, w) == (height, width):
            return x
        if not self.training:
            top, left = (height - h) // 2, (width - w) // 2
            return x[..., top:top + h, left:left + w]
        n = x.shape[0]
        top = torch.randint(0, height - h + 1, (n, 1, 1), device=x.device)
        left = torch.randint(0, width - w + 1, (n, 1, 1), device=x.device)
        rows = top + torch.arange(h, device=x.device).view(1, h, 1)  # (N, h, 1)
        cols = left + torch.arange(w, device=x.device).view(1, 1, w)  # (N, 1, w)
        return x[torch.arange(n, device=x.device).view(n, 1, 1), :, rows, cols].permute(0, 3, 1, 2)

    def encode_scene(self, x: torch.Tensor) -> torch.Tensor:
        return self.to_token(self.feature(self.pool(self.stages(self.stem(self.crop(x))))))
