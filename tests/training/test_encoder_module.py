"""Pair dataset + augmentation, identification metric, and a short Lightning training run."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest
import pytorch_lightning as pl
import torch

from dexknot.correspondence.dataset import (
    AugmentationConfig,
    CorrespondencePair,
    PairDataset,
    augment_cloud,
    synthetic_pairs,
    synthetic_sheet,
)
from dexknot.correspondence.infonce import InfoNCEConfig
from dexknot.correspondence.pointnet2 import PointNet2Config, load_encoder
from dexknot.training.encoder_module import (
    EncoderModule,
    EncoderTrainConfig,
    evaluate_identification,
    identification_errors,
    make_dataloader,
    warmup_cosine,
)

SMALL = PointNet2Config(feature_dim=32, sa_npoints=(64, 16), sa_radii=(0.2, 0.4), sa_nsamples=(16, 16),
                        sa_mlps=((32, 32), (64, 64)), fp_mlps=((32,), (64,)), head_hidden=32)
NO_AUG = AugmentationConfig(enabled=False)


def quiet_trainer(**kwargs) -> pl.Trainer:
    logging.getLogger("pytorch_lightning").setLevel(logging.WARNING)
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    return pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False, num_sanity_val_steps=0, **kwargs)


def test_dataset_items_are_typed_and_seeded():
    pairs = synthetic_pairs(3, 120, seed=0, invalid_share=0.3)
    ds = PairDataset(pairs, AugmentationConfig(), seed=1)
    item = ds[2]
    assert item["cloud1"].shape == (120, 3) and item["cloud1"].dtype == torch.float32
    assert item["kp_idx2"].shape == (10,) and item["kp_idx2"].dtype == torch.int64
    assert item["valid"].dtype == torch.bool
    assert torch.equal(item["valid"], torch.from_numpy(pairs[2].valid1 & pairs[2].valid2))
    assert (item["kp_idx1"][~item["valid"]] == 0).all()
    again = PairDataset(pairs, AugmentationConfig(), seed=1)[2]
    assert all(torch.equal(item[k], again[k]) for k in item)
    ds.set_epoch(1)
    assert not torch.equal(ds[2]["cloud1"], item["cloud1"])
    assert not torch.equal(PairDataset(pairs, AugmentationConfig(), seed=2)[2]["cloud1"], item["cloud1"])
    plain = PairDataset(pairs, NO_AUG, seed=1)[2]
    np.testing.assert_array_equal(plain["cloud1"].numpy(), pairs[2].cloud1)


def test_rotation_is_about_the_vertical_axis_and_scaling_isotropic():
    cloud, kp = synthetic_sheet(100, 0.1, 0.5, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    only_rotation = AugmentationConfig(scale_min=1.0, scale_max=1.0, jitter_std=0.0, max_dropout=0.0)
    out, _ = augment_cloud(cloud, kp, only_rotation, rng)
    np.testing.assert_allclose(out[:, 2], cloud[:, 2], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(out[:, :2] - out[:, :2].mean(0), axis=1),
                               np.linalg.norm(cloud[:, :2] - cloud[:, :2].mean(0), axis=1), atol=1e-6)
    assert not np.allclose(out, cloud, atol=1e-3)
    only_scale = AugmentationConfig(max_rotation_deg=0.0, scale_min=1.5, scale_max=1.5, jitter_std=0.0,
                                    max_dropout=0.0)
    scaled, _ = augment_cloud(cloud, kp, only_scale, rng)
    np.testing.assert_allclose(scaled - scaled.mean(0), 1.5 * (cloud - cloud.mean(0)), atol=1e-6)


def test_dropout_keeps_keypoints_and_refills_with_duplicates():
    cloud, kp = synthetic_sheet(200, 0.1, 0.5, np.random.default_rng(0))
    color = np.random.default_rng(2).random((200, 3)).astype(np.float32)
    only_dropout = AugmentationConfig(max_rotation_deg=0.0, scale_min=1.0, scale_max=1.0, jitter_std=0.0,
                                      max_dropout=0.9)
    n_changed = 0
    for seed in range(5):
        out, out_color = augment_cloud(cloud, kp, only_dropout, np.random.default_rng(seed), color)
        assert out.shape == cloud.shape
        np.testing.assert_allclose(out[kp], cloud[kp], atol=1e-6)
        # Every output point is (up to float rounding of the centring) an input point, and the
        # dropped ones carry the colour of the point they duplicate.
        dist = np.linalg.norm(out[:, None] - cloud[None], axis=-1)
        source = dist.argmin(axis=1)
        assert dist.min(axis=1).max() < 1e-6
        changed = np.flatnonzero(source != np.arange(200))
        assert not set(changed.tolist()) & set(kp.tolist())
        np.testing.assert_array_equal(out_color, color[source])
        n_changed += len(changed)
    # The dropped share is uniform in [0, 0.9]: on average 45 % of the 190 non-keypoints.
    assert 0.2 * 5 * 190 < n_changed < 0.7 * 5 * 190


def test_bad_pairs_are_refused_naming_the_field():
    good = synthetic_pairs(1, 50, seed=0)[0]
    with pytest.raises(ValueError, match=r"pairs\[0\]: cloud2 must be \(N, 3\)"):
        PairDataset([dataclasses.replace(good, cloud2=good.cloud2[:, :2])], NO_AUG, 0)
    bad_kp = good.kp_idx1.copy()
    bad_kp[0] = 50
    with pytest.raises(ValueError, match="kp_idx1 has a valid index outside"):
        PairDataset([dataclasses.replace(good, kp_idx1=bad_kp)], NO_AUG, 0)
    # An out-of-range index is fine where the keypoint is invalid.
    invalid = good.valid1.copy()
    invalid[0] = False
    PairDataset([dataclasses.replace(good, kp_idx1=bad_kp, valid1=invalid)], NO_AUG, 0)
    with pytest.raises(ValueError, match="valid2 must be bool"):
        PairDataset([dataclasses.replace(good, valid2=good.valid2.astype(int))], NO_AUG, 0)
    with pytest.raises(ValueError, match="same N"):
        PairDataset([good, synthetic_pairs(1, 60, seed=0)[0]], NO_AUG, 0)


def test_identification_errors_on_a_hand_case():
    xyz2 = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.0, 0.3, 0]]])
    feat2 = torch.eye(3)[None]
    feat1 = torch.eye(3)[None]
    # keypoint 0 of cloud 1 has feature e1 -> matched to point 1 of cloud 2 (true: point 0): error 0.1;
    # keypoint 1 has feature e2 -> point 2 (true: point 2): error 0.
    kp1 = torch.tensor([[1, 2]])
    kp2 = torch.tensor([[0, 2]])
    errors = identification_errors(feat1, feat2, xyz2, kp1, kp2, torch.tensor([[True, True]]))
    torch.testing.assert_close(errors, torch.tensor([0.1, 0.0]))
    only_second = identification_errors(feat1, feat2, xyz2, kp1, kp2, torch.tensor([[False, True]]))
    torch.testing.assert_close(only_second, torch.tensor([0.0]))


def test_warmup_cosine_schedule():
    assert warmup_cosine(0, 4, 20, 0.1) == pytest.approx(0.25)
    assert warmup_cosine(3, 4, 20, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(4, 4, 20, 0.1) == pytest.approx(1.0)
    assert warmup_cosine(12, 4, 20, 0.1) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert warmup_cosine(20, 4, 20, 0.1) == pytest.approx(0.1)
    assert warmup_cosine(50, 0, 20, 0.0) == pytest.approx(0.0)


class _LossRecorder(pl.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"]))


def test_short_training_lowers_loss_and_improves_identification(tmp_path):
    train = synthetic_pairs(16, 200, seed=0, max_rotation=0.3)
    val = synthetic_pairs(8, 200, seed=1, max_rotation=0.3)
    augmentation = AugmentationConfig(max_rotation_deg=10.0, scale_min=0.95, scale_max=1.05, max_dropout=0.1)
    train_config = EncoderTrainConfig(lr=3e-3, batch_size=8, max_epochs=15, warmup_steps=2, seed=0)
    train_loader = make_dataloader(PairDataset(train, augmentation, seed=0), train_config.batch_size, True, 0, 0)
    val_loader = make_dataloader(PairDataset(val, NO_AUG, seed=0), 8, False, 0, 0)
    pl.seed_everything(0, verbose=False)
    module = EncoderModule(SMALL, InfoNCEConfig(n_negatives=50, exclusion_radius=0.02), train_config)
    before = evaluate_identification(module.encoder, val_loader)
    recorder = _LossRecorder()
    trainer = quiet_trainer(max_epochs=train_config.max_epochs, callbacks=[recorder], check_val_every_n_epoch=15)
    trainer.fit(module, train_loader, val_loader)
    after = evaluate_identification(module.encoder, val_loader)
    assert len(recorder.losses) == 30
    assert np.mean(recorder.losses[-4:]) < 0.7 * np.mean(recorder.losses[:4])
    assert after["id_error_m"] < 0.7 * before["id_error_m"]
    assert after["id_within_5cm"] > before["id_within_5cm"]
    metrics = trainer.callback_metrics
    for name in ("train_loss_epoch", "val_loss", "val_id_error_m", "val_id_within_2cm", "val_id_within_5cm"):
        assert name in metrics, name
    assert float(metrics["val_id_error_m"]) == pytest.approx(after["id_error_m"], rel=1e-4)
    assert float(metrics["val_id_within_5cm"]) == pytest.approx(after["id_within_5cm"], rel=1e-4)
    # The exported checkpoint reproduces the trained features.
    path = module.export_encoder(tmp_path / "encoder.safetensors", metadata={"n_train_pairs": 16})
    assert evaluate_identification(load_encoder(path, expected_config=SMALL), val_loader) == after


def test_pairs_with_colour_train_a_colour_encoder():
    pairs = synthetic_pairs(2, 100, seed=3)
    rng = np.random.default_rng(0)
    coloured = [dataclasses.replace(p, color1=rng.random((100, 3), dtype=np.float32),
                                    color2=rng.random((100, 3), dtype=np.float32)) for p in pairs]
    module = EncoderModule(dataclasses.replace(SMALL, use_color=True), InfoNCEConfig(n_negatives=20),
                           EncoderTrainConfig(batch_size=2, max_epochs=1))
    loader = make_dataloader(PairDataset(coloured, AugmentationConfig(), 0), 2, True, 0, 0)
    assert next(iter(loader))["color1"].shape == (2, 100, 3)
    before = [p.detach().clone() for p in module.encoder.parameters()]
    trainer = quiet_trainer(fast_dev_run=1)
    trainer.fit(module, loader, make_dataloader(PairDataset(coloured, NO_AUG, 0), 2, False, 0, 0))
    assert torch.isfinite(trainer.callback_metrics["train_loss_step"])
    assert "val_id_error_m" in trainer.callback_metrics
    assert any(not torch.equal(a, b) for a, b in zip(before, module.encoder.parameters()))
