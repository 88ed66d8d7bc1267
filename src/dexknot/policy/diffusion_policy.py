"""Diffusion policy: configuration and modeling (LeRobot-style split in one module).

One :class:`DiffusionPolicy` serves the three methods of the paper's comparison; they
differ only in the observation encoder chosen by ``DiffusionPolicyConfig.obs_type``:

- ``keypoints`` (DexKnot): 10 x 3 keypoints + joint state.
- ``pointcloud`` (DP3): the bag point cloud + joint state.
- ``image`` (DP): the head-camera RGB image + joint state.

The action head (``head``) is the DiT (default) or the FiLM 1-D U-Net. Training is
DDPM with epsilon prediction; inference is DDIM, both from ``diffusers``.
The normaliser and the joint limits are buffers of the module, so a checkpoint
carries them (see :mod:`dexknot.training.checkpoint`).

Shapes (B batch, T = n_obs_steps, H = horizon, A = action_dim, S = state_dim):
- ``obs["state"]``: (B, T, S) radians; ``obs["keypoints"]``: (B, T, n_keypoints, 3) metres;
  ``obs["keypoints_valid"]``: (B, T, n_keypoints) float 1 (tracked this step) or 0 (stale: the last
  value held), read only with ``config.keypoint_validity`` and never normalised;
  ``obs["pointcloud"]``: (B, T, n_points, 3) metres; ``obs["image"]``: (B, T, 3, H_img, W_img)
  uint8 or float in 0..255.
- ``action``: (B, H, A) radians.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, get_args, get_origin, get_type_hints

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.utils.torch_utils import randn_tensor
from torch import nn

from dexknot.core.errors import DexKnotError
from dexknot.policy.dit import DiT
from dexknot.policy.fast_inference import FastSampler
from dexknot.policy.normalizer import PolicyNormalizer
from dexknot.policy.obs_encoders import DP3PointEncoder, KeypointEncoder, ObsEncoder, ResNetImageEncoder
from dexknot.policy.unet1d import ConditionalUnet1D

logger = logging.getLogger(__name__)

OBS_TYPES = ("keypoints", "pointcloud", "image")
VALIDITY_FIELD = "keypoints_valid"  # observation field of the per-keypoint validity (config.keypoint_validity)
HEADS = ("dit", "unet")
IMAGE_RANGE = (0.0, 255.0)


class PolicyConfigError(DexKnotError, ValueError):
    """A policy configuration field with a wrong name, type or value."""


class PolicyObservationError(DexKnotError, ValueError):
    """An observation that does not fit what the policy was trained on (a missing or malformed field)."""


@dataclass(frozen=True)
class DiffusionPolicyConfig:
    """Everything needed to rebuild a policy's network (stored as ``config.json`` in checkpoints).

    Defaults are the paper's sizes (D = 256, H = 16, 26-D actions, 10 keypoints).
    """

    obs_type: str = "keypoints"
    head: str = "dit"
    action_dim: int = 26
    state_dim: int = 26
    n_keypoints: int = 10
    # The keypoint encoder also reads obs["keypoints_valid"] (the 4th channel per keypoint). False by
    # default so a config.json written before the field existed loads as what it was trained as.
    keypoint_validity: bool = False
    n_points: int = 1024
    image_shape: tuple[int, int, int] = (3, 96, 128)
    n_obs_steps: int = 1
    horizon: int = 16
    n_action_steps: int = 8
    d_model: int = 256
    # DiT head
    n_layers: int = 6
    n_heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.1
    attn_dropout: float = 0.1
    # encoders
    keypoint_hidden: tuple[int, ...] = (256, 256)
    state_hidden: tuple[int, ...] = (256,)
    point_dims: tuple[int, ...] = (64, 128, 256)
    point_out_dim: int = 64
    image_base_width: int = 64
    # Diffusion Policy's crop augmentation (random in training, centre at inference); 1 = none, so a
    # config.json written before the field existed loads as what it was trained as.
    image_crop_fraction: float = 1.0
    image_group_size: int = 16
    spatial_keypoints: int = 32
    image_feature_dim: int = 64
    # U-Net head
    unet_down_dims: tuple[int, ...] = (256, 512, 1024)
    unet_kernel_size: int = 5
    unet_n_groups: int = 8
    unet_time_dim: int = 128
    # diffusion
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    num_inference_steps: int = 10
    normalizer_eps: float = 1e-4

    def __post_init__(self) -> None:
        hints = get_type_hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            hint = hints[f.name]
            if get_origin(hint) is tuple:
                if isinstance(value, list):
                    object.__setattr__(self, f.name, tuple(value))
                    value = tuple(value)
                if not isinstance(value, tuple) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                           for v in value):
                    raise PolicyConfigError(f"policy config field {f.name!r}: expected a list of ints, got {value!r}")
                n = len(get_args(hint))
                if get_args(hint)[-1] is not Ellipsis and len(value) != n:
                    raise PolicyConfigError(f"policy config field {f.name!r}: expected {n} ints, got {value!r}")
            elif hint is float and isinstance(value, int) and not isinstance(value, bool):
                object.__setattr__(self, f.name, float(value))
            elif not isinstance(value, hint) or (hint is int and isinstance(value, bool)):
                raise PolicyConfigError(f"policy config field {f.name!r}: expected {hint.__name__}, got {value!r}")
        self._check_ranges()

    def _check_ranges(self) -> None:
        def need(ok: bool, name: str, expected: str) -> None:
            if not ok:
                raise PolicyConfigError(f"policy config field {name!r}: expected {expected}, "
                                        f"got {getattr(self, name)!r}")

        need(self.obs_type in OBS_TYPES, "obs_type", f"one of {OBS_TYPES}")
        need(self.head in HEADS, "head", f"one of {HEADS}")
        need(not self.keypoint_validity or self.obs_type == "keypoints", "keypoint_validity",
             "false unless obs_type is 'keypoints'")
        for name in ("action_dim", "state_dim", "n_keypoints", "n_points", "n_obs_steps", "horizon",
                     "d_model", "n_layers", "n_heads", "point_out_dim", "image_base_width", "image_group_size",
                     "spatial_keypoints", "image_feature_dim", "unet_kernel_size", "unet_n_groups",
                     "unet_time_dim", "num_train_timesteps", "num_inference_steps"):
            need(getattr(self, name) >= 1, name, "an int >= 1")
        need(1 <= self.n_action_steps <= self.horizon, "n_action_steps", f"1 <= n_action_steps <= horizon ({self.horizon})")
        need(self.d_model % self.n_heads == 0, "n_heads", f"a divisor of d_model ({self.d_model})")
        need(self.mlp_ratio > 0, "mlp_ratio", "> 0")
        need(0.0 <= self.dropout < 1.0, "dropout", "0 <= dropout < 1")
        need(0.0 <= self.attn_dropout < 1.0, "attn_dropout", "0 <= attn_dropout < 1")
        need(self.image_shape[0] == 3 and min(self.image_shape) >= 1, "image_shape", "(3, H, W)")
        need(0.0 < self.image_crop_fraction <= 1.0, "image_crop_fraction", "0 < fraction <= 1 (1: no crop)")
        need(self.num_inference_steps <= self.num_train_timesteps, "num_inference_steps",
             f"<= num_train_timesteps ({self.num_train_timesteps})")
        need(self.beta_schedule in ("linear", "scaled_linear", "squaredcos_cap_v2"), "beta_schedule",
             "linear, scaled_linear or squaredcos_cap_v2")
        need(self.prediction_type in ("epsilon", "sample"), "prediction_type", "epsilon or sample")
        need(self.clip_sample_range > 0, "clip_sample_range", "> 0")
        need(self.normalizer_eps > 0, "normalizer_eps", "> 0")
        need(all(d % self.unet_n_groups == 0 for d in self.unet_down_dims), "unet_down_dims",
             f"multiples of unet_n_groups ({self.unet_n_groups})")

    @property
    def n_cond_tokens(self) -> int:
        """Observation tokens seen by the action head: (scene, state) per observation step."""
        return 2 * self.n_obs_steps

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """Per-step shape of the scene field ``obs[obs_type]``."""
        if self.obs_type == "keypoints":
            return (self.n_keypoints, 3)
        if self.obs_type == "pointcloud":
            return (self.n_points, 3)
        return self.image_shape

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "policy config") -> DiffusionPolicyConfig:
        """Build from a dict, refusing unknown fields; ``source`` names the file in errors."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise PolicyConfigError(f"{source}: unknown policy config fields {unknown}; known: {sorted(known)}")
        try:
            return cls(**data)
        except PolicyConfigError as error:
            raise PolicyConfigError(f"{source}: {error}") from None


