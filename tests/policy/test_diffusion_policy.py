"""Diffusion policy: config, DDPM training on a memorised chunk, EMA, checkpoints, the Lightning module."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dexknot.core.errors import CheckpointError
from dexknot.policy.diffusion_policy import (DiffusionPolicy, DiffusionPolicyConfig, PolicyConfigError,
                                             PolicyObservationError)
from dexknot.training.checkpoint import load_policy, save_policy
from dexknot.training.ema import EMA, EmaConfig, ema_decay

LIMITS = np.stack([np.full(26, -3.0), np.full(26, 3.0)], axis=1)


def tiny_config(**overrides) -> DiffusionPolicyConfig:
    base = dict(d_model=32, n_layers=2, n_heads=2, keypoint_hidden=(32,), state_hidden=(32,), image_shape=(3, 32, 32),
                image_base_width=8, image_group_size=4, spatial_keypoints=4, image_feature_dim=8, n_points=64,
                unet_down_dims=(16, 32), unet_time_dim=16)
    return DiffusionPolicyConfig(**{**base, **overrides})


def make_obs(config: DiffusionPolicyConfig, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    t = config.n_obs_steps
    obs = {"state": torch.randn(batch, t, config.state_dim, generator=generator)}
    if config.obs_type == "image":
        obs["image"] = torch.randint(0, 256, (batch, t, *config.image_shape), generator=generator, dtype=torch.uint8)
    else:
        obs[config.obs_type] = torch.randn(batch, t, *config.obs_shape, generator=generator)
    if config.keypoint_validity:
        obs["keypoints_valid"] = torch.randint(0, 2, (batch, t, config.n_keypoints), generator=generator).float()
    return obs


def fitted_policy(config: DiffusionPolicyConfig, seed: int = 0) -> DiffusionPolicy:
    torch.manual_seed(seed)
    policy = DiffusionPolicy(config, LIMITS)
    obs = make_obs(config, 8, seed)
    policy.fit_normalizer({"action": torch.randn(8, config.horizon, config.action_dim), **obs})
    return policy


# config ------------------------------------------------------------------------------
def test_config_round_trip_and_validation() -> None:
    config = tiny_config(obs_type="pointcloud", n_obs_steps=2)
    data = json.loads(json.dumps(config.to_dict()))
    assert DiffusionPolicyConfig.from_dict(data) == config
    assert config.n_cond_tokens == 4
    with pytest.raises(PolicyConfigError, match="x.json.*unknown.*'n_layer'"):
        DiffusionPolicyConfig.from_dict({"n_layer": 3}, source="x.json")
    with pytest.raises(PolicyConfigError, match="'obs_type'.*one of"):
        DiffusionPolicyConfig(obs_type="rgb")
    with pytest.raises(PolicyConfigError, match="'n_action_steps'"):
        DiffusionPolicyConfig(n_action_steps=17)
    with pytest.raises(PolicyConfigError, match="'n_layers'.*expected int"):
        DiffusionPolicyConfig(n_layers="6")
    with pytest.raises(PolicyConfigError, match="joint_limits"):
        DiffusionPolicy(tiny_config(), np.zeros((25, 2)))


@pytest.mark.parametrize("obs_type,head", [("keypoints", "dit"), ("pointcloud", "dit"), ("image", "dit"),
                                           ("keypoints", "unet"), ("pointcloud", "unet")])
def test_policy_shapes_through_each_encoder(obs_type: str, head: str) -> None:
    config = tiny_config(obs_type=obs_type, head=head, n_obs_steps=2)
    policy = fitted_policy(config)
    obs = make_obs(config, 3)
    loss = policy.compute_loss({"obs": obs, "action": torch.randn(3, 16, 26)})
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in policy.encoder.parameters())
    actions = policy.eval().predict_action_chunk(obs, generator=torch.Generator().manual_seed(0), num_inference_steps=3)
    assert actions.shape == (3, 16, 26)


# training ----------------------------------------------------------------------------
def _memorise(steps: int, width: int, batch_size: int, prediction_type: str = "epsilon"
              ) -> tuple[DiffusionPolicy, list[float], dict[str, torch.Tensor], torch.Tensor]:
    """Train a small keypoint policy on one (observation, chunk) pair; returns policy, losses, obs, chunk."""
    torch.manual_seed(0)
    config = tiny_config(d_model=width, keypoint_hidden=(width,), state_hidden=(width,), dropout=0.0,
                         attn_dropout=0.0, prediction_type=prediction_type)
    policy = DiffusionPolicy(config, LIMITS)
    generator = torch.Generator().manual_seed(0)
    chunk = torch.sin(torch.linspace(0, 3, 16)[:, None] + 0.3 * torch.arange(26)[None])
    obs = make_obs(config, 1)
    policy.fit_normalizer({"action": 1.2 * chunk, **obs})
    batch = {"obs": {k: v.expand(batch_size, *v.shape[1:]) for k, v in obs.items()},
             "action": chunk.expand(batch_size, 16, 26)}
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    losses = []
    for _ in range(steps):
        loss = policy.compute_loss(batch, generator=generator)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
    return policy.eval(), losses, obs, chunk


def test_ddpm_loss_decreases_in_a_short_run() -> None:
    _, losses, _, _ = _memorise(40, width=32, batch_size=8)
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])


def test_sample_prediction_regresses_the_clean_chunk() -> None:
    _, losses, _, _ = _memorise(40, width=32, batch_size=8, prediction_type="sample")
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    # The loss is the head's output against the clean normalised chunk, not the noise (hand-computed, same draws).
    policy = fitted_policy(tiny_config(prediction_type="sample")).eval()
    obs = make_obs(policy.config, 4, seed=1)
    batch = {"obs": obs, "action": torch.randn(4, 16, 26, generator=torch.Generator().manual_seed(2))}
    loss = policy.compute_loss(batch, generator=torch.Generator().manual_seed(3))
    generator = torch.Generator().manual_seed(3)
    clean = policy.normalizer["action"].normalize(batch["action"])
    noise = torch.randn(clean.shape, generator=generator)
    timesteps = torch.randint(0, policy.config.num_train_timesteps, (4,), generator=generator)
    output = policy.predict_noise(policy.noise_scheduler.add_noise(clean, noise, timesteps), timesteps,
                                  policy.encoder(policy.normalize_obs(obs)))
    assert loss.item() == pytest.approx(torch.mean((output - clean) ** 2).item(), rel=1e-5)
    assert loss.item() != pytest.approx(torch.mean((output - noise) ** 2).item(), rel=1e-2)


@pytest.mark.slow
def test_denoised_samples_reach_a_memorised_chunk() -> None:
    policy, losses, obs, chunk = _memorise(400, width=64, batch_size=16)
    assert np.mean(losses[-20:]) < 0.1 * np.mean(losses[:20])
    samples = policy.predict_action_chunk({k: v.expand(8, *v.shape[1:]) for k, v in obs.items()},
                                          generator=torch.Generator().manual_seed(1))
    mse = torch.mean((samples - chunk) ** 2).item()
    # A zero predictor scores mean(chunk^2) = 0.5; measured after 400 steps: 0.001-0.003 over 3 seeds.
    assert mse < 0.05, mse


# EMA ---------------------------------------------------------------------------------
def test_ema_decay_schedule_hand_computed() -> None:
    config = EmaConfig(power=0.75, inv_gamma=1.0, min_decay=0.0, max_decay=0.9999)
    assert ema_decay(0, config) == 0.0
    assert ema_decay(1, config) == 0.0
    assert ema_decay(2, config) == pytest.approx(1 - 2 ** -0.75)  # 0.405396
    assert ema_decay(10, config) == pytest.approx(1 - 10 ** -0.75)  # 0.822172
    assert ema_decay(10_001, config) == pytest.approx(0.999)
    assert ema_decay(10_000_000, config) == 0.9999  # clipped to max_decay
    assert ema_decay(2, EmaConfig(min_decay=0.5)) == 0.5
    assert ema_decay(5, EmaConfig(update_after_step=4)) == 0.0
    assert ema_decay(12, EmaConfig(update_after_step=2, inv_gamma=2.0)) == pytest.approx(1 - (1 + 9 / 2) ** -0.75)
    with pytest.raises(ValueError, match="ema.power"):
        EmaConfig(power=0.0)


def test_ema_update_blends_parameters_and_copies_buffers() -> None:
    model = torch.nn.Linear(1, 1, bias=False)
    model.register_buffer("stat", torch.zeros(1))
    with torch.no_grad():
        model.weight.fill_(1.0)
    ema = EMA(model, EmaConfig())
    values = [2.0, 4.0, 8.0]
    expected = 1.0
    for step, value in enumerate(values):
        with torch.no_grad():
            model.weight.fill_(value)
            model.stat.fill_(value)
        decay = ema.update(model)
        assert decay == pytest.approx(ema_decay(step, EmaConfig()))
        expected = decay * expected + (1 - decay) * value
        assert ema.averaged.weight.item() == pytest.approx(expected)
        assert ema.averaged.stat.item() == value
    # steps 0, 1 copy (decay 0); step 2 blends with 1 - 2^-0.75
    assert expected == pytest.approx((1 - 2 ** -0.75) * 4.0 + 2 ** -0.75 * 8.0)
    assert not ema.averaged.weight.requires_grad


# checkpoints -------------------------------------------------------------------------
@pytest.mark.parametrize("obs_type", ["keypoints", "pointcloud", "image"])
def test_checkpoint_round_trip_gives_identical_actions(tmp_path: Path, obs_type: str) -> None:
    config = tiny_config(obs_type=obs_type)
    policy = fitted_policy(config).eval()
    obs = make_obs(config, 2, seed=5)
    before = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    folder = save_policy(policy, tmp_path / "ckpt", metadata={"method": obs_type})
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors", "normalizer.json"]
    loaded = load_policy(folder)
    after = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    assert torch.equal(before, after)
    assert not torch.equal(after, loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(8)))
    stats = json.loads((folder / "normalizer.json").read_text())["stats"]
    assert np.allclose(stats["action"]["min"], policy.normalizer["action"].min.numpy())


def test_checkpoint_errors_name_file_and_field(tmp_path: Path) -> None:
    folder = save_policy(fitted_policy(tiny_config()), tmp_path / "ckpt")
    config_path = folder / "config.json"
    data = json.loads(config_path.read_text())
    data["policy"]["n_layers"] = 3
    config_path.write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match="model.safetensors.*does not match"):
        load_policy(folder)
    data["policy"]["obs_type"] = "rgb"
    config_path.write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match="config.json.*'obs_type'"):
        load_policy(folder)
    folder = save_policy(fitted_policy(tiny_config()), tmp_path / "ckpt2")
    norm_path = folder / "normalizer.json"
    norm = json.loads(norm_path.read_text())
    norm["stats"]["state"]["max"][0] += 1.0
    norm_path.write_text(json.dumps(norm))
    with pytest.raises(CheckpointError, match=r"normalizer.json.*stats\['state'\]\['max'\]"):
        load_policy(folder)
    (folder / "model.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(CheckpointError, match="model.safetensors.*not a readable"):
        load_policy(folder)


# keypoint validity -------------------------------------------------------------------
def test_validity_is_passed_as_0_1_not_normalised_and_conditions_the_head() -> None:
    config = tiny_config(keypoint_validity=True, n_obs_steps=2)
    policy = fitted_policy(config).eval()
    obs = make_obs(config, 3, seed=4)
    normalised = policy.normalize_obs(obs)
    # The keypoint statistics span about [-3, 3]: normalising the flags like positions would move them off 0/1.
    assert not torch.equal(normalised["keypoints"], obs["keypoints"])
    assert torch.equal(normalised["keypoints_valid"], obs["keypoints_valid"])
    assert policy.encoder.keypoint_mlp[0].in_features == 10 * 4
    flipped = {**obs, "keypoints_valid": 1.0 - obs["keypoints_valid"]}
    # (The untrained head's chunks saturate at the joint limits: compare the conditioning tokens it reads.)
    tokens, flipped_tokens = (policy.encoder(policy.normalize_obs(o)) for o in (obs, flipped))
    assert not torch.allclose(tokens[:, 0::2], flipped_tokens[:, 0::2])
    assert torch.equal(tokens[:, 1::2], flipped_tokens[:, 1::2])


def test_a_validity_policy_refuses_an_observation_without_it() -> None:
    config = tiny_config(keypoint_validity=True)
    policy = fitted_policy(config).eval()
    obs = make_obs(config, 1)
    positions_only = {name: value for name, value in obs.items() if name != "keypoints_valid"}
    with pytest.raises(PolicyObservationError, match="missing field 'keypoints_valid'.*keypoint_validity = true"):
        policy.predict_action_chunk(positions_only)
    with pytest.raises(PolicyObservationError, match="0 or 1 per keypoint"):
        policy.predict_action_chunk({**obs, "keypoints_valid": torch.full_like(obs["keypoints_valid"], 0.5)})
    with pytest.raises(PolicyObservationError, match=r"shape \(1, 1, 9\)"):
        policy.predict_action_chunk({**obs, "keypoints_valid": obs["keypoints_valid"][..., :9]})
    # A policy trained without the channel reads positions only: the extra field changes nothing.
    plain = fitted_policy(tiny_config()).eval()
    assert torch.equal(plain.predict_action_chunk(positions_only, generator=torch.Generator().manual_seed(2)),
                       plain.predict_action_chunk(obs, generator=torch.Generator().manual_seed(2)))


def test_validity_is_only_for_keypoint_policies() -> None:
    with pytest.raises(PolicyConfigError, match="'keypoint_validity'.*unless obs_type is 'keypoints'"):
        tiny_config(obs_type="pointcloud", keypoint_validity=True)


def test_a_config_json_without_the_validity_field_loads_as_validity_off(tmp_path: Path) -> None:
    """Checkpoints and bundles written before the field existed: positions-only policies, loaded as such."""
    policy = fitted_policy(tiny_config()).eval()
    folder = save_policy(policy, tmp_path / "old")
    config_path = folder / "config.json"
    data = json.loads(config_path.read_text())
    assert data["policy"].pop("keypoint_validity") is False
    config_path.write_text(json.dumps(data))
    loaded = load_policy(folder)
    assert loaded.config.keypoint_validity is False
    obs = make_obs(loaded.config, 1, seed=3)
    assert torch.equal(loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0)),
                       policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0)))


def test_validity_checkpoint_round_trip(tmp_path: Path) -> None:
    policy = fitted_policy(tiny_config(keypoint_validity=True)).eval()
    loaded = load_policy(save_policy(policy, tmp_path / "ckpt"))
    assert loaded.config.keypoint_validity is True
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["policy"]["keypoint_validity"] is True
    obs = make_obs(loaded.config, 2, seed=6)
    assert torch.equal(loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0)),
                       policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0)))


# Lightning ---------------------------------------------------------------------------
def test_policy_module_trains_validates_and_exports_ema(tmp_path: Path) -> None:
    import pytorch_lightning as pl
    from torch.utils.data import DataLoader

    from dexknot.training.policy_module import ChunkDataset, PolicyModule, TrainConfig

    config = tiny_config()
    policy = fitted_policy(config)
    obs = make_obs(config, 12, seed=1)
    dataset = ChunkDataset(obs, torch.randn(12, 16, 26))
    module = PolicyModule(policy, TrainConfig(lr=1e-3, warmup_steps=2, val_num_inference_steps=2))
    trainer = pl.Trainer(max_steps=6, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         check_val_every_n_epoch=1, default_root_dir=tmp_path)
    trainer.fit(module, DataLoader(dataset, batch_size=4, shuffle=True), DataLoader(dataset, batch_size=6))
    assert trainer.global_step == 6
    assert int(module.ema.optimization_step) == 6
    assert "val/action_mse" in trainer.callback_metrics and "val/loss" in trainer.callback_metrics
    # The EMA copy lags the trained weights once the decay is > 0.
    trained = dict(module.policy.named_parameters())
    assert any(not torch.equal(p, trained[n]) for n, p in module.ema.averaged.named_parameters())
    folder = module.export(tmp_path / "policy", metadata={"method": "dexknot"})
    loaded = load_policy(folder)
    probe = make_obs(config, 1, seed=3)
    expected = module.eval_policy.predict_action_chunk(probe, generator=torch.Generator().manual_seed(0))
    assert torch.equal(loaded.predict_action_chunk(probe, generator=torch.Generator().manual_seed(0)), expected)
    assert json.loads((folder / "config.json").read_text())["metadata"]["global_step"] == 6
