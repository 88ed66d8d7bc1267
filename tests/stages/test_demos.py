"""The `demos` stage script on small synthetic episodes (its body through run_stage, real MLflow store)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dexknot.io.demo_episode import read_demo_episode
from dexknot.io.demo_store import DemoStore
from dexknot.pipeline import run_stage
from tests.policy.demo_data import write_encoder, write_episodes
from tests.stages.stage_runner import load_stage, prepare_workspace, read_json

SMALL = ["demos.identify_cloud.n_points=128", "demos.identify_cloud.max_points_before_filter=512",
         "demos.identify_cloud.min_points=64", "demos.policy_cloud.n_points=32",
         "demos.policy_cloud.max_points_before_filter=512", "demos.policy_cloud.min_points=16",
         "demos.image_size=[24,32]", "demos.val_fraction=0.34", "demos.workers=1", "demos.chunk_steps=4"]


def write_demo_inputs(root: Path) -> None:
    """Episodes in data/raw/demos and encoder files in models/encoder (the stage's default paths)."""
    paths = write_episodes(root / "data" / "raw" / "demos", n_episodes=3, n_steps=6)
    (root / "models" / "encoder").mkdir(parents=True)
    write_encoder(root / "models" / "encoder", read_demo_episode(paths[0]))


def test_demos_stage_writes_store_report_figure_and_metrics(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_demo_inputs(tmp_path)
    params_file = prepare_workspace(tmp_path, SMALL, monkeypatch)
    run_stage("demos", load_stage("demos").demos_stage, params_file=params_file, sections=("track",))
    store = DemoStore.open(tmp_path / "data" / "demos")
    assert store.n_steps == 18 and len(store.episodes) == 3
    metrics = read_json(tmp_path / "reports" / "metrics" / "demos.json")
    assert metrics["episodes"] == 3 and metrics["steps"] == 18 and metrics["val_episodes"] == 2
    assert metrics["keypoint_error_n_episodes"] == 3 and metrics["keypoint_error_mean_m"] > 0
    assert metrics["mlflow_run_id"]
    report = read_json(tmp_path / "reports" / "demos.json")
    assert [e["episode_id"] for e in report["episodes"]] == ["episode_000", "episode_001", "episode_002"]
    assert (tmp_path / "reports" / "figures" / "demos_keypoint_error.png").stat().st_size > 1000


def test_demos_stage_without_encoder_exits_with_one_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    write_episodes(tmp_path / "data" / "raw" / "demos", n_episodes=1, n_steps=3)
    params_file = prepare_workspace(tmp_path, SMALL, monkeypatch)
    with pytest.raises(SystemExit) as exit_info:
        run_stage("demos", load_stage("demos").demos_stage, params_file=params_file, sections=("track",))
    assert exit_info.value.code == 1
    assert "models/encoder/encoder.safetensors: encoder checkpoint not found" in caplog.text
