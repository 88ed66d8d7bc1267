"""End to end: `dvc repro` of the whole pipeline at a tiny scale in a fresh copy of the repo.

Every stage issue extends this test so that CI always runs the full chain.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
import yaml

from tests.pipeline_repo import make_pipeline_repo, run

pytestmark = pytest.mark.slow

# The tiny scale: 2 bags x 2 deformation states x 4 frames, every stage on 2 processes; every
# frame pair kept; a small encoder trained for 1 epoch.
TINY = ["synth.bags=[bag01,bag04]", "synth.deformations=[VC,TF]", "synth.frames_per_video=4", "synth.workers=2",
        "ingest.workers=2", "track.workers=2", "pairs.p_m=1.0", "encoder.max_epochs=1", "encoder.model.n_points=256",
        "encoder.model.sa_npoints=[64,16,8,4]", "encoder.model.feature_dim=64", "encoder.report_frames_per_video=2"]


@pytest.fixture(scope="module")
def pipeline_repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = make_pipeline_repo(tmp_path_factory.mktemp("repo"), TINY)
    run(root, "dvc", "repro")
    return root


def _data_outs(root: Path) -> dict[str, str]:
    """Hashes of the data and model outputs in dvc.lock (metrics hold run ids and timings)."""
    lock = yaml.safe_load((root / "dvc.lock").read_text())
    return {o["path"]: o["md5"] for stage in lock["stages"].values() for o in stage.get("outs", [])
            if o["path"].startswith(("data/", "models/"))}


def test_repro_writes_every_stage_output(pipeline_repo: Path) -> None:
    synth = json.loads((pipeline_repo / "reports" / "metrics" / "synth.json").read_text())
    assert synth["videos"] == 4 and synth["frames"] == 16
    assert (pipeline_repo / "reports" / "figures" / "synth_contact_sheet.png").stat().st_size > 10_000
    index = json.loads((pipeline_repo / "data" / "ingested" / "index.json").read_text())
    assert [(v["bag_id"], v["deformation"], v["n_frames"]) for v in index["videos"]] == [
        ("bag01", "TF", 4), ("bag01", "VC", 4), ("bag04", "TF", 4), ("bag04", "VC", 4)]
    metrics = json.loads((pipeline_repo / "reports" / "metrics" / "ingest.json").read_text())
    assert metrics["videos_ingested"] == 4
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        names = [row[0] for row in db.execute("select name from runs where run_uuid = ?", (metrics["mlflow_run_id"],))]
    assert names == ["ingest"]
    shown = run(pipeline_repo, "dvc", "metrics", "show", "--json").stdout
    assert "videos_ingested" in shown


def test_repro_trains_the_encoder_and_reports_identification(pipeline_repo: Path) -> None:
    from dexknot.models.encoder_bundle import load_bundle

    metrics = json.loads((pipeline_repo / "reports" / "metrics" / "encoder.json").read_text())
    for group in ("TF", "VC", "all"):
        for method in ("learned", "geometric"):
            assert metrics["held_out"][group][method]["mean_error_cm"] >= 0
    bundle = load_bundle(pipeline_repo / "models" / "encoder")
    assert bundle.encoder.config.feature_dim == 64 and bundle.reference.keypoint_features.shape == (10, 64)
    for name in ("encoder_feature_field.png", "encoder_identification.png"):
        assert (pipeline_repo / "reports" / "figures" / name).stat().st_size > 10_000
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        curves = {row[0] for row in db.execute("select key from metrics where run_uuid = ?", (metrics["mlflow_run_id"],))}
    assert {"train_loss_step", "val_id_error_m", "held_out.all.learned.mean_error_cm"} <= curves


def test_forced_rerun_reproduces_identical_outputs(pipeline_repo: Path) -> None:
    before = _data_outs(pipeline_repo)
    assert before
    run(pipeline_repo, "dvc", "repro", "--force")
    assert _data_outs(pipeline_repo) == before


def test_queued_experiment_logs_into_main_store(pipeline_repo: Path) -> None:
    run(pipeline_repo, "git", "add", "-A")
    run(pipeline_repo, "git", "commit", "-qm", "baseline results")
    run(pipeline_repo, "dvc", "exp", "run", "--queue", "-n", "zstd9", "-S", "ingest.compression_level=9")
    run(pipeline_repo, "dvc", "exp", "run", "--run-all")
    assert "Success" in run(pipeline_repo, "dvc", "queue", "status").stdout
    shown = json.loads(run(pipeline_repo, "dvc", "exp", "show", "--json").stdout)
    assert "zstd9" in json.dumps(shown)
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        rows = list(db.execute("select r.name from runs r join tags t on t.run_uuid = r.run_uuid "
                               "where t.key = 'dvc.exp_name' and t.value = 'zstd9'"))
    assert rows == [("zstd9",)]
