"""The train_encoder stage's work on a small synthetic track store: outputs, reference round
trip, resume, checkpoint mismatch, and the errors for unusable inputs."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest

from dexknot.config import load_params
from dexknot.core.errors import CheckpointError
from dexknot.correspondence.bundle import CONFIG_FILE, REFERENCE_FILE, WEIGHTS_FILE, load_bundle
from dexknot.correspondence.identification import ReferenceObservation, identify_keypoints
from dexknot.correspondence.track_pairs import EncoderDataError, load_track_frames
from dexknot.training.encoder_stage import run_train_encoder
from dexknot.training.train_encoder import RUN_FILE, model_config
from tests.conftest import REPO_ROOT
from tests.correspondence.track_fixture import write_pair_list, write_track_store

TINY_MODEL = ["encoder.model.feature_dim=16", "encoder.model.n_points=128", "encoder.model.sa_npoints=[32,8]",
              "encoder.model.sa_radii=[0.2,0.4]", "encoder.model.sa_nsamples=[8,8]",
              "encoder.model.sa_mlps=[[16],[32]]", "encoder.model.fp_mlps=[[16],[32]]",
              "encoder.model.head_hidden=16", "encoder.loss.n_negatives=20", "encoder.max_epochs=2",
              "encoder.batch_size=8", "encoder.report_frames_per_video=3", "encoder.threads=1"]


def tiny_params(tmp_path, *extra):
    overrides = [f"track.out_dir={tmp_path / 'tracks'}", f"pairs.out_dir={tmp_path / 'pairs'}",
                 f"encoder.out_dir={tmp_path / 'models/encoder'}", f"encoder.checkpoint_dir={tmp_path / 'ckpt'}",
                 f"encoder.report={tmp_path / 'reports/encoder.json'}", f"encoder.figures_dir={tmp_path / 'figures'}",
                 *TINY_MODEL, *extra]
    return load_params(REPO_ROOT / "params.yaml", overrides)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    logging.getLogger("pytorch_lightning").setLevel(logging.WARNING)
    root = tmp_path_factory.mktemp("stage")
    write_pair_list(write_track_store(root / "tracks"), root / "pairs", p_m=0.3)
    params = tiny_params(root)
    return root, params, run_train_encoder(params, seed=3, progress=False)


def test_stage_writes_bundle_report_and_figures(trained):
    root, params, metrics = trained
    for name in (WEIGHTS_FILE, REFERENCE_FILE, CONFIG_FILE):
        assert (root / "models/encoder" / name).is_file()
    for name in ("encoder_feature_field.png", "encoder_identification.png"):
        assert (root / "figures" / name).stat().st_size > 5_000
    report = json.loads((root / "reports/encoder.json").read_text())
    assert set(report["held_out"]) == {"TF", "VC", "all"}
    assert len(report["history"]) == metrics["epochs_run"] == 2
    for group in ("TF", "VC", "all"):
        for method in ("learned", "geometric"):
            entry = metrics["held_out"][group][method]
            assert entry["n_keypoints"] > 0 and 0 <= entry["within_2cm"] <= entry["within_5cm"] <= 1
            assert entry["mean_error_cm"] >= 0
    config = json.loads((root / "models/encoder" / CONFIG_FILE).read_text())
    assert config["reference"]["video_id"] not in config["training"]["held_out_videos"]
    assert config["encoder"]["model"]["feature_dim"] == 16
    assert json.loads((root / "ckpt" / RUN_FILE).read_text())["completed"] is True


def test_reference_observation_round_trips_and_identifies_itself(trained):
    root, params, _ = trained
    bundle = load_bundle(root / "models/encoder", expected=model_config(params.encoder))
    ref = bundle.config["reference"]
    _, frames = load_track_frames(root / "tracks", 128, seed=3, frames={ref["video_id"]: [ref["frame"]]})
    frame = frames[(ref["video_id"], ref["frame"])]
    np.testing.assert_array_equal(bundle.reference.cloud, frame.cloud)
    np.testing.assert_allclose(bundle.reference.cloud[bundle.reference.keypoint_idx], ref["keypoints_3d"], atol=1e-6)
    again = ReferenceObservation.from_encoder(bundle.encoder, frame.cloud, frame.keypoint_idx)
    np.testing.assert_allclose(again.keypoint_features, bundle.reference.keypoint_features, atol=1e-5)
    found = identify_keypoints(bundle.encoder, bundle.reference, frame.cloud, 0.5)
    np.testing.assert_array_equal(found.point_index, bundle.reference.keypoint_idx)


def test_bundle_of_another_architecture_fails_naming_the_mismatch(trained):
    root, params, _ = trained
    other = dataclasses.replace(model_config(params.encoder), feature_dim=32)
    with pytest.raises(CheckpointError, match="feature_dim: checkpoint has 16, expected 32"):
        load_bundle(root / "models/encoder", expected=other)
    with pytest.raises(CheckpointError, match="config.json: missing"):
        load_bundle(root / "nowhere")


def test_interrupted_run_resumes_and_changed_params_start_afresh(trained, tmp_path):
    root, params, _ = trained
    first = {name: (root / "models/encoder" / name).read_bytes() for name in (WEIGHTS_FILE, REFERENCE_FILE, CONFIG_FILE)}
    run_file = root / "ckpt" / RUN_FILE
    state = json.loads(run_file.read_text())
    run_file.write_text(json.dumps({**state, "completed": False}))
    resumed = run_train_encoder(params, seed=3, progress=False)
    # Resumed from last.ckpt at the final epoch: nothing left to train, same model.
    assert resumed["resumed"] == 1 and resumed["held_out"] == trained[2]["held_out"]
    assert json.loads(run_file.read_text())["completed"] is True
    fresh = run_train_encoder(params, seed=3, progress=False)
    assert fresh["resumed"] == 0 and fresh["held_out"] == trained[2]["held_out"]
    # A fresh run with the same params and data writes byte-identical outputs.
    for name, data in first.items():
        assert (root / "models/encoder" / name).read_bytes() == data, name


def test_the_resume_checkpoint_is_the_last_epoch_not_the_best(trained, tmp_path):
    """An epoch that does not improve the held-out error still moves last.ckpt forward: a resume continues
    from where training stopped, not from the best epoch."""
    import torch

    root = trained[0]
    params = tiny_params(tmp_path, f"track.out_dir={root / 'tracks'}", f"pairs.out_dir={root / 'pairs'}",
                         "encoder.optim.lr=1e-7", "encoder.max_epochs=3")  # too small a step to improve
    report = run_train_encoder(params, seed=3, progress=False)
    last = torch.load(tmp_path / "ckpt" / "last.ckpt", map_location="cpu", weights_only=False)
    assert report["best_epoch"] < 2, "the probe needs an epoch after the best"
    assert last["epoch"] == 2


def test_no_valid_pair_fails_with_a_clear_message(tmp_path):
    write_track_store(tmp_path / "tracks", bags=("b1", "b2"))
    write_pair_list(tmp_path / "tracks", tmp_path / "pairs", p_m=1.0)
    # Excluding every deformation from training leaves no usable pair.
    params = tiny_params(tmp_path, "encoder.exclude_deformations=[VC,TF]")
    with pytest.raises(EncoderDataError, match="no valid training pair"):
        run_train_encoder(params, seed=0, progress=False)


def test_missing_pair_list_and_missing_colour_are_refused(tmp_path):
    write_track_store(tmp_path / "tracks", bags=("b1", "b2"))
    with pytest.raises(EncoderDataError, match="pairs.npz: pair list not found"):
        run_train_encoder(tiny_params(tmp_path), seed=0, progress=False)
    write_pair_list(tmp_path / "tracks", tmp_path / "pairs", p_m=0.3)
    with pytest.raises(EncoderDataError, match="no cloud_rgb array, but encoder.model.use_color=true"):
        run_train_encoder(tiny_params(tmp_path, "encoder.model.use_color=true"), seed=0, progress=False)


def test_colour_input_trains_from_cloud_rgb(tmp_path):
    write_track_store(tmp_path / "tracks", bags=("b1", "b2"), with_color=True)
    write_pair_list(tmp_path / "tracks", tmp_path / "pairs", p_m=0.3)
    params = tiny_params(tmp_path, "encoder.model.use_color=true", "encoder.max_epochs=1")
    metrics = run_train_encoder(params, seed=0, progress=False)
    assert metrics["held_out"]["all"]["learned"]["n_keypoints"] > 0
    assert load_bundle(tmp_path / "models/encoder").encoder.config.use_color
