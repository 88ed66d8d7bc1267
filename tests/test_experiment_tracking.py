"""dexknot.experiment_tracking against real MLflow stores (sqlite file, `mlflow server`) and real DVC."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from dexknot import experiment_tracking as tracking

SRC_DIR = Path(tracking.__file__).resolve().parents[1]
# Bounds for the server test: ~6 s start measured here, generous for a loaded CI box.
SERVER_START_TIMEOUT_S = 60.0
SERVER_STOP_TIMEOUT_S = 20.0
HTTP_TIMEOUT_S = 10.0
DVC_TIMEOUT_S = 180.0

DVC_ENV = ("DVC_EXP_NAME", "DVC_EXP_BASELINE_REV", "DVC_ROOT", "DVC_STAGE")


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    """Tests must not inherit a tracking URI or DVC experiment of the shell running pytest."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    for key in DVC_ENV:
        monkeypatch.delenv(key, raising=False)


def _git(repo: Path, *args: str) -> str:
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    proc = subprocess.run(["git", *args], cwd=repo, env=env, capture_output=True, text=True, check=True,
                          timeout=60)
    return proc.stdout.strip()


@pytest.fixture(scope="module")
def repo(tmp_path_factory) -> Path:
    """A git repository with one commit and a `.dvc` directory; the default store lands in it.

    Module-scoped: creating the MLflow sqlite schema costs ~2 s, tests use their own experiments.
    """
    root = tmp_path_factory.mktemp("repo")
    (root / ".dvc").mkdir()
    _git(root, "init", "-q")
    (root / "README").write_text("x\n")
    _git(root, "add", "README")
    _git(root, "commit", "-qm", "init")
    return root


def _client(uri: str):
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=uri)


def test_stage_run_logs_params_metrics_tags_artifacts(repo, monkeypatch):
    monkeypatch.setenv("DVC_EXP_NAME", "exp-alpha")
    monkeypatch.setenv("DVC_EXP_BASELINE_REV", "0123abcd")
    monkeypatch.setenv("DVC_STAGE", "train")
    artifact = repo / "out" / "report.txt"
    artifact.parent.mkdir()
    artifact.write_text("hello\n")
    params = {"encoder": {"lr": 1e-3, "dims": [64, 128], "act": None}, "seed": 7, "use_depth": True}

    with tracking.stage_run("train", params, experiment="roundtrip", repo_root=repo) as run:
        run.log_metrics({"loss": 2.0, "val": {"pck": np.float32(0.5)}}, step=0)
        run.log_metrics({"loss": 1.0}, step=1)
        run.log_artifact(artifact, artifact_path="reports")
        run.log_dict({"a": [1, 2]}, "summary.json")
        record = run.metrics_record()

    assert run.tracking_uri == f"sqlite:///{repo / 'mlflow.db'}"
    assert (repo / "mlflow.db").is_file()
    assert record == {"mlflow_run_id": run.run_id, "mlflow_experiment_id": run.experiment_id}
    client = _client(run.tracking_uri)
    got = client.get_run(run.run_id)
    assert got.info.status == "FINISHED"
    assert got.info.run_name == "train"
    parent = client.get_run(got.data.tags["mlflow.parentRunId"])
    assert parent.info.run_name == "exp-alpha" and parent.info.status == "FINISHED"
    assert parent.data.tags["dexknot.pipeline_key"] == "exp:exp-alpha@0123abcd"
    assert parent.data.tags["dvc.exp_name"] == "exp-alpha" and "dexknot.stage" not in parent.data.tags
    assert got.data.params == {
        "encoder.lr": "0.001",
        "encoder.dims": "[64, 128]",
        "encoder.act": "null",
        "seed": "7",
        "use_depth": "True",
    }
    assert got.data.metrics == {"loss": 1.0, "val.pck": 0.5}
    assert [(m.step, m.value) for m in client.get_metric_history(run.run_id, "loss")] == [(0, 2.0), (1, 1.0)]
    tags = got.data.tags
    assert tags["dexknot.stage"] == "train"
    assert tags["dvc.exp_name"] == "exp-alpha"
    assert tags["dvc.baseline_rev"] == "0123abcd"
    assert tags["dvc.stage"] == "train"
    assert tags["mlflow.source.git.commit"] == _git(repo, "rev-parse", "HEAD")
    # Artifacts sit beside the store in the main repository, not in the working directory.
    assert client.get_experiment(run.experiment_id).artifact_location == (repo / "mlruns" / "roundtrip").as_uri()
    assert {f.path for f in client.list_artifacts(run.run_id)} == {"reports", "summary.json"}
    stored = repo / "mlruns" / "roundtrip" / run.run_id / "artifacts" / "reports" / "report.txt"
    assert stored.read_text() == "hello\n"


