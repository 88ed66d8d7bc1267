"""The `evaluate` stage end to end with tiny trained policies of the three methods (real MLflow store)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from mlflow import MlflowClient

from dexknot.config import TrackParams, load_params
from dexknot.correspondence.bundle import TrainingCloud
from dexknot.pipeline import run_stage
from dexknot.training.train_policy import train_policy
from tests.conftest import REPO_ROOT
from tests.policy.demo_data import make_episode, write_encoder
from tests.stages.stage_runner import load_stage, prepare_workspace, read_json
from tests.stages.test_train_policy import TINY as TINY_POLICY
from tests.training.test_train_policy import write_tiny_store

# One seen and one unseen bag, one state, one short trial per method; perception sized like the tiny store.
TINY_EVAL = ["evaluate.bags_per_set=1", "evaluate.deformations=[HC]", "evaluate.trials=1", "evaluate.steps=10",
             "evaluate.workers=2", "demos.policy_cloud.n_points=32", "demos.policy_cloud.min_points=16",
             "demos.image_size=[24,32]", "demos.identify_cloud.n_points=128", "demos.identify_cloud.min_points=64"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("trained")
    store = write_tiny_store(root / "work")
    (root / "encoder").mkdir()
    # Recorded as trained on the clouds TINY_EVAL identifies on (params.yaml's cloud at 128 points), 96 of them.
    source = dataclasses.replace(TrackParams().cloud, n_points=128, min_points=64)
    write_encoder(root / "encoder", make_episode(2, seed=0), TrainingCloud(source, 96))
    params = load_params(prepare_params(root, TINY_POLICY + [f"policy.out_dir={root / 'policy'}",
                                                             f"policy.train.checkpoint_dir={root / 'ckpt'}",
                                                             f"policy.figures_dir={root / 'figures'}",
                                                             f"policy.snapshot_dir={root / 'snapshots'}",
                                                             "policy.train.snapshot_every_n_epochs=1"]))
    for method in ("dexknot", "dp3", "dp"):
        train_policy(params.policy, method, store, seed=0, progress=False, snapshots=method == "dexknot")
    return root


def prepare_params(root: Path, overrides: list[str]) -> Path:
    from omegaconf import OmegaConf

    path = root / "params.yaml"
    OmegaConf.save(OmegaConf.merge(OmegaConf.load(REPO_ROOT / "params.yaml"), OmegaConf.from_dotlist(overrides)), path)
    return path


def test_evaluate_stage_runs_every_method_and_writes_the_reports(trained: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    prepare_workspace(tmp_path, TINY_EVAL + [f"evaluate.policy_dir={trained / 'policy'}",
                                             f"evaluate.catalog={REPO_ROOT / 'configs' / 'bags.yaml'}",
                                             f"demos.encoder_checkpoint={trained / 'encoder' / 'encoder.safetensors'}",
                                             f"demos.reference={trained / 'encoder' / 'reference.npz'}"], monkeypatch)
    run_stage("evaluate", load_stage("evaluate").evaluate_stage, sections=("demos", "knot"))
    metrics = read_json(tmp_path / "reports" / "metrics" / "eval.json")
    assert metrics["trials"] == 10  # three policies and the two reference rows, 2 bags
    for method in ("dexknot", "dp3", "dp"):
        for split in ("seen", "unseen"):
            cell = metrics["methods"][method][split]["HC"]
            assert cell["trials"] == 1 and 0 <= cell["successes"] <= 1
            assert cell["ci95_low"] <= cell["success_rate"] <= cell["ci95_high"]
            assert set(cell["stage_reach"]) == {"S1", "S2", "S3", "S4"}
    assert metrics["methods"]["dexknot"]["seen"]["HC"]["keypoint_error_m"] > 0
    assert "keypoint_error_m" not in metrics["methods"]["dp3"]["seen"]["HC"]
    trials = read_json(tmp_path / "reports" / "eval.json")["trials"]
    assert [t["trial_id"] for t in trials][:3] == ["dexknot_bag04_HC_000", "dp3_bag04_HC_000", "dp_bag04_HC_000"]
    assert all(t["controller"]["policy_calls"] >= 1 for t in trials if t["method"] != "oracle")
    seen = (tmp_path / "reports" / "tables" / "seen.md").read_text()
    assert "| DexKnot |" in seen and "| DP3 |" in seen and "| Expert (oracle) |" in seen and "(simulated)" in seen
    assert (tmp_path / "reports" / "tables" / "unseen.md").is_file()
    for name in ("eval_success.png", "eval_stage_reach.png", "eval_rollouts.gif"):
        assert (tmp_path / "reports" / "figures" / name).stat().st_size > 1000
    assert read_json(tmp_path / "reports" / "plots" / "eval_success.json")[0]["state"] == "HC"
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    run = client.get_run(metrics["mlflow_run_id"])
    assert run.info.run_name == "evaluate"
    assert "methods.dexknot.seen.all.success_rate" in run.data.metrics


def test_learning_curve_scores_every_snapshot_on_the_same_starts_as_the_expert(trained: Path, tmp_path: Path,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    prepare_workspace(tmp_path, TINY_EVAL + ["learning_curve.trials=1", "learning_curve.deformations=[HC]",
                                             "learning_curve.bags_per_set=1",
                                             "learning_curve.workers=2", f"policy.snapshot_dir={trained / 'snapshots'}",
                                             f"evaluate.catalog={REPO_ROOT / 'configs' / 'bags.yaml'}",
                                             f"demos.encoder_checkpoint={trained / 'encoder' / 'encoder.safetensors'}",
                                             f"demos.reference={trained / 'encoder' / 'reference.npz'}"], monkeypatch)
    run_stage("learning_curve", load_stage("learning_curve").learning_curve_stage,
              sections=("evaluate", "knot", "demos"))
    metrics = read_json(tmp_path / "reports" / "metrics" / "learning_curve.json")
    # TINY_POLICY trains 2 epochs of 1 step: a snapshot after each; one seen-bag HC trial per snapshot.
    rows = metrics["curve"]["dexknot"]
    assert [(name, r["step"], r["epoch"]) for name, r in rows.items()] == [("step_0000001", 1, 1), ("step_0000002", 2, 2)]
    assert all(r["trials"] == 1 and r["val_action_mse"] > 0 for r in rows.values())
    assert metrics["reference"]["trials"] == 1 and metrics["trials_per_snapshot"] == 1
    assert metrics["final_success_rate"] == {"dexknot": rows["step_0000002"]["success_rate"]}
    assert (tmp_path / "reports" / "figures" / "policy_learning_curve.png").stat().st_size > 5000
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    history = client.get_metric_history(metrics["mlflow_run_id"], "dexknot/success_rate")
    assert sorted(m.step for m in history) == [1, 2]


def test_learning_curve_names_the_missing_snapshot_index(trained: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from dexknot.evaluation.closed_loop import EvaluationError
    from dexknot.evaluation.learning_curve import read_snapshots

    with pytest.raises(EvaluationError, match=r"dp3/snapshots.json: no snapshot was written"):
        read_snapshots(trained / "snapshots", "dp3")
    with pytest.raises(EvaluationError, match=r"nowhere/dexknot/snapshots.json: no snapshot index"):
        read_snapshots(tmp_path / "nowhere", "dexknot")
