"""Lightning training of any :class:`DiffusionPolicy` (DexKnot, DP3 or DP: same loop, same knobs).

- loss: the policy's DDPM loss; AdamW (fused, :mod:`dexknot.training.optim`) with a linear warm-up then cosine decay
  (``diffusers.optimization.get_cosine_schedule_with_warmup``) stepped per optimiser step;
- EMA of the weights (:mod:`dexknot.training.ema`) updated after each optimiser step;
  validation and export use the EMA copy;
- validation: ``val/loss`` (DDPM loss) and ``val/action_mse``: mean squared error
  (rad^2) between DDIM-sampled chunks and the ground-truth chunks of held-out data,
  with noise seeded per batch so the number is comparable across epochs and runs;
- optional bf16 autocast and ``torch.compile`` of the training head.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from torch.utils.data import Dataset

from dexknot.policy.diffusion_policy import DiffusionPolicy
from dexknot.training.checkpoint import save_policy
from dexknot.training.ema import EMA, EmaConfig
from dexknot.training.optim import adamw

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation knobs (params.yaml ``train_policy``)."""

    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    adam_eps: float = 1e-8
    warmup_steps: int = 500
    ema: EmaConfig = field(default_factory=EmaConfig)
    val_num_inference_steps: int = 10
    val_seed: int = 0
    bf16: bool = False
    compile: bool = False

    def __post_init__(self) -> None:
        checks = {"lr": self.lr > 0, "weight_decay": self.weight_decay >= 0,
                  "betas": len(self.betas) == 2 and all(0.0 <= b < 1.0 for b in self.betas),
                  "adam_eps": self.adam_eps > 0, "warmup_steps": self.warmup_steps >= 0,
                  "val_num_inference_steps": self.val_num_inference_steps >= 1}
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"train_policy.{name}: invalid value {getattr(self, name)!r}")
        if isinstance(self.ema, Mapping):
            object.__setattr__(self, "ema", EmaConfig(**self.ema))
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class ChunkDataset(Dataset):
    """In-memory training windows: item ``i`` is ``{"obs": {k: obs[k][i]}, "action": action[i]}``.

    Args:
        obs: field -> ``(N, T_obs, ...)`` tensors (``state`` and the policy's obs field).
        action: ``(N, H, A)`` action chunks (radians).
    """

    def __init__(self, obs: Mapping[str, torch.Tensor], action: torch.Tensor) -> None:
        n = action.shape[0]
        for name, value in obs.items():
            if value.shape[0] != n:
                raise ValueError(f"ChunkDataset: obs[{name!r}] has {value.shape[0]} windows, action has {n}")
        self.obs = dict(obs)
        self.action = action

    def __len__(self) -> int:
        return self.action.shape[0]

    def __getitem__(self, index: int) -> dict[str, Any]:
        return {"obs": {name: value[index] for name, value in self.obs.items()}, "action": self.action[index]}


class PolicyModule(pl.LightningModule):
    """Trains ``policy``; ``eval_policy`` (the EMA copy when enabled) is what validation and export use."""

    def __init__(self, policy: DiffusionPolicy, config: TrainConfig | None = None) -> None:
        super().__init__()
        self.config = config or TrainConfig()
        self.policy = policy
        self.ema = EMA(policy, self.config.ema) if self.config.ema.enabled else None
        self._ema_synced_step = 0
        if self.config.compile:
            # In-place compile keeps the parameter names, so checkpoints and the EMA copy still match.
            self.policy.net.compile()

    @property
    def eval_policy(self) -> DiffusionPolicy:
        return self.ema.averaged if self.ema is not None else self.policy

    def _autocast(self) -> torch.autocast:
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.config.bf16)

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        with self._autocast():
            loss = self.policy.compute_loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["action"].shape[0])
        return loss

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        # global_step counts optimiser steps: with gradient accumulation, update only after a real step.
        if self.ema is not None and self.global_step > self._ema_synced_step:
            decay = self.ema.update(self.policy)
            self._ema_synced_step = self.global_step
            self.log("train/ema_decay", decay)

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, torch.Tensor]:
        policy = self.eval_policy
        generator = torch.Generator(device=self.device).manual_seed(self.config.val_seed + batch_idx)
        size = batch["action"].shape[0]
        with self._autocast():
            loss = policy.compute_loss(batch, generator=generator)
            predicted = policy.predict_action_chunk(batch["obs"], generator=generator,
                                                    num_inference_steps=self.config.val_num_inference_steps)
        mse = torch.mean((predicted.float() - batch["action"].float()) ** 2)
        # sync_dist: under DDP every rank sees one shard of the validation windows.
        self.log("val/loss", loss, batch_size=size, sync_dist=True)
        self.log("val/action_mse", mse, prog_bar=True, batch_size=size, sync_dist=True)
        return {"loss": loss, "action_mse": mse}

    def configure_optimizers(self) -> dict[str, Any]:
        optimizer = adamw(self.policy.parameters(), lr=self.config.lr, betas=self.config.betas,
                          eps=self.config.adam_eps, weight_decay=self.config.weight_decay)
        total = int(self.trainer.estimated_stepping_batches)
        scheduler = get_cosine_schedule_with_warmup(optimizer, num_warmup_steps=min(self.config.warmup_steps, total),
                                                    num_training_steps=total)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def export(self, path: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
        """Save ``eval_policy`` (EMA weights) as a safetensors checkpoint folder."""
        extra = {"global_step": int(self.global_step), "ema": self.ema is not None,
                 "train_config": self.config.to_dict(), **dict(metadata or {})}
        return save_policy(self.eval_policy, path, metadata=extra)