def test_run_name_is_stage_outside_dvc(repo):
    with tracking.stage_run("ingest", {}, experiment="plain", repo_root=repo) as run:
        pass
    got = _client(run.tracking_uri).get_run(run.run_id)
    assert got.info.run_name == "ingest"
    assert "dvc.exp_name" not in got.data.tags


def test_failed_stage_ends_failed_and_reraises(repo):
    with pytest.raises(ZeroDivisionError):
        with tracking.stage_run("fit", {"x": 1}, experiment="failing", repo_root=repo) as run:
            run.log_metrics({"loss": 3.0})
            1 / 0  # noqa: B018
    got = _client(run.tracking_uri).get_run(run.run_id)
    assert got.info.status == "FAILED"
    assert got.info.end_time is not None
    assert got.data.tags["dexknot.error"].startswith("ZeroDivisionError")
    assert got.data.metrics == {"loss": 3.0}
    # The pipeline run shows its failed stage; the next stage that succeeds makes it FINISHED again.
    parent_id = got.data.tags["mlflow.parentRunId"]
    assert _client(run.tracking_uri).get_run(parent_id).info.status == "FAILED"
    with tracking.stage_run("fit", {"x": 1}, experiment="failing", repo_root=repo) as again:
        pass
    assert _client(run.tracking_uri).get_run(parent_id).info.status == "FINISHED"
    assert _client(run.tracking_uri).get_run(again.run_id).data.tags["mlflow.parentRunId"] == parent_id


def test_log_metrics_rejects_non_scalars_naming_the_key(repo):
    with pytest.raises(TypeError, match="'eval.name'"):
        with tracking.stage_run("evaluate", {}, experiment="bad-metric", repo_root=repo) as run:
            run.log_metrics({"eval": {"name": "best"}})
    with pytest.raises(TypeError, match="'vec'"):
        with tracking.stage_run("evaluate", {}, experiment="bad-metric", repo_root=repo) as run:
            run.log_metrics({"vec": np.zeros(3)})


def test_log_artifact_missing_path_names_it(repo, tmp_path):
    missing = tmp_path / "nope.bin"
    with pytest.raises(FileNotFoundError, match="nope.bin"):
        with tracking.stage_run("export", {}, experiment="missing", repo_root=repo) as run:
            run.log_artifact(missing)


def test_existing_experiment_is_reused(repo):
    with tracking.stage_run("a", {}, experiment="shared", repo_root=repo) as first:
        pass
    with tracking.stage_run("b", {}, experiment="shared", repo_root=repo) as second:
        pass
    assert first.experiment_id == second.experiment_id
    assert first.run_id != second.run_id


