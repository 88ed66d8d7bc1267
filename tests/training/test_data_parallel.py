"""Data-parallel training (Lightning ddp) on two CPU processes: rank 0 alone logs and writes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow import MlflowClient
from omegaconf import OmegaConf

from dexknot.core.parallel import is_training_replica
from tests.conftest import REPO_ROOT
from tests.stages.stage_runner import read_json
from tests.stages.test_train_policy import TINY
from tests.training.test_train_policy import write_tiny_store


def test_a_process_is_a_replica_when_any_rank_variable_is_not_zero(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("LOCAL_RANK", "NODE_RANK", "RANK", "SLURM_PROCID"):
        monkeypatch.delenv(name, raising=False)
    assert not is_training_replica()
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("NODE_RANK", "0")
    assert not is_training_replica()
    monkeypatch.setenv("NODE_RANK", "1")
    assert is_training_replica()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.slow
def test_the_policy_stage_trains_on_two_cpu_processes_with_one_run_and_one_output(tmp_path: Path) -> None:
    store = write_tiny_store(tmp_path / "work")
    overrides = [o for o in TINY if not o.startswith("policy.train.batch_size")]
    overrides += ["policy.train.batch_size=2", "policy.train.devices=2", "policy.train.strategy=ddp",
                  f"demos.out_dir={store}"]
    params = OmegaConf.merge(OmegaConf.load(REPO_ROOT / "params.yaml"), OmegaConf.from_dotlist(overrides))
    OmegaConf.save(params, tmp_path / "params.yaml")
    env = {k: v for k, v in os.environ.items() if k not in ("LOCAL_RANK", "NODE_RANK", "RANK", "WORLD_SIZE")}
    env.update(MLFLOW_TRACKING_URI=f"sqlite:///{tmp_path}/mlflow.db", PYTHONPATH=str(REPO_ROOT / "src"),
               MASTER_ADDR="127.0.0.1", MASTER_PORT=str(free_port()))
    done = subprocess.run([sys.executable, str(REPO_ROOT / "stages" / "train_policy.py"), "dexknot"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    metrics = read_json(tmp_path / "reports" / "metrics" / "train_policy_dexknot.json")
    # 8 training windows, 2 per batch: 4 steps an epoch on one process, 2 on each of two (a global batch of 4).
    assert metrics["train_windows"] == 8 and metrics["global_step"] == 2 * 2
    assert (tmp_path / "models" / "policy" / "dexknot" / "model.safetensors").is_file()
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    # One stage run (rank 0's) and its pipeline's parent run: the replica logged nothing.
    stages = [r for r in runs if "dexknot.stage" in r.data.tags]
    assert [r.info.run_name for r in stages] == ["train_policy@dexknot"] and len(runs) == 2
    assert stages[0].info.run_id == metrics["mlflow_run_id"]
