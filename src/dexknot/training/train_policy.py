"""The ``train_policy@<method>`` stages' work: one diffusion policy per method, same loop for all.

:func:`train_policy` builds the :class:`DiffusionPolicyConfig` of a method from params
``policy`` and the demo store, sets the normaliser statistics of the store (train
episodes), trains with :class:`dexknot.training.policy_module.PolicyModule` under Lightning
(MLflow logger on the stage's run, ``ModelCheckpoint`` in ``policy.train.checkpoint_dir``),
validates the action MSE of DDIM-sampled chunks on the held-out episodes, draws sampled vs
demonstrated trajectories, and exports the EMA weights to ``policy.out_dir/<method>/``.

Resume: the checkpoint folder carries a fingerprint of everything that shapes the run
(network, training knobs except :data:`RESUMABLE_CHANGES`, method, seed, store content). With ``policy.train.resume`` and a
matching fingerprint, training continues from ``last.ckpt``; otherwise the folder is
cleared and training starts afresh.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader

from dexknot.config import RobotParams
from dexknot.config.policy import METHODS, PolicyParams
from dexknot.core.errors import DexKnotError
from dexknot.core.fingerprint import content_fingerprint
from dexknot.core.parallel import ReplicaDone
from dexknot.core.joints import JOINT_LIMITS, JOINT_NAMES
from dexknot.io.atomic import atomic_directory, atomic_write_figure, atomic_write_json
from dexknot.io.demo_store import DemoStore
from dexknot.policy.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from dexknot.policy.windows import WindowDataset
from dexknot.training.ema import EmaConfig
from dexknot.training.pinch_reading import pinch_reading
from dexknot.training.policy_module import PolicyModule, TrainConfig
from dexknot.training.progress import ProgressLines

log = logging.getLogger(__name__)

FINGERPRINT_FILE = "fingerprint.json"
# Knobs that may differ between an interrupted run and its resumption (more epochs, other reporting).
RESUMABLE_CHANGES = ("epochs", "resume", "val_every_n_epochs", "max_val_batches", "plot_windows", "num_workers",
                     "snapshot_every_n_epochs", "progress_every_s")
LAST_CHECKPOINT = "last.ckpt"
PLOTTED_JOINTS = (0, 3, 9, 13, 16, 22)  # a shoulder, elbow and finger of each arm: enough to judge a sample


class PolicyTrainingError(DexKnotError, RuntimeError):
    """Training cannot start (unknown method, unusable store)."""


def policy_config(params: PolicyParams, method: str, store: DemoStore) -> DiffusionPolicyConfig:
    """The network of ``method`` from params ``policy`` and the store's cloud and image sizes."""
    if method not in METHODS:
        raise PolicyTrainingError(f"unknown policy method {method!r}; expected one of {list(METHODS)}")
    choice = getattr(params, method)
    net = params.network
    height, width = store.attrs["image_size"]
    return DiffusionPolicyConfig(
        obs_type=choice.obs_type, head=choice.head,
        keypoint_validity=choice.obs_type == "keypoints" and params.obs.keypoint_validity, n_points=int(store.attrs["n_points"]),
        image_shape=(3, int(height), int(width)), n_obs_steps=net.n_obs_steps, horizon=net.horizon,
        n_action_steps=net.n_action_steps, d_model=net.d_model, n_layers=net.n_layers, n_heads=net.n_heads,
        mlp_ratio=net.mlp_ratio, dropout=net.dropout, attn_dropout=net.attn_dropout,
        unet_down_dims=tuple(net.unet_down_dims), image_base_width=net.image_base_width,
        image_crop_fraction=net.image_crop_fraction, num_train_timesteps=net.num_train_timesteps,
        num_inference_steps=net.num_inference_steps, prediction_type=choice.prediction_type,
        normalizer_eps=float(store.normalizer["eps"]))


def train_config(params: PolicyParams) -> TrainConfig:
    t = params.train
    return TrainConfig(lr=t.lr, weight_decay=t.weight_decay, warmup_steps=t.warmup_steps,
                       ema=EmaConfig(enabled=t.ema, power=t.ema_power, max_decay=t.ema_max_decay),
                       val_num_inference_steps=t.val_num_inference_steps, bf16=t.bf16, compile=t.compile)


