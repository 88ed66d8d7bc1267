"""Lightning training of the correspondence encoder (PointNet++ features, keypoint InfoNCE).

Logged metrics (per epoch for validation):
- ``train_loss``, ``val_loss``: InfoNCE (negatives drawn from a generator seeded by
  ``EncoderTrainConfig.seed``; validation re-seeds it every epoch, so it is comparable).
- ``val_id_error_m``: mean 3-D error (m) of identifying each valid keypoint of cloud 1 in
  cloud 2 by argmax of feature dot products, against the true keypoint of cloud 2.
- ``val_id_within_<t>cm``: share of those errors within each threshold t.
Validation clouds must be in metres (use ``AugmentationConfig(enabled=False)`` there).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from dexknot.correspondence.infonce import InfoNCEConfig, pair_info_nce
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder, save_encoder
from dexknot.training.optim import adamw

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EncoderTrainConfig:
    """Optimisation and data-loading knobs of the encoder training."""

    lr: float = field(default=1e-3, metadata={"help": "AdamW peak learning rate", "min": 1e-7, "max": 1.0})
    weight_decay: float = field(default=1e-2, metadata={"help": "AdamW decoupled weight decay", "min": 0.0, "max": 1.0})
    warmup_steps: int = field(default=0, metadata={"help": "linear warm-up steps before the cosine", "min": 0,
                                                   "max": 1_000_000})
    min_lr_ratio: float = field(default=0.01, metadata={"help": "final lr / peak lr of the cosine", "min": 0.0,
                                                        "max": 1.0})
    batch_size: int = field(default=8, metadata={"help": "pairs per batch", "min": 1, "max": 4096})
    max_epochs: int = field(default=20, metadata={"help": "training epochs", "min": 1, "max": 100_000})
    num_workers: int = field(default=0, metadata={"help": "DataLoader worker processes", "min": 0, "max": 256})
    seed: int = field(default=0, metadata={"help": "negatives, shuffling and augmentation seed", "min": 0,
                                           "max": 2**31 - 1})
    id_thresholds_m: tuple[float, ...] = field(default=(0.02, 0.05), metadata={
        "help": "identification error thresholds reported as shares (m)", "min": 0.0, "max": 10.0})

    def __post_init__(self) -> None:
        if not self.lr > 0 or self.weight_decay < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("EncoderTrainConfig: need lr > 0, weight_decay >= 0, 0 <= min_lr_ratio <= 1")
        if self.batch_size < 1 or self.max_epochs < 1 or self.warmup_steps < 0 or self.num_workers < 0:
            raise ValueError("EncoderTrainConfig: batch_size, max_epochs >= 1; warmup_steps, num_workers >= 0")


def threshold_name(threshold_m: float) -> str:
    """Metric-name suffix of a threshold: 0.02 -> '2cm', 0.005 -> '0.5cm'."""
    return f"{threshold_m * 100:g}cm"


def identification_errors(feat1: Tensor, feat2: Tensor, xyz2: Tensor, kp_idx1: Tensor, kp_idx2: Tensor,
                          valid: Tensor) -> Tensor:
    """3-D errors of argmax identification of the valid keypoints of cloud 1 in cloud 2.

    Args:
        feat1, feat2: (B, N, d) features; xyz2: (B, N, 3) metres; kp_idx1, kp_idx2: (B, K);
        valid: (B, K) bool.
    Returns:
        (M,) errors (m), M = valid.sum(), ordered by (pair, keypoint).
    """
    anchors = torch.gather(feat1, 1, kp_idx1[..., None].expand(-1, -1, feat1.shape[-1]))
    best = torch.bmm(anchors, feat2.transpose(1, 2)).argmax(dim=-1)
    pair, key = torch.nonzero(valid.bool(), as_tuple=True)
    return (xyz2[pair, best[pair, key]] - xyz2[pair, kp_idx2[pair, key]]).norm(dim=-1)


def warmup_cosine(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float) -> float:
    """Learning-rate factor: linear warm-up to 1, then cosine down to ``min_lr_ratio`` at ``total_steps``."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