def test_stages_of_one_pipeline_run_nest_under_one_parent(repo, monkeypatch):
    """Stages of one `dvc exp run` share a parent; another experiment, or a plain repro, gets its own."""
    commit = _git(repo, "rev-parse", "HEAD")
    monkeypatch.setenv("DVC_EXP_BASELINE_REV", commit)

    def stages(exp_name: str | None, names: tuple[str, ...]) -> list[str]:
        if exp_name:
            monkeypatch.setenv("DVC_EXP_NAME", exp_name)
        else:
            monkeypatch.delenv("DVC_EXP_NAME", raising=False)
            monkeypatch.delenv("DVC_EXP_BASELINE_REV", raising=False)
        ids = []
        for name in names:
            with tracking.stage_run(name, {}, experiment="nesting", repo_root=repo) as run:
                run.log_metrics({"m": 1.0})
            ids.append(run.run_id)
        return ids

    first = stages("exp-a", ("ingest", "track"))
    second = stages("exp-b", ("ingest",))
    again = stages("exp-a", ("train_encoder",))  # a later stage of exp-a (e.g. `dvc exp run` resumed)
    plain = stages(None, ("ingest",))
    client = _client(f"sqlite:///{repo / 'mlflow.db'}")
    parent_of = {run_id: client.get_run(run_id).data.tags["mlflow.parentRunId"] for run_id in
                 first + second + again + plain}
    assert parent_of[first[0]] == parent_of[first[1]] == parent_of[again[0]]
    assert len({parent_of[first[0]], parent_of[second[0]], parent_of[plain[0]]}) == 3
    names = {client.get_run(parent_of[i]).info.run_name for i in (first[0], second[0], plain[0])}
    assert names == {"exp-a", "exp-b", f"repro {commit[:8]}"}
    experiment = client.get_experiment_by_name("nesting")
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"
    children = client.search_runs([experiment.experiment_id],
                                  filter_string=f"tags.`mlflow.parentRunId` = '{parent_of[first[0]]}'")
    assert sorted(r.info.run_name for r in children) == ["ingest", "track", "train_encoder"]


def test_experiment_kind_chosen_by_the_user_is_kept(repo):
    with tracking.stage_run("a", {}, experiment="genai", repo_root=repo) as run:
        pass
    client = _client(run.tracking_uri)
    client.set_experiment_tag(run.experiment_id, "mlflow.experimentKind", "genai_development")
    with tracking.stage_run("b", {}, experiment="genai", repo_root=repo):
        pass
    assert client.get_experiment(run.experiment_id).tags["mlflow.experimentKind"] == "genai_development"


def test_input_datasets_carry_their_dvc_hash(repo, tmp_path):
    """The ingested store (an out in dvc.lock) and the demonstrations (a .dvc file) as MLflow datasets."""
    (repo / "data" / "ingested").mkdir(parents=True)
    (repo / "data" / "demos").mkdir(parents=True)
    (repo / "data" / "loose.txt").write_text("x")
    (repo / "dvc.lock").write_text(textwrap.dedent("""
        schema: '2.0'
        stages:
          ingest:
            cmd: python stages/ingest.py
            outs:
            - path: data/ingested
              hash: md5
              md5: e4a71b0dcd6ee9cebbb0b1aedd8bdda8.dir
              size: 10
        """))
    (repo / "data" / "demos.dvc").write_text("outs:\n- md5: 55902a686f3454385695cdb053d8f2c3.dir\n  path: demos\n")
    with tracking.stage_run("track", {}, experiment="datasets", repo_root=repo) as run:
        assert run.log_input_dataset("ingested", "data/ingested", repo) == "e4a71b0dcd6ee9cebbb0b1aedd8bdda8.dir"
        assert run.log_input_dataset("demonstrations", repo / "data" / "demos", repo) == (
            "55902a686f3454385695cdb053d8f2c3.dir")
        assert run.log_input_dataset("loose", "data/loose.txt", repo) is None
        with pytest.raises(FileNotFoundError, match="absent"):
            run.log_input_dataset("absent", "data/absent", repo)
    inputs = _client(run.tracking_uri).get_run(run.run_id).inputs.dataset_inputs
    by_name = {d.dataset.name: d for d in inputs}
    assert set(by_name) == {"ingested", "demonstrations", "loose"}
    assert by_name["ingested"].dataset.digest == "e4a71b0dcd6ee9cebbb0b1aedd8bdda8.dir"
    assert json.loads(by_name["ingested"].dataset.source)["uri"] == (repo / "data" / "ingested").as_uri()
    tags = {t.key: t.value for t in by_name["demonstrations"].tags}
    assert tags == {"mlflow.data.context": "input", "dvc.hash": "55902a686f3454385695cdb053d8f2c3.dir"}
    assert "dvc.hash" not in {t.key for t in by_name["loose"].tags}