def _fingerprint(config: DiffusionPolicyConfig, params: PolicyParams, method: str, seed: int,
                 store: DemoStore) -> str:
    content = {"policy": config.to_dict(), "train": dataclasses.asdict(params.train), "method": method,
               "seed": seed, "episodes": store.episodes, "normalizer": store.normalizer}
    for knob in RESUMABLE_CHANGES:
        content["train"].pop(knob)
    return content_fingerprint(content)


def _resume_checkpoint(checkpoint_dir: Path, fingerprint: str, resume: bool) -> Path | None:
    """``last.ckpt`` when resuming the same run; otherwise a cleared folder and None."""
    stamp = checkpoint_dir / FINGERPRINT_FILE
    last = checkpoint_dir / LAST_CHECKPOINT
    if resume and last.is_file() and stamp.is_file() and json.loads(stamp.read_text()).get("fingerprint") == fingerprint:
        log.info("resuming from %s", last)
        return last
    if checkpoint_dir.exists():
        shutil.rmtree(checkpoint_dir)
    checkpoint_dir.mkdir(parents=True)
    atomic_write_json(stamp, {"fingerprint": fingerprint})
    return None


class _Throughput(pl.Callback):
    """Training samples seen and wall time of this fit (a resumed fit counts only its own part)."""

    def __init__(self) -> None:
        self.samples = 0
        self.seconds = 0.0
        self._start = 0.0

    def on_train_start(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        self._start = time.perf_counter()

    def on_train_batch_end(self, trainer: pl.Trainer, module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        self.samples += int(batch["action"].shape[0])

    def on_train_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        self.seconds = time.perf_counter() - self._start


SNAPSHOT_INDEX = "snapshots.json"


def snapshot_name(step: int) -> str:
    """Folder of the EMA snapshot after optimiser step ``step`` (sorts by step)."""
    return f"step_{step:07d}"


class _Snapshots(pl.Callback):
    """Exports the EMA policy every ``every`` epochs and after the last one, with the epoch's validation error.

    Lightning validates before ``on_train_epoch_end``, so the epoch's ``val/action_mse`` is in
    ``callback_metrics`` there. The index ``snapshots.json`` lists every snapshot written so far
    (step, epoch, val action MSE): the learning curve reads it.
    """

    def __init__(self, module: PolicyModule, every: int, folder: Path, metadata: dict[str, Any]) -> None:
        self.module, self.every, self.folder, self.metadata = module, every, folder, metadata
        index = folder / SNAPSHOT_INDEX
        self.entries: list[dict[str, Any]] = json.loads(index.read_text())["snapshots"] if index.is_file() else []

    def on_train_epoch_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        epoch = trainer.current_epoch + 1
        if epoch % self.every and epoch != trainer.max_epochs:
            return
        step = int(trainer.global_step)
        mse = trainer.callback_metrics.get("val/action_mse")
        self.module.export(self.folder / snapshot_name(step), metadata={**self.metadata, "epoch": epoch})
        self.entries = [e for e in self.entries if e["step"] != step] + [
            {"step": step, "epoch": epoch, "path": snapshot_name(step),
             "val_action_mse": None if mse is None else round(float(mse), 6)}]
        atomic_write_json(self.folder / SNAPSHOT_INDEX, {"snapshots": sorted(self.entries, key=lambda e: e["step"])})


def _publish_snapshots(source: Path | None, target: Path) -> None:
    """Replace ``target`` with the snapshots in ``source`` (None or none there: an empty index)."""
    with atomic_directory(target) as tmp:
        if source is not None and (source / SNAPSHOT_INDEX).is_file():
            shutil.copytree(source, tmp, dirs_exist_ok=True)
        else:
            atomic_write_json(tmp / SNAPSHOT_INDEX, {"snapshots": []})


def _loader(dataset: WindowDataset, batch_size: int, shuffle: bool, num_workers: int, seed: int) -> DataLoader:
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers,
                      generator=torch.Generator().manual_seed(seed), drop_last=False,
                      persistent_workers=num_workers > 0)


@torch.no_grad()
def plot_samples(policy: DiffusionPolicy, dataset: WindowDataset, n_windows: int, seed: int, num_inference_steps: int,
                 title: str, path: str | Path) -> float:
    """PNG of DDIM-sampled vs demonstrated action chunks for a few joints; returns their MSE (rad^2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = np.linspace(0, len(dataset) - 1, min(n_windows, len(dataset))).round().astype(int)
    items = [dataset[int(i)] for i in picks]
    obs = {name: torch.stack([item["obs"][name] for item in items]) for name in items[0]["obs"]}
    device = next(policy.parameters()).device
    obs = {name: value.to(device) for name, value in obs.items()}
    truth = torch.stack([item["action"] for item in items]).numpy()
    generator = torch.Generator(device=device).manual_seed(seed)
    sampled = policy.eval().predict_action_chunk(obs, generator=generator,
                                                 num_inference_steps=num_inference_steps).float().cpu().numpy()
    fig, axes = plt.subplots(len(items), len(PLOTTED_JOINTS), figsize=(2.2 * len(PLOTTED_JOINTS), 1.8 * len(items)),
                             dpi=100, squeeze=False)
    for row, (want, got) in enumerate(zip(truth, sampled)):
        for col, joint in enumerate(PLOTTED_JOINTS):
            ax = axes[row, col]
            ax.plot(want[:, joint], color="k", label="demonstration")
            ax.plot(got[:, joint], color="tab:orange", linestyle="--", label="sampled")
            ax.tick_params(labelsize=6)
            if row == 0:
                ax.set_title(JOINT_NAMES[joint], fontsize=7)
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(title, fontsize=9)
    fig.supxlabel("step in chunk", fontsize=8)
    fig.supylabel("joint angle (rad)", fontsize=8)
    fig.tight_layout()
    atomic_write_figure(fig, path)
    return float(np.mean((sampled - truth) ** 2))


def train_policy(params: PolicyParams, method: str, store_dir: str | Path, seed: int, logger: Any | None = None,
                 resolved: dict[str, Any] | None = None, progress: bool = True,
                 snapshots: bool = False, robot: RobotParams | None = None) -> dict[str, Any]:
    """Train ``method`` on the store at ``store_dir``; write ``params.out_dir/<method>/``.

    Args:
        logger: a Lightning logger (the stage's MLflow logger) or None.
        resolved: JSON-ready resolved params stored with the exported checkpoint.
        snapshots: export EMA snapshots to ``params.snapshot_dir/<method>/`` every
            ``train.snapshot_every_n_epochs`` (when that is > 0); the folder is always (re)made, empty otherwise.
        robot: the ``robot`` params; given, the metrics carry ``pinch_train`` and ``pinch_val``, where the
            policy's hands close against the demonstrated pinch (:mod:`dexknot.training.pinch_reading`).
    Returns:
        metrics: validation action MSE and loss (when there are val episodes), final train
        loss, steps, windows, throughput (samples/s) and the sample plot's MSE; the plot is
        ``params.figures_dir/policy_<method>_samples.png``.
    """
    train_cfg = params.train
    if train_cfg.torch_threads:
        torch.set_num_threads(train_cfg.torch_threads)
    store = DemoStore.open(store_dir)
    config = policy_config(params, method, store)
    net = params.network
    windows = {split: WindowDataset(store, store.split_indices(split), config.obs_type, net.n_obs_steps, net.horizon,
                                    net.n_action_steps) for split in ("train", "val")}
    if len(windows["train"]) == 0:
        raise PolicyTrainingError(f"{store.path}: no training episodes in the demo store")
    pl.seed_everything(seed, workers=True, verbose=False)
    policy = DiffusionPolicy(config, JOINT_LIMITS)
    fields = ["action", "state"] + ([] if config.obs_type == "image" else [config.obs_type])
    policy.set_normalizer_stats(store.policy_stats(fields))
    module = PolicyModule(policy, train_config(params))

    checkpoint_dir = Path(train_cfg.checkpoint_dir) / method
    resume_from = _resume_checkpoint(checkpoint_dir, _fingerprint(config, params, method, seed, store),
                                     train_cfg.resume)
    has_val = len(windows["val"]) > 0
    # One checkpoint, rewritten after every epoch. save_last with save_top_k=0 wrote it only when the fit
    # ended, so a run killed after hours resumed from nothing; with no monitor, top-1 is the latest epoch.
    checkpoint = pl.callbacks.ModelCheckpoint(dirpath=checkpoint_dir, filename=Path(LAST_CHECKPOINT).stem,
                                              save_top_k=1, every_n_epochs=1, enable_version_counter=False)
    throughput = _Throughput()
    callbacks: list[pl.Callback] = [checkpoint, throughput,
                                    ProgressLines(f"train_policy@{method}", train_cfg.progress_every_s if progress else 0)]
    # Snapshots are written beside the resumable checkpoints (a resumed run keeps the earlier ones, a new run
    # clears them with the folder) and copied to the stage's output after the fit.
    snapshot_work = checkpoint_dir / "snapshots"
    take_snapshots = snapshots and train_cfg.snapshot_every_n_epochs > 0
    if take_snapshots:
        callbacks.append(_Snapshots(module, train_cfg.snapshot_every_n_epochs, snapshot_work,
                                    {"method": method, "seed": seed, "params": resolved or {}}))
    trainer = pl.Trainer(max_epochs=train_cfg.epochs, accelerator=train_cfg.accelerator, devices=train_cfg.devices,
                         num_nodes=train_cfg.num_nodes, strategy=train_cfg.strategy,
                         logger=logger if logger is not None else False, callbacks=callbacks,
                         check_val_every_n_epoch=train_cfg.val_every_n_epochs,
                         limit_val_batches=train_cfg.max_val_batches if has_val else 0,
                         num_sanity_val_steps=0, log_every_n_steps=1, enable_progress_bar=progress,
                         enable_model_summary=False, default_root_dir=checkpoint_dir)
    train_loader = _loader(windows["train"], train_cfg.batch_size, True, train_cfg.num_workers, seed)
    val_loader = _loader(windows["val"], train_cfg.batch_size, False, train_cfg.num_workers, seed) if has_val else None
    trainer.fit(module, train_loader, val_loader, ckpt_path=resume_from)
    if has_val and "val/action_mse" not in trainer.callback_metrics:
        # A resumed run that had already finished trains and so validates nothing: its metrics would lack
        # the validation error (a rerun's table showed "-"). Validate the restored weights instead.
        trainer.validate(module, val_loader, verbose=False)
    if not trainer.is_global_zero:
        raise ReplicaDone(f"train_policy@{method}: rank {trainer.global_rank} done")

    _publish_snapshots(snapshot_work if take_snapshots else None, Path(params.snapshot_dir) / method)
    out = Path(params.out_dir) / method
    module.export(out, metadata={"method": method, "seed": seed, "params": resolved or {},
                                 "train_windows": len(windows["train"]), "val_windows": len(windows["val"])})
    metrics: dict[str, Any] = {
        "global_step": int(trainer.global_step), "train_windows": len(windows["train"]),
        "val_windows": len(windows["val"]), "parameters_M": round(sum(p.numel() for p in policy.parameters()) / 1e6, 3),
        "resumed": resume_from is not None, "train_seconds": round(throughput.seconds, 3),
        "train_samples_per_s": round(throughput.samples / throughput.seconds, 2) if throughput.seconds else 0.0}
    logged = trainer.callback_metrics
    for key, name in (("train/loss", "train_loss"), ("val/action_mse", "val_action_mse"), ("val/loss", "val_loss")):
        if key in logged:
            metrics[name] = float(logged[key])
    if robot is not None:
        for split, dataset in windows.items():
            if len(dataset):
                metrics[f"pinch_{split}"] = pinch_reading(module.eval_policy, store, store.split_indices(split), dataset,
                                                          robot, seed, train_cfg.val_num_inference_steps)
    figure = Path(params.figures_dir) / f"policy_{method}_samples.png"
    plot_data = windows["val"] if has_val else windows["train"]
    metrics["plot_action_mse"] = plot_samples(module.eval_policy, plot_data, train_cfg.plot_windows, seed,
                                              train_cfg.val_num_inference_steps,
                                              f"{method}: sampled vs demonstrated chunks "
                                              f"({'val' if has_val else 'train'} episodes)", figure)
    return metrics
