"""Policy training of the three methods on a small demo store, export, resume, windows."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from dexknot.config import RobotParams
from dexknot.config.encoder import EncoderParams
from dexknot.config.perception import KeypointParams, TrackerParams
from dexknot.config.policy import (PolicyMethodParams, PolicyNetworkParams, PolicyObsParams, PolicyParams,
                                   PolicyTrainParams)
from dexknot.io.demo_store import DemoStore
from dexknot.policy.demo_preprocess import preprocess_demos
from dexknot.policy.windows import WindowDataset, window_indices
from dexknot.training.checkpoint import load_policy
from dexknot.training.policy_module import PolicyModule
from dexknot.training.train_policy import SNAPSHOT_INDEX, PolicyTrainingError, train_policy
from tests.policy.demo_data import demos_params, write_episodes

TINY_NETWORK = PolicyNetworkParams(d_model=32, horizon=8, n_action_steps=4, n_layers=1, n_heads=2,
                                   unet_down_dims=[16, 32], image_base_width=8, num_inference_steps=4)


def tiny_policy_params(root: Path, **train) -> PolicyParams:
    knobs = {"epochs": 2, "batch_size": 8, "warmup_steps": 2, "max_val_batches": 1, "plot_windows": 2,
             "val_num_inference_steps": 4, "accelerator": "cpu", "checkpoint_dir": str(root / "checkpoints"), **train}
    return PolicyParams(network=TINY_NETWORK, train=PolicyTrainParams(**knobs),
                        dp3=PolicyMethodParams("pointcloud", "unet"), out_dir=str(root / "policy"),
                        metrics_dir=str(root / "metrics"), figures_dir=str(root / "figures"),
                        snapshot_dir=str(root / "snapshots"))


def write_tiny_store(root: Path, n_episodes: int = 3, n_steps: int = 12) -> Path:
    """A demo store from synthetic episodes (ground-truth keypoints: no encoder needed)."""
    write_episodes(root / "demos", n_episodes, n_steps)
    params = demos_params(root, keypoint_source="ground_truth", out_dir=str(root / "store"))
    preprocess_demos(params, TrackerParams(), KeypointParams(), seed=0, progress=False,
                     similarity_threshold=EncoderParams().similarity_threshold)
    return Path(params.out_dir)


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_store(tmp_path_factory.mktemp("store"))


def test_windows_pad_at_episode_boundaries() -> None:
    obs, act = window_indices(np.array([5, 12]), [0, 1], n_obs_steps=2, horizon=4, n_action_steps=2)
    assert obs.shape == (3 + 5, 2) and act.shape == (8, 4)
    assert obs[0].tolist() == [0, 0] and act[0].tolist() == [0, 1, 2, 3]
    assert act[2].tolist() == [2, 3, 4, 4], "the last action is held past the episode end"
    assert obs[3].tolist() == [5, 5] and act[-1].tolist() == [9, 10, 11, 11]
    short_obs, short_act = window_indices(np.array([2]), [0], n_obs_steps=1, horizon=4, n_action_steps=2)
    assert short_obs.tolist() == [[0]] and short_act.tolist() == [[0, 1, 1, 1]]


@pytest.mark.parametrize(("obs_type", "shape"), [("keypoints", (1, 10, 3)), ("pointcloud", (1, 32, 3)),
                                                 ("image", (1, 3, 24, 32))])
def test_window_items_have_policy_shapes(store_dir: Path, obs_type: str, shape: tuple[int, ...]) -> None:
    store = DemoStore.open(store_dir)
    data = WindowDataset(store, store.split_indices("train"), obs_type, n_obs_steps=1, horizon=8, n_action_steps=4)
    item = data[len(data) - 1]
    assert tuple(item["obs"][obs_type].shape) == shape and tuple(item["obs"]["state"].shape) == (1, 26)
    assert tuple(item["action"].shape) == (8, 26)
    assert len(data) == len(store.split_indices("train")) * (12 - 8 + 4)
    last = store.episode_slice(store.split_indices("train")[-1])
    np.testing.assert_allclose(item["action"][-1].numpy(), store.data["action"][last.stop - 1], rtol=1e-6)


def test_keypoint_windows_carry_the_stores_validity_flags(store_dir: Path, tmp_path: Path) -> None:
    import shutil

    import zarr

    # The ground-truth store is all valid: mark a pattern of keypoints stale so the flags must be read, not assumed.
    copy = tmp_path / "store"
    shutil.copytree(store_dir, copy)
    flags = zarr.open_group(copy / "replay.zarr", mode="r+")["data"]["keypoints_valid"]
    pattern = (np.arange(flags.shape[0])[:, None] + np.arange(10)[None]) % 3 != 0
    flags[:] = pattern
    store = DemoStore.open(copy)
    data = WindowDataset(store, store.split_indices("train"), "keypoints", n_obs_steps=2, horizon=8,
                         n_action_steps=4)
    assert not pattern.all() and pattern.any()
    for index in (0, 3, len(data) - 1):
        valid = data[index]["obs"]["keypoints_valid"]
        assert valid.dtype == torch.float32 and tuple(valid.shape) == (2, 10)
        np.testing.assert_array_equal(valid.numpy(), pattern[data.obs_index[index]].astype(np.float32))
    assert "keypoints_valid" not in WindowDataset(store, [0], "pointcloud", 1, 8, 4)[0]["obs"]


def test_the_validity_knob_reaches_the_exported_policy(store_dir: Path, tmp_path: Path) -> None:
    for on in (True, False):
        params = replace(tiny_policy_params(tmp_path / str(on), epochs=1), obs=PolicyObsParams(keypoint_validity=on))
        train_policy(params, "dexknot", store_dir, seed=0, progress=False)
        exported = load_policy(tmp_path / str(on) / "policy" / "dexknot")
        assert exported.config.keypoint_validity is on
        assert exported.encoder.keypoint_mlp[0].in_features == 10 * (4 if on else 3)
    train_policy(tiny_policy_params(tmp_path / "dp3", epochs=1), "dp3", store_dir, seed=0, progress=False)
    assert load_policy(tmp_path / "dp3" / "policy" / "dp3").config.keypoint_validity is False


def test_the_prediction_type_reaches_the_exported_policy(store_dir: Path, tmp_path: Path) -> None:
    for kind in ("sample", "epsilon"):
        params = replace(tiny_policy_params(tmp_path / kind, epochs=1),
                         dexknot=PolicyMethodParams("keypoints", "dit", kind))
        train_policy(params, "dexknot", store_dir, seed=0, progress=False)
        exported = load_policy(tmp_path / kind / "policy" / "dexknot")
        assert exported.config.prediction_type == kind
        assert exported.noise_scheduler.config.prediction_type == kind
        assert exported.inference_scheduler.config.prediction_type == kind


@pytest.mark.parametrize("method", ["dexknot", "dp3", "dp"])
def test_each_method_trains_validates_and_exports(store_dir: Path, tmp_path: Path, method: str) -> None:
    params = tiny_policy_params(tmp_path)
    metrics = train_policy(params, method, store_dir, seed=0, resolved={"note": "test"}, progress=False,
                           robot=RobotParams())
    assert metrics["global_step"] == 2 * 1 and metrics["train_windows"] == 8 and metrics["val_windows"] == 16
    for split in ("train", "val"):  # the synthetic hands close somewhere in every episode
        reading = metrics[f"pinch_{split}"]
        assert reading["hands"] >= 1 and 0 < reading["mean_m"] <= reading["max_m"] < 2.0, reading
    assert np.isfinite(metrics["val_action_mse"]) and np.isfinite(metrics["train_loss"])
    assert metrics["train_samples_per_s"] > 0
    assert (tmp_path / "figures" / f"policy_{method}_samples.png").stat().st_size > 5000
    exported = load_policy(tmp_path / "policy" / method)
    config = json.loads((tmp_path / "policy" / method / "config.json").read_text())
    assert config["metadata"]["method"] == method and config["metadata"]["params"] == {"note": "test"}
    assert exported.config.obs_type == {"dexknot": "keypoints", "dp3": "pointcloud", "dp": "image"}[method]
    assert exported.config.image_crop_fraction == TINY_NETWORK.image_crop_fraction == 0.9  # DP's crop (params)
    store = DemoStore.open(store_dir)
    stats = store.normalizer["fields"]["action"]
    np.testing.assert_allclose(exported.normalizer["action"].min.numpy(), stats["min"], rtol=1e-6)
    data = WindowDataset(store, [0], exported.config.obs_type, 1, 8, 4)
    obs = {name: value[None] for name, value in data[0]["obs"].items()}
    first = exported.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))
    second = exported.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(first, second)
    assert first.shape == (1, 8, 26)


def test_a_run_interrupted_mid_way_resumes_from_its_last_finished_epoch(store_dir: Path, tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """One step per epoch: the fit dies in its third epoch; the rerun continues from the second, not from 0."""
    step = PolicyModule.training_step

    def dies_in_the_third_epoch(self, batch, batch_idx):
        if self.trainer.current_epoch == 2:
            raise RuntimeError("machine lost")
        return step(self, batch, batch_idx)

    monkeypatch.setattr(PolicyModule, "training_step", dies_in_the_third_epoch)
    with pytest.raises(RuntimeError, match="machine lost"):
        train_policy(tiny_policy_params(tmp_path, epochs=4), "dexknot", store_dir, seed=0, progress=False)
    saved = torch.load(tmp_path / "checkpoints" / "dexknot" / "last.ckpt", weights_only=False)
    assert saved["global_step"] == 2 and saved["epoch"] == 1, "every finished epoch leaves a resumable checkpoint"
    monkeypatch.setattr(PolicyModule, "training_step", step)
    resumed = train_policy(tiny_policy_params(tmp_path, epochs=4), "dexknot", store_dir, seed=0, progress=False)
    assert resumed["resumed"] and resumed["global_step"] == 4
    checkpoints = list((tmp_path / "checkpoints" / "dexknot").glob("*.ckpt"))
    assert len(checkpoints) == 1, "one checkpoint kept, not one per epoch"


def test_resume_continues_the_same_run_only(store_dir: Path, tmp_path: Path) -> None:
    first = train_policy(tiny_policy_params(tmp_path, epochs=1), "dexknot", store_dir, seed=0, progress=False)
    assert not first["resumed"] and first["global_step"] == 1
    longer = train_policy(tiny_policy_params(tmp_path, epochs=2), "dexknot", store_dir, seed=0, progress=False)
    assert longer["resumed"] and longer["global_step"] == 2
    # A rerun of the finished run trains nothing and still reports the same validation error.
    again = train_policy(tiny_policy_params(tmp_path, epochs=2), "dexknot", store_dir, seed=0, progress=False)
    assert again["resumed"] and again["global_step"] == 2
    assert again["val_action_mse"] == pytest.approx(longer["val_action_mse"], rel=1e-4)
    changed = train_policy(tiny_policy_params(tmp_path, epochs=2, lr=5e-4), "dexknot", store_dir, seed=0,
                           progress=False)
    assert not changed["resumed"] and changed["global_step"] == 2


def test_snapshots_are_the_ema_policy_after_each_period_and_the_last_epoch(store_dir: Path, tmp_path: Path) -> None:
    params = tiny_policy_params(tmp_path, epochs=3, snapshot_every_n_epochs=2)
    train_policy(params, "dexknot", store_dir, seed=0, progress=False, snapshots=True)
    index = json.loads((tmp_path / "snapshots" / "dexknot" / SNAPSHOT_INDEX).read_text())["snapshots"]
    # Every 2 epochs and after the last (3 epochs of 1 step): steps 2 and 3, each with its epoch's val error.
    assert [(e["step"], e["epoch"]) for e in index] == [(2, 2), (3, 3)]
    assert all(e["val_action_mse"] is not None and e["val_action_mse"] > 0 for e in index)
    last = tmp_path / "snapshots" / "dexknot" / index[-1]["path"]
    assert (last / "model.safetensors").read_bytes() == (tmp_path / "policy" / "dexknot" / "model.safetensors").read_bytes()
    assert json.loads((last / "config.json").read_text())["metadata"]["global_step"] == 3
    # A resumed run with nothing left to train (dvc repro --force) publishes the same snapshots again.
    (tmp_path / "snapshots").rename(tmp_path / "first")
    assert train_policy(params, "dexknot", store_dir, seed=0, progress=False, snapshots=True)["resumed"]
    assert (last / "model.safetensors").read_bytes() == (tmp_path / "first" / "dexknot" / index[-1]["path"] /
                                                         "model.safetensors").read_bytes()
    # Not asked (another method, or the knob at 0): an empty index, and earlier snapshots cleared.
    train_policy(replace(params, train=replace(params.train, lr=5e-4)), "dexknot", store_dir, seed=0, progress=False)
    assert json.loads((tmp_path / "snapshots" / "dexknot" / SNAPSHOT_INDEX).read_text()) == {"snapshots": []}
    assert not last.exists()


def test_same_seed_gives_identical_weights(store_dir: Path, tmp_path: Path) -> None:
    for name in ("a", "b"):
        params = tiny_policy_params(tmp_path / name, epochs=1)
        train_policy(replace(params, out_dir=str(tmp_path / "out" / name)), "dexknot", store_dir, seed=5,
                     progress=False)
    assert (tmp_path / "out" / "a" / "dexknot" / "model.safetensors").read_bytes() == \
        (tmp_path / "out" / "b" / "dexknot" / "model.safetensors").read_bytes()


def test_unknown_method_is_refused(store_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(PolicyTrainingError, match="unknown policy method 'pi0'"):
        train_policy(tiny_policy_params(tmp_path), "pi0", store_dir, seed=0, progress=False)