def build_encoder(config: DiffusionPolicyConfig) -> ObsEncoder:
    """The observation encoder named by ``config.obs_type``."""
    common = {"state_dim": config.state_dim, "d_model": config.d_model, "state_hidden": config.state_hidden}
    if config.obs_type == "keypoints":
        return KeypointEncoder(n_keypoints=config.n_keypoints, hidden=config.keypoint_hidden,
                               validity=config.keypoint_validity, **common)
    if config.obs_type == "pointcloud":
        return DP3PointEncoder(point_dims=config.point_dims, out_dim=config.point_out_dim, **common)
    return ResNetImageEncoder(image_shape=config.image_shape, base_width=config.image_base_width,
                              group_size=config.image_group_size, n_spatial_keypoints=config.spatial_keypoints,
                              feature_dim=config.image_feature_dim, crop_fraction=config.image_crop_fraction,
                              **common)


def build_head(config: DiffusionPolicyConfig) -> nn.Module:
    """The noise-prediction network named by ``config.head``."""
    common = {"action_dim": config.action_dim, "horizon": config.horizon, "n_cond_tokens": config.n_cond_tokens,
              "d_model": config.d_model}
    if config.head == "dit":
        return DiT(n_layers=config.n_layers, n_heads=config.n_heads, mlp_ratio=config.mlp_ratio,
                   dropout=config.dropout, attn_dropout=config.attn_dropout, **common)
    return ConditionalUnet1D(down_dims=config.unet_down_dims, kernel_size=config.unet_kernel_size,
                             n_groups=config.unet_n_groups, time_dim=config.unet_time_dim, **common)