def test_system_metrics_are_logged_while_the_stage_runs(repo):
    with tracking.stage_run("train_policy@dp", {}, experiment="system", repo_root=repo,
                            system_metrics_interval_s=0.2) as run:
        time.sleep(1.5)
    with tracking.stage_run("evaluate", {}, experiment="system", repo_root=repo) as quiet:
        time.sleep(0.5)
    client = _client(run.tracking_uri)
    assert "system/cpu_utilization_percentage" in client.get_run(run.run_id).data.metrics
    assert "system/system_memory_usage_megabytes" in client.get_run(run.run_id).data.metrics
    assert not [k for k in client.get_run(quiet.run_id).data.metrics if k.startswith("system/")]


def test_a_stage_shorter_than_one_sampling_interval_still_logs_its_system_metrics(repo):
    # MLflow's monitor publishes only after a whole interval: a fast stage logged none (a flaky
    # train_policy stage test on a fast CPU).
    with tracking.stage_run("train_policy@dp", {}, experiment="system", repo_root=repo,
                            system_metrics_interval_s=60.0) as run:
        pass
    metrics = _client(run.tracking_uri).get_run(run.run_id).data.metrics
    assert "system/cpu_utilization_percentage" in metrics and "system/system_memory_usage_megabytes" in metrics


def test_telemetry_defaults_only_when_unset(monkeypatch):
    monkeypatch.delenv("MLFLOW_DISABLE_TELEMETRY", raising=False)
    monkeypatch.setenv("DVC_NO_ANALYTICS", "0")
    tracking.disable_usage_reports()
    assert os.environ["MLFLOW_DISABLE_TELEMETRY"] == "true"
    assert os.environ["DVC_NO_ANALYTICS"] == "0"


@pytest.mark.parametrize(
    "inner",
    [
        ".dvc/tmp/exps/tmpab12cd34",  # dvc exp run --queue (dvc 3.67)
        ".dvc/tmp/exps/tmpab12cd34/stages/sub",  # a stage with its own wdir
        ".dvc/tmp/exps/standalone/tmpq1w2e3r4",  # dvc exp run --temp
    ],
)
def test_main_repo_root_maps_dvc_temp_workspaces(tmp_path, inner):
    main = tmp_path / "main"
    workspace = main / inner
    workspace.mkdir(parents=True)
    # The temp copy is itself a DVC+git workspace; it must not win.
    (workspace / ".dvc").mkdir()
    (workspace / ".git").mkdir()
    assert tracking.main_repo_root(workspace) == main


def test_main_repo_root_walks_up_and_reads_dvc_root(tmp_path, monkeypatch):
    main = tmp_path / "main"
    (main / ".dvc").mkdir(parents=True)
    (main / "stages" / "x").mkdir(parents=True)
    assert tracking.main_repo_root(main / "stages" / "x") == main
    monkeypatch.setenv("DVC_ROOT", str(main / ".dvc" / "tmp" / "exps" / "tmpzz"))
    assert tracking.main_repo_root() == main
    monkeypatch.delenv("DVC_ROOT")
    monkeypatch.chdir(main / "stages")
    assert tracking.main_repo_root() == main


def test_main_repo_root_outside_any_repo_raises(tmp_path):
    lonely = tmp_path / "lonely"
    lonely.mkdir()
    if any((p / m).exists() for p in (lonely, *lonely.parents) for m in (".dvc", ".git")):
        pytest.skip("the temporary directory lies inside a repository")
    with pytest.raises(tracking.TrackingError, match="lonely"):
        tracking.main_repo_root(lonely)


