"""The bundle: export from real (freshly initialised) models, sha256 verification, no pickle."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import pytest

from dexknot.deploy.bundle import (MANIFEST_FILE, BundleError, _listing, content_version, load_bundle,
                                   read_manifest, verify_bundle)
from tests.deploy.bundle_data import make_bundle


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    return make_bundle(tmp_path_factory.mktemp("bundle"))


def _copy(bundle: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(bundle, tmp_path / "copy"))


def _reseal(root: Path) -> None:
    """Rewrite the manifest for the current content, as an attacker who can write the folder would."""
    manifest = read_manifest(root)
    manifest["files"] = _listing(root)
    manifest["bundle_version"] = content_version(manifest["method"], manifest["files"])
    (root / MANIFEST_FILE).write_text(json.dumps(manifest))


def test_export_is_complete_and_loads(bundle: Path) -> None:
    manifest = verify_bundle(bundle)
    assert set(manifest["files"]) == {"policy/model.safetensors", "policy/config.json", "policy/normalizer.json",
                                      "encoder/encoder.safetensors", "encoder/reference.npz", "encoder/config.json",
                                      "runtime.json"}
    assert manifest["bundle_version"].startswith("dexknot-")
    assert {"git_commit", "dvc_exp_name", "mlflow_run_ids"} <= set(manifest["provenance"])
    assert manifest["packages"]["torch"].startswith("2.")
    runtime = json.loads((bundle / "runtime.json").read_text())
    assert len(runtime["joint_names"]) == 26 and len(runtime["joint_limits"]) == 26
    assert {"tracker", "keypoints", "identify_cloud", "segmentation", "safety"} <= set(runtime)
    assert runtime["safety"]["plan_ahead_steps"] == 2  # policy.control.plan_ahead_steps, as the evaluation
    loaded = load_bundle(bundle)
    assert loaded.policy.config.obs_type == "keypoints" and loaded.encoder is not None
    assert loaded.version == manifest["bundle_version"]


def test_the_bundle_records_keypoint_validity_and_refuses_observations_without_it(bundle: Path, tmp_path: Path) -> None:
    import dataclasses

    import torch

    from dexknot.deploy.bundle import warm_up
    from dexknot.policy.diffusion_policy import PolicyObservationError
    from tests.deploy.bundle_data import TINY_POLICY

    assert json.loads((bundle / "policy" / "config.json").read_text())["policy"]["keypoint_validity"] is True
    loaded = load_bundle(bundle)
    assert loaded.policy.config.keypoint_validity is True
    assert warm_up(loaded) > 0  # the warm-up builds the observation the deployed policy reads
    positions_only = {"state": torch.zeros(1, 1, 26), "keypoints": torch.zeros(1, 1, 10, 3)}
    with pytest.raises(PolicyObservationError, match="missing field 'keypoints_valid'"):
        loaded.policy.predict_action_chunk(positions_only)
    # A bundle exported without the channel serves positions-only observations.
    plain = load_bundle(make_bundle(tmp_path, policy_config=dataclasses.replace(TINY_POLICY, keypoint_validity=False)))
    assert plain.policy.config.keypoint_validity is False and warm_up(plain) > 0
    assert plain.policy.predict_action_chunk(positions_only).shape == (1, 8, 26)


def test_same_content_same_version_other_weights_other_version(bundle: Path, tmp_path: Path) -> None:
    again = make_bundle(tmp_path / "again")
    other = make_bundle(tmp_path / "other", seed=1)
    assert read_manifest(again)["bundle_version"] == read_manifest(bundle)["bundle_version"]
    assert read_manifest(other)["bundle_version"] != read_manifest(bundle)["bundle_version"]


@pytest.mark.parametrize("name", ["policy/model.safetensors", "encoder/reference.npz", "runtime.json"])
def test_one_flipped_byte_is_rejected(bundle: Path, tmp_path: Path, name: str) -> None:
    root = _copy(bundle, tmp_path)
    data = bytearray((root / name).read_bytes())
    data[len(data) // 2] ^= 0x01
    (root / name).write_bytes(bytes(data))
    with pytest.raises(BundleError, match=f"{name}: sha256 differs"):
        load_bundle(root)


def test_missing_extra_and_linked_files_are_rejected(bundle: Path, tmp_path: Path) -> None:
    root = _copy(bundle, tmp_path)
    (root / "policy" / "normalizer.json").unlink()
    with pytest.raises(BundleError, match="normalizer.json: listed in the manifest but missing"):
        verify_bundle(root)
    root = Path(shutil.copytree(bundle, tmp_path / "extra"))
    (root / "policy" / "evil.py").write_text("print('hi')")
    with pytest.raises(BundleError, match="not listed in the manifest.*evil.py"):
        verify_bundle(root)
    root = Path(shutil.copytree(bundle, tmp_path / "link"))
    (root / "runtime.json").unlink()
    (root / "runtime.json").symlink_to(bundle / "runtime.json")
    with pytest.raises(BundleError, match="runtime.json"):
        verify_bundle(root)


class _Payload:
    """Unpickling this writes a marker file: proof that code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


@pytest.mark.parametrize("name", ["policy/model.safetensors", "encoder/encoder.safetensors", "encoder/reference.npz"])
def test_crafted_pickle_in_place_of_a_model_file_is_refused_not_executed(bundle: Path, tmp_path: Path,
                                                                        name: str) -> None:
    root = _copy(bundle, tmp_path)
    marker = tmp_path / "marker.txt"
    (root / name).write_bytes(pickle.dumps(_Payload(marker)))
    _reseal(root)  # checksums match: only the loaders stand between the payload and execution
    verify_bundle(root)
    with pytest.raises(BundleError):
        load_bundle(root)
    assert not marker.exists()


def test_a_resealed_manifest_listing_a_file_outside_the_layout_is_refused(bundle: Path, tmp_path: Path) -> None:
    # A token holder could list any file with a correct sum and have it placed under releases/.
    root = _copy(bundle, tmp_path)
    (root / "policy" / "extra.pkl").write_bytes(pickle.dumps({"a": 1}))
    _reseal(root)
    with pytest.raises(BundleError, match=r"outside the bundle layout.*policy/extra.pkl"):
        verify_bundle(root)
    root = Path(shutil.copytree(bundle, tmp_path / "half-encoder"))
    (root / "encoder" / "reference.npz").unlink()
    _reseal(root)
    with pytest.raises(BundleError, match="encoder's files all or none"):
        verify_bundle(root)