def _scheduler_kwargs(config: DiffusionPolicyConfig) -> dict[str, Any]:
    return {"num_train_timesteps": config.num_train_timesteps, "beta_schedule": config.beta_schedule,
            "clip_sample": config.clip_sample, "clip_sample_range": config.clip_sample_range,
            "prediction_type": config.prediction_type}


class DiffusionPolicy(nn.Module):
    """Observation encoder + diffusion action head + normaliser + joint limits.

    Args:
        config: the architecture and diffusion settings.
        joint_limits: ``(action_dim, 2)`` [lower, upper] per action dimension (radians);
            sampled actions are clamped to it.

    Statistics must be set (:meth:`set_normalizer_stats` or :meth:`fit_normalizer`)
    before training; until then the normaliser is the identity. Not thread-safe:
    the DDIM scheduler keeps its timestep list between calls.
    """

    def __init__(self, config: DiffusionPolicyConfig, joint_limits: np.ndarray | torch.Tensor) -> None:
        super().__init__()
        self.config = config
        limits = torch.as_tensor(np.asarray(joint_limits, dtype=np.float32))
        if tuple(limits.shape) != (config.action_dim, 2):
            raise PolicyConfigError(f"joint_limits: shape {tuple(limits.shape)}, expected ({config.action_dim}, 2)")
        if not torch.isfinite(limits).all() or (limits[:, 0] > limits[:, 1]).any():
            raise PolicyConfigError("joint_limits: expected finite [lower, upper] rows with lower <= upper")
        self.register_buffer("joint_limits", limits)
        obs_stats_shape = {"keypoints": (config.n_keypoints, 3), "pointcloud": (3,), "image": (3, 1, 1)}
        self.normalizer = PolicyNormalizer(
            {"action": (config.action_dim,), "state": (config.state_dim,),
             config.obs_type: obs_stats_shape[config.obs_type]},
            eps=config.normalizer_eps, fixed={"image": IMAGE_RANGE} if config.obs_type == "image" else None)
        self.encoder = build_encoder(config)
        self.net = build_head(config)
        self.noise_scheduler = DDPMScheduler(**_scheduler_kwargs(config))
        self.inference_scheduler = DDIMScheduler(**_scheduler_kwargs(config), set_alpha_to_one=True, steps_offset=0)
        # Inference-layout weights and per-timestep conditioning, rebuilt whenever the weights change.
        self.fast_sampler = FastSampler()

    # normalisation -----------------------------------------------------------------
    def set_normalizer_stats(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """``{"action": {"min", "max"}, "state": ..., <obs_type>: ...}`` with per-dimension arrays."""
        self.normalizer.set_stats(stats)

    def fit_normalizer(self, data: Mapping[str, torch.Tensor | np.ndarray]) -> None:
        """Fit min/max from training data ``{"action": (..., A), "state": (..., S), <obs_type>: (..., *obs_shape)}``."""
        self.normalizer.fit(data)

    def normalize_obs(self, obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Normalised float copies of the fields the encoder reads (``state`` and ``obs_type``).

        With ``config.keypoint_validity`` also ``keypoints_valid`` (B, T, n_keypoints), passed on as
        float 0/1 without normalising (a flag, not a measurement); raises
        :class:`PolicyObservationError` when it is missing or holds other values.
        """
        key = self.config.obs_type
        for name in ("state", key):
            if name not in obs:
                raise KeyError(f"observation is missing field {name!r}; got {sorted(obs)}")
        out = {name: self.normalizer[name].normalize(obs[name].float()) for name in ("state", key)}
        if self.config.keypoint_validity:
            out[VALIDITY_FIELD] = self._validity(obs)
        return out

    def _validity(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        if VALIDITY_FIELD not in obs:
            raise PolicyObservationError(
                f"observation is missing field {VALIDITY_FIELD!r} (B, T_obs, {self.config.n_keypoints}) 0/1: this "
                f"policy was trained with keypoint validity (config.json policy.keypoint_validity = true); build the "
                f"observation with dexknot.policy.closed_loop_inputs.policy_field; got fields {sorted(obs)}")
        valid = obs[VALIDITY_FIELD].float()
        expected = tuple(obs[self.config.obs_type].shape[:-1])
        if tuple(valid.shape) != expected:
            raise PolicyObservationError(f"observation field {VALIDITY_FIELD!r}: shape {tuple(valid.shape)}, "
                                         f"expected {expected} (one flag per keypoint)")
        if not ((valid == 0) | (valid == 1)).all():
            raise PolicyObservationError(f"observation field {VALIDITY_FIELD!r}: expected 0 or 1 per keypoint "
                                         "(a validity flag, not a confidence)")
        return valid

    # training ----------------------------------------------------------------------
    def predict_noise(self, sample: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The head's output for noisy normalised actions (B, H, A)."""
        return self.net(sample, timesteps, cond)

    def compute_loss(self, batch: Mapping[str, Any], generator: torch.Generator | None = None) -> torch.Tensor:
        """DDPM loss: MSE between the head's output and the noise (or the clean chunk for ``sample`` prediction).

        ``batch = {"obs": {...}, "action": (B, H, A)}``.
        """
        action = batch["action"]
        if action.ndim != 3 or tuple(action.shape[1:]) != (self.config.horizon, self.config.action_dim):
            raise ValueError(f"batch['action']: shape {tuple(action.shape)}, "
                             f"expected (B, {self.config.horizon}, {self.config.action_dim})")
        cond = self.encoder(self.normalize_obs(batch["obs"]))
        clean = self.normalizer["action"].normalize(action.float())
        b = clean.shape[0]
        noise = randn_tensor(clean.shape, generator=generator, device=clean.device, dtype=clean.dtype)
        generator_device = generator.device if generator is not None else clean.device
        timesteps = torch.randint(0, self.config.num_train_timesteps, (b,), generator=generator,
                                  device=generator_device).to(clean.device)
        noisy = self.noise_scheduler.add_noise(clean, noise, timesteps)
        prediction = self.predict_noise(noisy, timesteps, cond).float()
        target = noise if self.config.prediction_type == "epsilon" else clean
        return F.mse_loss(prediction, target)

    # inference ---------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, torch.Tensor], generator: torch.Generator | None = None,
                             num_inference_steps: int | None = None, reference: bool = False) -> torch.Tensor:
        """DDIM-denoise a chunk: obs dict (batched) -> actions (B, H, A) in radians, clamped to the joint limits.

        ``generator`` seeds the initial noise, so the same seed gives the same chunk. The denoising
        runs through :class:`dexknot.policy.fast_inference.FastSampler` (the same math with the
        per-timestep and per-observation work hoisted out of the loop; equal to float32 rounding);
        ``reference=True``, a head in training mode (dropout) or autocast run the reference loop:
        the head's ``forward`` and diffusers' ``DDIMScheduler.step`` at every step.
        """
        cond = self.encoder(self.normalize_obs(obs))
        b = cond.shape[0]
        steps = num_inference_steps or self.config.num_inference_steps
        if not 1 <= steps <= self.config.num_train_timesteps:
            raise ValueError(f"num_inference_steps: expected 1..{self.config.num_train_timesteps}, got {steps}")
        sample = randn_tensor((b, self.config.horizon, self.config.action_dim), generator=generator,
                              device=cond.device, dtype=torch.float32)
        scheduler = self.inference_scheduler
        if reference or self.net.training or torch.is_autocast_enabled(cond.device.type):
            scheduler.set_timesteps(steps, device=cond.device)
            for t in scheduler.timesteps:
                output = self.predict_noise(sample, t, cond).float()
                sample = scheduler.step(output, t, sample).prev_sample
        else:
            sample = self.fast_sampler.sample(self.net, scheduler, cond, sample, steps)
        actions = self.normalizer["action"].unnormalize(sample)
        return torch.clamp(actions, min=self.joint_limits[:, 0], max=self.joint_limits[:, 1])
