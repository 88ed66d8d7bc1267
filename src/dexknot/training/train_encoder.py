"""Lightning training of the correspondence encoder from the ``encoder`` params.

:func:`fit_encoder` runs a ``pl.Trainer`` (seeded, deterministic) on the training pairs,
validates on (reference, held-out frame) pairs (the identification the policy will use),
stops early on ``val_id_error_m``, keeps Lightning checkpoints in ``checkpoint_dir`` and
returns the encoder of the best validation epoch.

Resume: an interrupted run (same params and data) continues from ``last.ckpt``
(``ckpt_path="last"``). ``checkpoint_dir/run.json`` holds the fingerprint of what is
trained (params + data) and whether that run completed; a changed fingerprint or a
completed run starts afresh, so a rerun always gives the same model.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from pytorch_lightning.callbacks import Callback, EarlyStopping, ModelCheckpoint

from dexknot.config.encoder import AugmentationConfig, EncoderParams
from dexknot.correspondence.dataset import CorrespondencePair, PairDataset
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder
from dexknot.core.fingerprint import content_fingerprint
from dexknot.core.parallel import ReplicaDone
from dexknot.io.atomic import atomic_write_json
from dexknot.training.encoder_module import EncoderModule, EncoderTrainConfig, make_dataloader
from dexknot.training.progress import ProgressLines

log = logging.getLogger(__name__)

MONITOR = "val_id_error_m"
RUN_FILE = "run.json"
BEST_FILE = "best.ckpt"
# Rewritten after every epoch by its own callback: save_last=True beside a monitored top-1 wrote it
# only in epochs that improved the monitor (Lightning 2.6), so a resume redid every epoch since the best.
LAST_FILE = "last.ckpt"


def model_config(params: EncoderParams) -> PointNet2Config:
    """The :class:`PointNet2Config` of ``encoder.model`` (``n_points`` is a data knob, not architecture)."""
    model = dataclasses.asdict(params.model)
    model.pop("n_points")
    return PointNet2Config.from_dict(model, source="encoder.model")


def train_config(params: EncoderParams, seed: int) -> EncoderTrainConfig:
    o = params.optim
    return EncoderTrainConfig(lr=o.lr, weight_decay=o.weight_decay, warmup_steps=o.warmup_steps,
                              min_lr_ratio=o.min_lr_ratio, batch_size=params.batch_size,
                              max_epochs=params.max_epochs, num_workers=0, seed=seed,
                              id_thresholds_m=tuple(t / 100.0 for t in params.id_thresholds_cm))


class HistoryCallback(Callback):
    """Collects the epoch-level metrics (train and validation) as plain floats."""

    def __init__(self) -> None:
        self.epochs: list[dict[str, float]] = []

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        row = {"epoch": float(trainer.current_epoch)}
        for key, value in trainer.callback_metrics.items():
            if key.endswith("_step"):
                continue
            row[key] = float(value)
        self.epochs.append(row)


@dataclass
class FitResult:
    """What :func:`fit_encoder` returns.

    Attributes:
        encoder: the best-epoch encoder (eval mode, CPU).
        history: one row per validation epoch ({"epoch", "train_loss_epoch", "val_loss", "val_id_error_m", ...}).
        best_epoch: epoch of the best ``val_id_error_m``; best_val_id_error_m: its value.
        resumed: whether training continued from ``last.ckpt``.
        epochs_run: epochs completed.
    """

    encoder: PointNet2Encoder
    history: list[dict[str, float]]
    best_epoch: int
    best_val_id_error_m: float
    resumed: bool
    epochs_run: int


def fingerprint(params: EncoderParams, seed: int, train_pairs: Sequence[CorrespondencePair],
                val_pairs: Sequence[CorrespondencePair]) -> str:
    """sha256 of the training params, the seed and the pair data (clouds and labels)."""
    settings = dataclasses.asdict(params)
    settings.pop("progress_every_s")  # how often it reports, not what it trains
    return content_fingerprint({"params": settings, "seed": seed},
                               (getattr(pair, name) for pair in (*train_pairs, *val_pairs)
                                for name in ("cloud1", "kp_idx1", "valid1", "cloud2", "kp_idx2", "valid2")))


def _prepare_checkpoint_dir(checkpoint_dir: Path, print_: str) -> bool:
    """Keep the folder for a resume (same fingerprint, not completed) or empty it; True when resuming."""
    run_file = checkpoint_dir / RUN_FILE
    if run_file.is_file():
        try:
            state = json.loads(run_file.read_text())
        except json.JSONDecodeError:
            state = {}
        if state.get("fingerprint") == print_ and not state.get("completed") and (checkpoint_dir / LAST_FILE).is_file():
            log.info("resuming the interrupted training from %s", checkpoint_dir / LAST_FILE)
            return True
    if checkpoint_dir.exists():
        shutil.rmtree(checkpoint_dir)
    checkpoint_dir.mkdir(parents=True)
    atomic_write_json(run_file, {"fingerprint": print_, "completed": False})
    return False


def fit_encoder(params: EncoderParams, seed: int, train_pairs: Sequence[CorrespondencePair],
                val_pairs: Sequence[CorrespondencePair], checkpoint_dir: str | Path,
                logger: Any = False, progress: bool = True) -> FitResult:
    """Train the encoder of ``params`` on ``train_pairs``; validate on ``val_pairs`` (un-augmented).

    Args:
        params: the ``encoder`` section; seed: the stage seed (weights, shuffling, negatives, augmentation).
        logger: a Lightning logger (the stage's ``MLFlowLogger``) or False.
    Raises:
        ValueError: no training or validation pair.
    """
    if not train_pairs:
        raise ValueError("fit_encoder: no training pairs")
    if not val_pairs:
        raise ValueError("fit_encoder: no validation pairs (hold out at least one video: "
                         "encoder.val_videos_per_deformation >= 1)")
    checkpoint_dir = Path(checkpoint_dir)
    resumed = _prepare_checkpoint_dir(checkpoint_dir, fingerprint(params, seed, train_pairs, val_pairs))
    pl.seed_everything(seed, workers=True, verbose=False)
    cfg = train_config(params, seed)
    module = EncoderModule(model_config(params), params.loss, cfg)
    train_loader = make_dataloader(PairDataset(train_pairs, params.augmentation, seed, "training pairs"),
                                   cfg.batch_size, True, 0, seed)
    val_loader = make_dataloader(PairDataset(val_pairs, AugmentationConfig(enabled=False), seed, "validation pairs"),
                                 cfg.batch_size, False, 0, seed)
    checkpoint = ModelCheckpoint(dirpath=checkpoint_dir, filename=Path(BEST_FILE).stem, monitor=MONITOR, mode="min",
                                 save_top_k=1, enable_version_counter=False)
    # Saved at the train epoch's end, which Lightning runs after that epoch's validation, and listed after the
    # best one: its state holds this epoch's validation, the best checkpoint and the early-stopping counter.
    latest = ModelCheckpoint(dirpath=checkpoint_dir, filename=Path(LAST_FILE).stem, save_top_k=1, every_n_epochs=1,
                             enable_version_counter=False)
    history = HistoryCallback()
    trainer = pl.Trainer(
        accelerator=params.accelerator, devices=params.devices, num_nodes=params.num_nodes,
        strategy=params.strategy, max_epochs=cfg.max_epochs, deterministic=True, logger=logger,
        callbacks=[checkpoint, latest,
                   EarlyStopping(monitor=MONITOR, mode="min", patience=params.early_stopping_patience), history,
                   ProgressLines("train_encoder", params.progress_every_s if progress else 0)],
        enable_progress_bar=progress, enable_model_summary=False, num_sanity_val_steps=0, log_every_n_steps=1,
        default_root_dir=str(checkpoint_dir))
    trainer.fit(module, train_loader, val_loader, ckpt_path=str(checkpoint_dir / LAST_FILE) if resumed else None)
    if not trainer.is_global_zero:
        raise ReplicaDone(f"train_encoder: rank {trainer.global_rank} done")
    best_path = Path(checkpoint.best_model_path) if checkpoint.best_model_path else checkpoint_dir / LAST_FILE
    best = _load_lightning_weights(best_path, model_config(params))
    atomic_write_json(checkpoint_dir / RUN_FILE, {"fingerprint": fingerprint(params, seed, train_pairs, val_pairs),
                                                  "completed": True})
    best_score = checkpoint.best_model_score
    best_epoch = min(history.epochs, key=lambda r: r.get(MONITOR, float("inf")))["epoch"] if history.epochs else -1
    return FitResult(encoder=best, history=history.epochs, best_epoch=int(best_epoch),
                     best_val_id_error_m=float(best_score) if best_score is not None else float("nan"),
                     resumed=resumed, epochs_run=trainer.current_epoch)


def _load_lightning_weights(path: Path, config: PointNet2Config) -> PointNet2Encoder:
    """The encoder weights of a Lightning checkpoint, read with ``weights_only=True`` (no code runs)."""
    from dexknot.core.errors import CheckpointError
    from dexknot.correspondence.pointnet2 import load_state

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    except (OSError, RuntimeError, KeyError, EOFError) as exc:
        raise CheckpointError(f"{path}: not a readable Lightning checkpoint ({exc})") from exc
    prefix = "encoder."
    encoder = PointNet2Encoder(config)
    load_state(encoder, {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}, source=str(path))
    return encoder.eval()