def test_resolve_tracking_uri(tmp_path, monkeypatch):
    main = tmp_path / "main"
    queued = main / ".dvc" / "tmp" / "exps" / "tmp1234"
    queued.mkdir(parents=True)
    assert tracking.resolve_tracking_uri(queued) == f"sqlite:///{main}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert tracking.resolve_tracking_uri(queued) == "http://127.0.0.1:5000"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///stores/m.db?timeout=30")
    assert tracking.resolve_tracking_uri(queued) == f"sqlite:///{main}/stores/m.db?timeout=30"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/abs.db")
    assert tracking.resolve_tracking_uri(queued) == f"sqlite:///{tmp_path}/abs.db"
    assert tracking.resolve_artifact_location(f"sqlite:///{tmp_path}/abs.db", "dex knot/v1") == (
        tmp_path / "mlruns" / "dex_knot_v1"
    ).as_uri()
    assert tracking.resolve_artifact_location("http://127.0.0.1:5000", "dexknot") is None


def test_flatten_params():
    flat = tracking.flatten_params(
        {"encoder": {"lr": 0.1, "layers": {"n": 2}, "sizes": (1, 2)}, "name": "x", "empty": {},
         "seed": np.int64(3), "arr": np.arange(3), "none": None}
    )
    assert flat == {
        "encoder.lr": 0.1,
        "encoder.layers.n": 2,
        "encoder.sizes": "[1, 2]",
        "name": "x",
        "empty": "{}",
        "seed": 3,
        "arr": "[0, 1, 2]",
        "none": "null",
    }
    assert tracking.flatten_params({"a": 1}, prefix="stage") == {"stage.a": 1}


def test_flatten_params_respects_mlflow_value_limit():
    from mlflow.utils.validation import MAX_PARAM_VAL_LENGTH

    flat = tracking.flatten_params({"long": list(range(5000))})
    assert len(flat["long"]) == MAX_PARAM_VAL_LENGTH
    assert flat["long"].endswith("...")


def test_flatten_params_collision_names_the_key():
    with pytest.raises(ValueError, match="'a.b'"):
        tracking.flatten_params({"a.b": 1, "a": {"b": 2}})


def test_lightning_logger_writes_into_the_stage_run(repo):
    import torch
    from pytorch_lightning import LightningModule, Trainer
    from torch.utils.data import DataLoader, TensorDataset

    class Tiny(LightningModule):
        def __init__(self):
            super().__init__()
            self.layer = torch.nn.Linear(2, 1)

        def training_step(self, batch, batch_idx):
            x, y = batch
            loss = torch.nn.functional.mse_loss(self.layer(x), y)
            self.log("train_loss", loss)
            return loss

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    torch.manual_seed(0)
    data = DataLoader(TensorDataset(torch.randn(4, 2), torch.randn(4, 1)), batch_size=4)
    with tracking.stage_run("train", {"lr": 0.1}, experiment="lightning", repo_root=repo) as run:
        pl_logger = tracking.lightning_logger(run)
        assert pl_logger.run_id == run.run_id
        pl_logger.log_metrics({"direct": 5.0}, step=3)
        trainer = Trainer(
            max_epochs=1, limit_train_batches=1, logger=pl_logger, log_every_n_steps=1,
            enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
            accelerator="cpu", devices=1,
        )
        trainer.fit(Tiny(), data)
        run.log_metrics({"after_fit": 1.0})
    client = _client(run.tracking_uri)
    got = client.get_run(run.run_id)
    assert {"direct", "train_loss", "after_fit"} <= set(got.data.metrics)
    assert [(m.step, m.value) for m in client.get_metric_history(run.run_id, "direct")] == [(3, 5.0)]
    assert got.info.status == "FINISHED"
    assert len(client.search_runs([run.experiment_id], filter_string="tags.`dexknot.stage` = 'train'")) == 1


