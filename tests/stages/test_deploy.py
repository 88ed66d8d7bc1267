"""The `deploy` stage on freshly initialised real models saved through the project's save paths:
bundle, local target, MLflow registry alias; and an http target confirmed by a running runtime."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from mlflow import MlflowClient
from dexknot.deploy.bundle import BundleError, verify_bundle
from dexknot.deploy.deploy_stage import download_registered
from dexknot.deploy.releases import ReleaseStore
from dexknot.deploy.targets import LocalTarget, push
from dexknot.evaluation.eval_report import write_tables
from dexknot.pipeline import run_stage
from tests.deploy.bundle_data import make_bundle
from tests.runtime.server_process import TOKEN, ServerProcess
from tests.stages.stage_runner import load_stage, prepare_workspace, read_json


def _evaluation(root: Path) -> None:
    """reports/metrics/eval.json and reports/tables/{seen,unseen}.md as the evaluate stage writes them."""
    def cell(successes: int, trials: int) -> dict:
        return {"success_rate": successes / trials, "successes": successes, "trials": trials, "ci95_low": 0.0,
                "ci95_high": 1.0, "keypoint_error_m": 0.1, "unstable": 0,
                "stage_reach": {"S1": 1.0, "S2": 0.5, "S3": 0.0, "S4": 0.0}}

    metrics = {"methods": {method: {"seen": {"VC": cell(1, 2), "all": cell(1, 2)},
                                    "unseen": {"VC": cell(0, 2), "all": cell(0, 2)}}
                           for method in ("dexknot", "dp")}}
    (root / "reports" / "metrics").mkdir(parents=True, exist_ok=True)
    (root / "reports" / "metrics" / "eval.json").write_text(json.dumps(metrics))
    write_tables(metrics, ["VC"], root / "reports" / "tables")


def _models(root: Path, seed: int = 0) -> Path:
    """models/policy/dexknot and models/encoder in ``root`` as train_policy and train_encoder write them,
    with the evaluation results of the evaluate stage."""
    _evaluation(root)
    source = make_bundle(root / f"src{seed}", seed=seed)
    shutil.copytree(root / f"src{seed}" / "policy_export", root / "models" / "policy" / "dexknot", dirs_exist_ok=True)
    shutil.copytree(root / f"src{seed}" / "encoder", root / "models" / "encoder", dirs_exist_ok=True)
    return source


def _run(stage) -> None:
    run_stage("deploy", stage.deploy_stage, sections=("policy",))


def test_deploy_stage_local_target_and_registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    prepare_workspace(tmp_path, [], monkeypatch)
    _models(tmp_path)
    stage = load_stage("deploy")
    _run(stage)
    report = read_json(tmp_path / "reports" / "deploy.json")
    metrics = read_json(tmp_path / "reports" / "metrics" / "deploy.json")
    version = report["bundle_version"]
    assert verify_bundle(tmp_path / "models" / "bundle")["bundle_version"] == version
    store = ReleaseStore(tmp_path / "models" / "deployed")
    assert store.current.name == version and report["active_version"] == version
    assert metrics["registered_model_version"] == 1 and metrics["files"] == 7
    assert report["provenance"]["mlflow_run_ids"]["deploy"] == metrics["mlflow_run_id"]
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    production = client.get_model_version_by_alias("dexknot-policy", "production")
    assert int(production.version) == 1 and production.tags["dexknot.bundle_version"] == version
    # The registered version carries its evaluation: overall success per split and the success tables.
    assert production.tags["dexknot.eval.seen.success_rate"] == "0.5"
    assert production.tags["dexknot.eval.seen.successes"] == "1/2"
    assert production.tags["dexknot.eval.unseen.successes"] == "0/2"
    assert "## Seen bags" in production.description and "## Unseen bags" in production.description
    assert "| DexKnot | **1/2**" in production.description
    assert client.get_run(metrics["mlflow_run_id"]).data.tags["dexknot.bundle_version"] == version
    downloaded = download_registered("models:/dexknot-policy@production", tmp_path / "from_registry")
    assert verify_bundle(downloaded)["bundle_version"] == version
    with pytest.raises(BundleError, match="dexknot-policy@staging"):
        download_registered("models:/dexknot-policy@staging", tmp_path / "none")
    # New weights: a new version, the alias moves, the target keeps the old one as previous.
    _models(tmp_path, seed=1)
    _run(stage)
    second = read_json(tmp_path / "reports" / "deploy.json")
    assert second["bundle_version"] != version and second["previous_version"] == version
    assert int(client.get_model_version_by_alias("dexknot-policy", "production").version) == 2


def test_deploy_stage_refuses_a_method_without_evaluation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                          caplog: pytest.LogCaptureFixture) -> None:
    prepare_workspace(tmp_path, ["deploy.method=dp3"], monkeypatch)
    _models(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        _run(load_stage("deploy"))
    assert exit_info.value.code == 1
    assert "no evaluation of deploy.method 'dp3'" in caplog.text and "reports/metrics/eval.json" in caplog.text
    assert not (tmp_path / "models" / "deployed").exists()


def test_deploy_stage_http_target_is_confirmed_by_the_runtime(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    first = _models(tmp_path / "old")
    push(LocalTarget(tmp_path / "robot"), first)
    server = ServerProcess(tmp_path / "robot", tmp_path / "server.log")
    try:
        server.wait_ready()
        prepare_workspace(tmp_path, [f"deploy.target={server.deploy_url}", f"deploy.runtime_url={server.deploy_url}"],
                          monkeypatch)
        _models(tmp_path, seed=1)
        monkeypatch.setenv("DEXKNOT_DEPLOY_TOKEN", TOKEN)
        stage = load_stage("deploy")
        _run(stage)
        report = read_json(tmp_path / "reports" / "deploy.json")
        assert report["runtime_confirmed"] is True
        assert server.health()["bundle_version"] == report["bundle_version"]
        assert ReleaseStore(tmp_path / "robot").current.name == report["bundle_version"]
        # A local push into the folder the runtime serves, then the stage asks it to reload.
        prepare_workspace(tmp_path, [f"deploy.target={tmp_path / 'robot'}", f"deploy.runtime_url={server.deploy_url}"],
                          monkeypatch)
        _models(tmp_path, seed=2)
        _run(stage)
        reloaded = read_json(tmp_path / "reports" / "deploy.json")
        assert reloaded["runtime_confirmed"] is True and reloaded["bundle_version"] != report["bundle_version"]
        assert server.health()["bundle_version"] == reloaded["bundle_version"]
        report = reloaded
        monkeypatch.setenv("DEXKNOT_DEPLOY_TOKEN", "not-the-token")
        with pytest.raises(SystemExit) as exit_info:
            _run(stage)
        assert exit_info.value.code == 1
        assert server.health()["bundle_version"] == report["bundle_version"]
    finally:
        server.kill()
    assert os.environ.get("DEXKNOT_DEPLOY_TOKEN") == "not-the-token"
