"""One identification path: every user of the encoder gives it the cloud its bundle says it was trained on.

The encoder's input is caught with a forward pre-hook on the real encoder and compared with the
training distribution's definition: the record's source cloud (crop intersected with the scene
box), reduced to ``training_cloud.n_points`` by training's own uniform draw.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from dexknot.annotate.proposals import ProposalError, load_proposer, propose
from dexknot.annotate.recordings import read_first_frame
from dexknot.config.perception import KeypointParams, TrackerParams
from dexknot.core.errors import CheckpointError
from dexknot.correspondence.bundle import CONFIG_FILE, load_bundle
from dexknot.correspondence.track_pairs import subsample_index
from dexknot.perception.geometry import build_cloud
from dexknot.perception.identification_cloud import IdentificationCloudError, identification_cloud, source_params
from dexknot.perception.online_keypoints import Camera, KeypointSettings, OnlineKeypoints
from dexknot.policy.demo_preprocess import DemoPreprocessError, identify_rng, load_identifier
from tests.annotate.conftest import encoder_dir, scene_recording, small_track_params  # noqa: F401 (fixture)
from tests.policy.demo_data import (CAMERA_TO_BASE, INTRINSICS, SMALL_IDENTIFY_CLOUD, SMALL_TRAINING_CLOUD,
                                    make_episode, write_encoder)


def catch_inputs(encoder) -> list[np.ndarray]:
    """The (N, 3) clouds the encoder is called on from now on."""
    seen: list[np.ndarray] = []
    encoder.register_forward_pre_hook(lambda _module, args: seen.append(args[0][0].cpu().numpy().copy()))
    return seen


def test_the_record_defines_the_cloud_training_saw() -> None:
    episode = make_episode(2, seed=0)
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    cloud = identification_cloud(SMALL_TRAINING_CLOUD, episode.head_depth[0], None, INTRINSICS, 0.001,
                                 CAMERA_TO_BASE, rng_a, SMALL_IDENTIFY_CLOUD.workspace_min,
                                 SMALL_IDENTIFY_CLOUD.workspace_max)
    # By hand: the source cloud in the intersected box (the scene's z floor is the higher), then training's draw.
    params = dataclasses.replace(SMALL_TRAINING_CLOUD.source, workspace_min=SMALL_IDENTIFY_CLOUD.workspace_min)
    source = build_cloud(episode.head_depth[0], None, INTRINSICS, 0.001, CAMERA_TO_BASE, params, rng_b)
    kept = subsample_index(len(source.points), SMALL_TRAINING_CLOUD.n_points, rng_b)
    assert cloud.points.shape == (SMALL_TRAINING_CLOUD.n_points, 3)
    np.testing.assert_array_equal(cloud.points, source.points[kept])
    np.testing.assert_array_equal(cloud.pixel_index, source.pixel_index[kept])
    assert source_params(SMALL_TRAINING_CLOUD, [0, 0, 0.8], None).workspace_min == [0.15, 0.0, 0.8]
    with pytest.raises(IdentificationCloudError, match="does not overlap"):
        source_params(SMALL_TRAINING_CLOUD, [2.0, 0, 0], None)


@pytest.mark.parametrize("source", ["track", "reidentify"])
def test_demos_evaluation_and_runtime_identify_on_the_training_cloud(tmp_path: Path, source: str) -> None:
    # demos and evaluation load through demos.load_identifier, the runtime through deploy.load_bundle;
    # all three hand the bundle to OnlineKeypoints, whose identification is checked here.
    episode = make_episode(3, seed=0)
    encoder_path, reference_path = write_encoder(tmp_path / "encoder", episode)
    bundle = load_identifier(str(encoder_path), str(reference_path))
    seen = catch_inputs(bundle.encoder)
    settings = KeypointSettings(source, SMALL_IDENTIFY_CLOUD, TrackerParams(), KeypointParams(), 0.5)
    online = OnlineKeypoints(bundle, Camera(INTRINSICS, 0.001, CAMERA_TO_BASE), settings)
    for t in range(3):
        online.step(episode.head_rgb[t], episode.head_depth[t], identify_rng(0, "e", t))
    assert len(seen) == (3 if source == "reidentify" else 1)
    for t, cloud in enumerate(seen):
        expected = identification_cloud(bundle.training_cloud, episode.head_depth[t], None, INTRINSICS, 0.001,
                                        CAMERA_TO_BASE, identify_rng(0, "e", t), SMALL_IDENTIFY_CLOUD.workspace_min,
                                        SMALL_IDENTIFY_CLOUD.workspace_max)
        assert cloud.shape == (SMALL_TRAINING_CLOUD.n_points, 3)
        np.testing.assert_allclose(cloud, expected.points)


def test_a_user_cloud_unlike_the_training_cloud_is_refused(tmp_path: Path) -> None:
    encoder_path, reference_path = write_encoder(tmp_path / "encoder", make_episode(2, seed=0))
    bundle = load_identifier(str(encoder_path), str(reference_path))
    other = dataclasses.replace(SMALL_IDENTIFY_CLOUD, n_points=256)
    settings = KeypointSettings("track", other, TrackerParams(), KeypointParams(), 0.5)
    with pytest.raises(IdentificationCloudError, match=r"demos.identify_cloud: n_points=256 \(trained: 128\)"):
        OnlineKeypoints(bundle, Camera(INTRINSICS, 0.001, CAMERA_TO_BASE), settings)


def test_a_bundle_without_the_record_or_with_a_bad_file_name_is_refused(tmp_path: Path) -> None:
    encoder_path, reference_path = write_encoder(tmp_path / "encoder", make_episode(2, seed=0))
    renamed = encoder_path.with_name("weights.safetensors")
    renamed.write_bytes(encoder_path.read_bytes())
    with pytest.raises(DemoPreprocessError, match="must be the encoder.safetensors"):
        load_identifier(str(renamed), str(reference_path))
    config = json.loads((tmp_path / "encoder" / CONFIG_FILE).read_text())
    config["training_cloud"]["n_points"] = 64
    (tmp_path / "encoder" / CONFIG_FILE).write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="reference cloud has 96 points but the encoder was trained on 64"):
        load_bundle(tmp_path / "encoder")
    del config["training_cloud"]
    (tmp_path / "encoder" / CONFIG_FILE).write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="'training_cloud' is missing"):
        load_bundle(tmp_path / "encoder")


def test_annotation_proposals_identify_on_the_training_cloud(tmp_path: Path, encoder_dir: Path) -> None:
    track = small_track_params()
    proposer = load_proposer(encoder_dir, track, 0.5, seed=0)
    seen = catch_inputs(proposer.encoder)
    frame = read_first_frame(scene_recording(tmp_path / "bag01_VC_002"))
    propose(proposer, frame)
    assert len(seen) == 1 and seen[0].shape == (proposer.training_cloud.n_points, 3)
    with pytest.raises(ProposalError, match=r"track.cloud: n_points=256 \(trained: 512\)"):
        load_proposer(encoder_dir, dataclasses.replace(track, cloud=dataclasses.replace(track.cloud, n_points=256,
                                                                                        min_points=64)), 0.5, 0)