def test_lightning_logger_leaves_mlflows_process_wide_tracking_uri_alone(repo, monkeypatch):
    # Lightning's MLFlowLogger sets mlflow's global tracking URI (and MLFLOW_TRACKING_URI) when it first
    # touches its client; left set, a later registry lookup in the same process (models:/... in the deploy
    # stage) went to this run's store instead of the one its environment names.
    import mlflow

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    before = mlflow.get_tracking_uri()
    with tracking.stage_run("train", {"lr": 0.1}, experiment="lightning-global", repo_root=repo) as run:
        pl_logger = tracking.lightning_logger(run)
        pl_logger.log_metrics({"direct": 1.0}, step=0)
        assert pl_logger.experiment.get_run(run.run_id).info.run_id == run.run_id
    assert "MLFLOW_TRACKING_URI" not in os.environ
    assert mlflow.get_tracking_uri() == before != run.tracking_uri
    assert [m.value for m in _client(run.tracking_uri).get_metric_history(run.run_id, "direct")] == [1.0]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _http_json(url: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=HTTP_TIMEOUT_S) as response:
        return json.loads(response.read() or b"{}")


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
def test_stage_run_against_mlflow_server(tmp_path, monkeypatch):
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "MLFLOW_DISABLE_TELEMETRY": "true"}
    log = (tmp_path / "server.log").open("wb")
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", f"sqlite:///{tmp_path}/server.db",
         "--artifacts-destination", str(tmp_path / "artifacts"),
         "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
        env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    try:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while True:
            assert server.poll() is None, (tmp_path / "server.log").read_text()
            try:
                with urllib.request.urlopen(f"{base}/health", timeout=HTTP_TIMEOUT_S) as response:
                    if response.status == 200:
                        break
            except (urllib.error.URLError, ConnectionError):
                pass
            assert time.monotonic() < deadline, "mlflow server did not answer /health in time"
            time.sleep(0.2)

        monkeypatch.setenv("MLFLOW_TRACKING_URI", base)
        monkeypatch.setenv("DVC_EXP_NAME", "served-exp")
        workspace = tmp_path / "ws"
        (workspace / ".dvc").mkdir(parents=True)
        (workspace / "note.txt").write_text("n\n")
        with tracking.stage_run("evaluate", {"eval": {"n": 3}}, repo_root=workspace) as run:
            run.log_metrics({"success_rate": 0.25}, step=0)
            run.log_metrics({"success_rate": 0.75}, step=1)
            run.log_artifact(workspace / "note.txt")
        assert run.tracking_uri == base

        found = _http_json(f"{base}/api/2.0/mlflow/runs/search",
                           {"experiment_ids": [run.experiment_id], "filter": "tags.`dexknot.stage` = 'evaluate'"})
        (remote,) = found["runs"]
        assert remote["info"]["run_id"] == run.run_id
        assert remote["info"]["run_name"] == "evaluate"
        parent_id = {t["key"]: t["value"] for t in remote["data"]["tags"]}["mlflow.parentRunId"]
        parent = _http_json(f"{base}/api/2.0/mlflow/runs/get?run_id={parent_id}")["run"]
        assert parent["info"]["run_name"] == "served-exp"
        assert remote["info"]["status"] == "FINISHED"
        assert {p["key"]: p["value"] for p in remote["data"]["params"]} == {"eval.n": "3"}
        history = _http_json(f"{base}/api/2.0/mlflow/metrics/get-history?run_id={run.run_id}&metric_key=success_rate")
        assert [(int(m["step"]), m["value"]) for m in history["metrics"]] == [(0, 0.25), (1, 0.75)]
        assert (tmp_path / "artifacts").is_dir() and list((tmp_path / "artifacts").rglob("note.txt"))
    finally:
        try:
            os.killpg(server.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        deadline = time.monotonic() + SERVER_STOP_TIMEOUT_S
        while _group_alive(server.pid) and time.monotonic() < deadline:
            server.poll()  # reap the leader so the group can vanish
            time.sleep(0.1)
        if _group_alive(server.pid):
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=SERVER_STOP_TIMEOUT_S)
        log.close()
    assert server.poll() is not None
    assert not _group_alive(server.pid), "mlflow server children outlived the group kill"


