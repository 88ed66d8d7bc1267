"""The `train_policy@<method>` stage script on a small demo store (run_stage, real MLflow store)."""

from __future__ import annotations

from pathlib import Path

import pytest
from mlflow import MlflowClient

from dexknot.pipeline import run_stage
from tests.stages.stage_runner import load_stage, prepare_workspace, read_json
from tests.training.test_train_policy import write_tiny_store

TINY = ["policy.network.d_model=32", "policy.network.horizon=8", "policy.network.n_action_steps=4",
        "policy.network.n_layers=1", "policy.network.n_heads=2", "policy.network.unet_down_dims=[16,32]",
        "policy.network.image_base_width=8", "policy.network.num_inference_steps=4", "policy.train.epochs=2",
        "policy.train.batch_size=8", "policy.train.warmup_steps=2", "policy.train.max_val_batches=1",
        "policy.train.val_num_inference_steps=4", "policy.train.accelerator=cpu"]


def test_train_policy_stage_logs_to_mlflow_and_writes_outputs(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    store = write_tiny_store(tmp_path / "work")
    prepare_workspace(tmp_path, TINY + [f"demos.out_dir={store}", "mlflow.system_metrics_interval_s=0.2"],
                      monkeypatch)
    stage = load_stage("train_policy")
    stage.main(["train_policy.py", "dp3"])
    metrics = read_json(tmp_path / "reports" / "metrics" / "train_policy_dp3.json")
    assert metrics["global_step"] == 2 and metrics["val_action_mse"] > 0
    assert (tmp_path / "models" / "policy" / "dp3" / "model.safetensors").is_file()
    assert (tmp_path / "models" / "policy_checkpoints" / "dp3" / "last.ckpt").is_file()
    assert (tmp_path / "reports" / "figures" / "policy_dp3_samples.png").is_file()
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    run = client.get_run(metrics["mlflow_run_id"])
    assert run.info.run_name == "train_policy@dp3" and run.data.tags["dexknot.method"] == "dp3"
    assert run.data.params["policy.dp3.obs_type"] == "pointcloud"
    assert len(client.get_metric_history(run.info.run_id, "train/loss")) == 2
    assert "val/action_mse" in run.data.metrics
    # The pinch reading (robot params from the stage's params: logged with it) is in the file and in MLflow.
    assert metrics["pinch_val"]["hands"] >= 1 and run.data.metrics["pinch_val.mean_m"] == metrics["pinch_val"]["mean_m"]
    assert run.data.params["robot.grasp_close"] == "0.6"
    # The training stage samples the machine's load and logs the replay store it read as a dataset.
    assert "system/cpu_utilization_percentage" in run.data.metrics
    (replay,) = [d for d in run.inputs.dataset_inputs if d.dataset.name == "replay"]
    assert replay.dataset.source_type == "local"
    parent = client.get_run(run.data.tags["mlflow.parentRunId"])
    assert parent.info.run_name == "workspace"  # no git checkout in tmp_path: the workspace pipeline run
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "policy")}
    assert "policy/model.safetensors" in artifacts


def test_train_policy_stage_refuses_unknown_method_and_missing_store(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    prepare_workspace(tmp_path, TINY, monkeypatch)
    stage = load_stage("train_policy")
    with pytest.raises(SystemExit, match="usage"):
        stage.main(["train_policy.py", "pi0"])
    with pytest.raises(SystemExit) as exit_info:
        run_stage("train_policy@dexknot", lambda params, run: stage.train_policy_stage(params, run, "dexknot"),
                  section="policy", metrics_path=lambda params: stage.metrics_file(params, "dexknot"))
    assert exit_info.value.code == 1 and "demo store not found" in caplog.text