class EncoderModule(pl.LightningModule):
    """PointNet++ encoder trained with keypoint InfoNCE; batches come from ``PairDataset``."""

    def __init__(self, model: PointNet2Config, loss: InfoNCEConfig, train: EncoderTrainConfig) -> None:
        super().__init__()
        self.model_config, self.loss_config, self.train_config = model, loss, train
        self.save_hyperparameters({"model": model.to_dict(), "loss": dataclasses.asdict(loss),
                                   "train": dataclasses.asdict(train)})
        self.encoder = PointNet2Encoder(model)
        self._generator: torch.Generator | None = None

    def forward(self, xyz: Tensor, color: Tensor | None = None) -> Tensor:
        return self.encoder(xyz, color)

    def _features(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        b = batch["cloud1"].shape[0]
        xyz = torch.cat([batch["cloud1"], batch["cloud2"]])
        color = torch.cat([batch["color1"], batch["color2"]]) if "color1" in batch else None
        feats = self.encoder(xyz, color if self.model_config.use_color else None)
        return feats[:b], feats[b:]

    def _loss(self, batch: dict[str, Tensor], feat1: Tensor, feat2: Tensor, generator: torch.Generator) -> Tensor:
        return pair_info_nce(feat1, feat2, batch["cloud1"], batch["cloud2"], batch["kp_idx1"], batch["kp_idx2"],
                             batch["valid"], self.loss_config, generator)

    def _new_generator(self, offset: int) -> torch.Generator:
        return torch.Generator(device=self.device).manual_seed(self.train_config.seed + offset)

    def on_train_epoch_start(self) -> None:
        if self._generator is None:
            self._generator = self._new_generator(0)
        dataset = getattr(self.trainer.train_dataloader, "dataset", None)
        if hasattr(dataset, "set_epoch"):
            dataset.set_epoch(self.current_epoch)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        if self._generator is None:
            self._generator = self._new_generator(0)
        feat1, feat2 = self._features(batch)
        loss = self._loss(batch, feat1, feat2, self._generator)
        self.log("train_loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=batch["cloud1"].shape[0])
        return loss

    def on_validation_epoch_start(self) -> None:
        self._val_generator = self._new_generator(1)

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        feat1, feat2 = self._features(batch)
        n_valid = int(batch["valid"].sum())
        if n_valid == 0:
            return
        loss = self._loss(batch, feat1, feat2, self._val_generator)
        errors = identification_errors(feat1, feat2, batch["cloud2"], batch["kp_idx1"], batch["kp_idx2"],
                                       batch["valid"])
        # sync_dist: under DDP every rank sees one shard; checkpointing and early stopping need the mean over all.
        self.log("val_loss", loss, on_epoch=True, batch_size=n_valid, sync_dist=True)
        self.log("val_id_error_m", errors.mean(), on_epoch=True, prog_bar=True, batch_size=n_valid, sync_dist=True)
        for threshold in self.train_config.id_thresholds_m:
            self.log(f"val_id_within_{threshold_name(threshold)}", (errors <= threshold).float().mean(),
                     on_epoch=True, batch_size=n_valid, sync_dist=True)

    def configure_optimizers(self) -> dict[str, Any]:
        cfg = self.train_config
        optimizer = adamw(self.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        total = max(1, int(self.trainer.estimated_stepping_batches))
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: warmup_cosine(step, cfg.warmup_steps, total, cfg.min_lr_ratio))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def export_encoder(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """Write the encoder as a safetensors checkpoint (weights + config, see ``save_encoder``)."""
        meta = {"loss": dataclasses.asdict(self.loss_config), "train": dataclasses.asdict(self.train_config),
                **(metadata or {})}
        return save_encoder(path, self.encoder, meta)


def make_dataloader(dataset: Dataset, batch_size: int, shuffle: bool, num_workers: int, seed: int) -> DataLoader:
    """A DataLoader with a seeded shuffle order (reproducible runs)."""
    generator = torch.Generator().manual_seed(seed)
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers, generator=generator,
                      persistent_workers=False, drop_last=False)


@torch.inference_mode()
def evaluate_identification(encoder: PointNet2Encoder, loader: DataLoader,
                            thresholds_m: tuple[float, ...] = (0.02, 0.05)) -> dict[str, float]:
    """Identification metrics of ``encoder`` over a loader of un-augmented pairs.

    Returns:
        {"id_error_m": mean error (m), "id_within_<t>cm": share per threshold, "n_keypoints": M}.
    """
    was_training = encoder.training
    encoder.eval()
    device = next(encoder.parameters()).device
    errors = []
    for batch in loader:
        batch = {k: v.to(device) for k, v in batch.items()}
        b = batch["cloud1"].shape[0]
        xyz = torch.cat([batch["cloud1"], batch["cloud2"]])
        color = torch.cat([batch["color1"], batch["color2"]]) if encoder.config.use_color else None
        feats = encoder(xyz, color)
        errors.append(identification_errors(feats[:b], feats[b:], batch["cloud2"], batch["kp_idx1"],
                                            batch["kp_idx2"], batch["valid"]))
    encoder.train(was_training)
    all_errors = torch.cat(errors) if errors else torch.empty(0)
    if all_errors.numel() == 0:
        raise ValueError("evaluate_identification: no valid keypoint in the loader")
    out = {"id_error_m": float(all_errors.mean()), "n_keypoints": int(all_errors.numel())}
    for threshold in thresholds_m:
        out[f"id_within_{threshold_name(threshold)}"] = float((all_errors <= threshold).float().mean())
    return out