STAGE_SCRIPT = textwrap.dedent(
    """
    import json, sys
    from dexknot.experiment_tracking import stage_run
    with stage_run("probe", {"p": json.load(open("params.json"))}, experiment="queued") as run:
        run.log_metrics({"m": 1.0})
        open("art.txt", "w").write("a")
        run.log_artifact("art.txt")
        json.dump(run.metrics_record(), open("metrics.json", "w"))
    """
)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_dvc_temp_experiment_logs_into_main_store(tmp_path):
    """`dvc exp run --temp` runs in <main>/.dvc/tmp/exps/standalone/tmpXXXX, deleted afterwards."""
    main = tmp_path / "main"
    main.mkdir()
    env = {**os.environ, "DVC_NO_ANALYTICS": "1", "PYTHONPATH": str(SRC_DIR), "GIT_AUTHOR_NAME": "t",
           "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}
    for key in ("MLFLOW_TRACKING_URI", *DVC_ENV):
        env.pop(key, None)
    dvc = [sys.executable, "-m", "dvc"]

    def sh(*cmd: str) -> None:
        proc = subprocess.run(cmd, cwd=main, env=env, capture_output=True, text=True, timeout=DVC_TIMEOUT_S)
        assert proc.returncode == 0, proc.stdout + proc.stderr

    sh("git", "init", "-q")
    sh(*dvc, "init", "-q")
    (main / "stage.py").write_text(STAGE_SCRIPT)
    (main / "params.json").write_text('{"k": 1}')
    (main / "params.yaml").write_text("k: 1\n")
    (main / ".gitignore").write_text("mlflow.db\nmlruns/\n")
    (main / "dvc.yaml").write_text(
        f"stages:\n  probe:\n    cmd: {sys.executable} stage.py\n    deps: [stage.py]\n    params: [k]\n"
        "    metrics:\n      - metrics.json:\n          cache: false\n"
    )
    sh("git", "add", "-A")
    sh("git", "commit", "-qm", "init")
    sh(*dvc, "exp", "run", "--temp", "-n", "probe-exp", "-S", "k=2")

    assert (main / "mlflow.db").is_file()
    assert not list((main / ".dvc" / "tmp" / "exps" / "standalone").glob("tmp*")), "temp copy left behind"
    client = _client(f"sqlite:///{main}/mlflow.db")
    experiment = client.get_experiment_by_name("queued")
    (run,) = client.search_runs([experiment.experiment_id], filter_string="tags.`dexknot.stage` = 'probe'")
    assert run.info.run_name == "probe"
    parent = client.get_run(run.data.tags["mlflow.parentRunId"])
    assert parent.info.run_name == "probe-exp"
    assert run.data.tags["dvc.exp_name"] == "probe-exp"
    assert run.data.tags["mlflow.source.git.commit"] == run.data.tags["dvc.baseline_rev"]
    assert run.data.metrics == {"m": 1.0}
    assert (main / "mlruns" / "queued" / run.info.run_id / "artifacts" / "art.txt").is_file(), "artifact not in the main repository"


CONCURRENT_STAGE = textwrap.dedent(
    """
    import sys
    from dexknot.experiment_tracking import stage_run
    with stage_run(sys.argv[1], {"i": sys.argv[1]}, repo_root=sys.argv[2]) as run:
        run.log_metrics({"m": 1.0})
    """
)


@pytest.mark.slow
def test_parallel_first_use_of_a_new_store(tmp_path):
    """Parallel queue workers on a new store: MLflow's schema migration must not race."""
    (tmp_path / ".dvc").mkdir()
    env = {**os.environ, "PYTHONPATH": str(SRC_DIR)}
    for key in ("MLFLOW_TRACKING_URI", *DVC_ENV):
        env.pop(key, None)
    procs = [
        subprocess.Popen([sys.executable, "-c", CONCURRENT_STAGE, f"s{i}", str(tmp_path)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for i in range(3)
    ]
    outputs = [p.communicate(timeout=DVC_TIMEOUT_S)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], "\n".join(outputs)
    client = _client(f"sqlite:///{tmp_path}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("dexknot").experiment_id])
    stages = [r for r in runs if "dexknot.stage" in r.data.tags]
    assert sorted(r.info.run_name for r in stages) == ["s0", "s1", "s2"]
    # No git here: all three belong to the one "workspace" pipeline run, created once despite the race.
    (parent,) = [r for r in runs if "dexknot.stage" not in r.data.tags]
    assert parent.info.run_name == "workspace"
    assert {r.data.tags["mlflow.parentRunId"] for r in stages} == {parent.info.run_id}
