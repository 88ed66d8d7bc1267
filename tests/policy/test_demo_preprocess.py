"""Demonstration preprocessing on small synthetic episodes written by the HDF5 writer."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from dexknot.config.encoder import EncoderParams
from dexknot.config.perception import KeypointParams, TrackerParams
from dexknot.io.demo_episode import DemoEpisodeError, read_demo_episode, write_demo_episode
from dexknot.io.demo_store import DemoStore
from dexknot.policy.demo_preprocess import DemoPreprocessError, preprocess_demos, split_episodes
from dexknot.policy.normalizer import PolicyNormalizer
from tests.policy.demo_data import (CONSTANT_JOINT, SHIFT_PX, base_metres_per_px, demos_params, make_episode,
                                    write_encoder, write_episodes)

N_EPISODES, N_STEPS = 3, 6


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("demo_root")
    paths = write_episodes(root / "demos", N_EPISODES, N_STEPS)
    (root / "encoder").mkdir()
    write_encoder(root / "encoder", read_demo_episode(paths[0]))
    return root


def _run(root: Path, out: str, **overrides) -> tuple[dict, DemoStore]:
    params = demos_params(root, out_dir=str(root / out), **overrides)
    report = preprocess_demos(params, TrackerParams(), KeypointParams(), seed=0, progress=False,
                              similarity_threshold=EncoderParams().similarity_threshold)
    return report, DemoStore.open(params.out_dir)


@pytest.fixture(scope="module")
def tracked(demo_root: Path) -> tuple[dict, DemoStore]:
    return _run(demo_root, "tracked")


def test_store_shapes_and_episode_boundaries(tracked: tuple[dict, DemoStore]) -> None:
    report, store = tracked
    n = N_EPISODES * N_STEPS
    assert store.episode_ends.tolist() == [6, 12, 18]
    assert store.data["keypoints"].shape == (n, 10, 3)
    assert store.data["keypoints_valid"].shape == (n, 10)
    assert store.data["state"].shape == store.data["action"].shape == (n, 26)
    assert store.data["pointcloud"].shape == (n, 32, 3)
    assert store.data["image"].shape == (n, 24, 32, 3) and store.data["image"].dtype == np.uint8
    assert [e["split"] for e in store.episodes].count("val") == 2
    assert store.split_indices("train") == [i for i, e in enumerate(store.episodes) if e["split"] == "train"]
    # state and action of episode 1 are exactly that episode's file contents
    episode = make_episode(N_STEPS, seed=1, deformation="HC")
    np.testing.assert_allclose(store.data["action"][store.episode_slice(1)], episode.action, rtol=1e-6)
    assert report["stats"]["episodes"] == N_EPISODES and report["stats"]["steps"] == n


def test_tracked_keypoints_follow_the_moving_bag(tracked: tuple[dict, DemoStore]) -> None:
    _, store = tracked
    motion = (N_STEPS - 1) * SHIFT_PX * base_metres_per_px()  # the blob slides towards -y in the base frame
    for index in range(N_EPISODES):
        steps = store.episode_slice(index)
        keypoints = store.data["keypoints"][steps]
        assert np.isfinite(keypoints).all()
        assert np.allclose(keypoints[0, :, 2], 0.85, atol=0.01), "identified on the blob, 10 cm above the table"
        displacement = keypoints[-1] - keypoints[0]
        np.testing.assert_allclose(displacement[:, 1], -motion, atol=0.003)
        np.testing.assert_allclose(displacement[:, [0, 2]], 0.0, atol=0.003)


def test_ground_truth_source_is_exact_and_error_report_sees_it(demo_root: Path,
                                                               tracked: tuple[dict, DemoStore]) -> None:
    report, store = _run(demo_root, "oracle", keypoint_source="ground_truth")
    truth = np.concatenate([make_episode(N_STEPS, seed=i).keypoints_3d_gt for i in range(N_EPISODES)])
    np.testing.assert_allclose(store.data["keypoints"][:], truth, atol=1e-6)
    assert report["keypoint_error"]["mean_m"] < 1e-6
    # The camera looks down on the blob's top, where its keypoints lie: it sees them, and all are valid.
    assert report["keypoint_error"]["visible_share"] > 0.9
    assert report["keypoint_error"]["valid_when_visible"] == 1.0 and report["keypoint_error"]["visible_mean_m"] < 1e-6
    tracked_error = tracked[0]["keypoint_error"]
    assert tracked_error["visible_share"] == report["keypoint_error"]["visible_share"], "visibility is the truth's"
    assert len(tracked_error["visible_curve"]) == 20
    assert tracked_error["n_episodes"] == N_EPISODES and len(tracked_error["curve_m"]) == 20
    assert tracked_error["mean_m"] > 0.001, "an untrained encoder does not find the true keypoints"


def test_reidentify_runs_the_encoder_every_step(demo_root: Path, tracked: tuple[dict, DemoStore]) -> None:
    _, store = _run(demo_root, "reidentified", keypoint_source="reidentify")
    keypoints = store.data["keypoints"][:]
    np.testing.assert_array_equal(keypoints[0], tracked[1].data["keypoints"][0])  # same identification on frame 0
    assert store.data["keypoints_valid"][:].all()
    assert np.allclose(keypoints[..., 2], 0.85, atol=0.01)


def test_normaliser_stats_round_trip_and_skip_constant_dims(tracked: tuple[dict, DemoStore]) -> None:
    _, store = tracked
    stats = store.normalizer["fields"]
    assert stats["action"]["constant"][CONSTANT_JOINT] and sum(stats["action"]["constant"]) == 1
    assert np.asarray(stats["keypoints"]["min"]).shape == (10, 3)
    assert np.asarray(stats["pointcloud"]["min"]).shape == (3,)
    normalizer = PolicyNormalizer({"action": (26,), "state": (26,), "keypoints": (10, 3)},
                                  eps=store.normalizer["eps"])
    normalizer.set_stats(store.policy_stats(["action", "state", "keypoints"]))
    train = np.concatenate([store.data["action"][store.episode_slice(i)] for i in store.split_indices("train")])
    action = torch.as_tensor(train)
    normed = normalizer["action"].normalize(action)
    assert normed.abs().max() <= 1.0 + 1e-5
    assert torch.allclose(normed[:, CONSTANT_JOINT], torch.zeros(len(train)), atol=1e-6)
    torch.testing.assert_close(normalizer["action"].unnormalize(normed), action, atol=1e-5, rtol=1e-5)


def test_output_does_not_depend_on_worker_count(demo_root: Path, tracked: tuple[dict, DemoStore]) -> None:
    _, parallel = _run(demo_root, "parallel", workers=2)
    for name, array in tracked[1].data.items():
        np.testing.assert_array_equal(parallel.data[name][:], array[:], err_msg=name)
    assert parallel.normalizer == tracked[1].normalizer


def test_split_is_seeded_and_keeps_a_train_episode() -> None:
    ids = [f"e{i}" for i in range(10)]
    first = split_episodes(ids, 0.2, seed=3)
    assert first == split_episodes(list(reversed(ids)), 0.2, seed=3)
    assert list(first.values()).count("val") == 2
    assert split_episodes(["only"], 0.5, seed=0) == {"only": "train"}
    assert list(split_episodes(ids[:2], 0.9, seed=0).values()).count("train") == 1


def test_missing_encoder_and_missing_ground_truth_are_named(demo_root: Path, tmp_path: Path) -> None:
    with pytest.raises(DemoPreprocessError, match="encoder checkpoint not found"):
        _run(demo_root, "x", encoder_checkpoint=str(tmp_path / "absent.safetensors"))
    episode = make_episode(N_STEPS, seed=0)
    write_demo_episode(tmp_path / "demos" / "real_000.hdf5",
                       type(episode)(**{**episode.__dict__, "keypoints_3d_gt": None}))
    with pytest.raises(DemoPreprocessError, match="ground_truth/keypoints_3d: missing"):
        _run(tmp_path, "y", keypoint_source="ground_truth")


def test_unsuccessful_episodes_are_left_out(demo_root: Path, tmp_path: Path) -> None:
    paths = write_episodes(tmp_path / "demos", 2, N_STEPS)
    episode = make_episode(N_STEPS, seed=7)
    failed = type(episode)(**{**episode.__dict__, "meta": replace(episode.meta, success=False)})
    write_demo_episode(tmp_path / "demos" / "episode_failed.hdf5", failed)
    encoder = {"encoder_checkpoint": str(demo_root / "encoder" / "encoder.safetensors"),
               "reference": str(demo_root / "encoder" / "reference.npz")}
    report, store = _run(tmp_path, "kept", skip_failed=True, **encoder)
    assert [e["episode_id"] for e in store.episodes] == [p.stem for p in paths]
    assert [e["episode_id"] for e in report["skipped"]] == ["episode_failed"]
    assert report["stats"]["skipped_episodes"] == 1
    _, everything = _run(tmp_path, "all", skip_failed=False, **encoder)
    assert len(everything.episodes) == 3


def test_bad_episode_stops_with_the_importer_error(demo_root: Path, tmp_path: Path) -> None:
    (tmp_path / "demos").mkdir()
    (tmp_path / "demos" / "broken.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(DemoEpisodeError, match="broken.hdf5"):
        _run(tmp_path, "z", encoder_checkpoint=str(demo_root / "encoder" / "encoder.safetensors"),
             reference=str(demo_root / "encoder" / "reference.npz"))
    (tmp_path / "empty" / "demos").mkdir(parents=True)
    with pytest.raises(DemoPreprocessError, match="no demonstration episodes"):
        _run(tmp_path / "empty", "w")
    with pytest.raises(DemoPreprocessError, match="folder not found"):
        _run(tmp_path / "absent", "v")
