"""The MLflow 3.18 UI on a tiny store written through ``stage_run``, in Debian's chromium via Playwright.

Two pipeline runs (DVC experiments ``exp-a`` with stages ``ingest`` and ``train_encoder``,
``exp-b`` with ``ingest``) are tracked as the stages track themselves; ``mlflow server`` serves
the store; the training-view link opens on the runs table, ``exp-a`` expands to its stage runs,
and the encoder's run shows the chart of its validation identification error.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from dexknot import experiment_tracking as tracking
from tests.conftest import CHROMIUM_ARGS

# `mlflow server` took ~60 s to answer /health on the shared 2-core box; generous for CI.
SERVER_START_TIMEOUT_S = 240.0
SERVER_STOP_TIMEOUT_S = 20.0
UI_TIMEOUT_MS = 120_000
# The expand button of a parent run in the runs table (MLflow 3.18's RunNameCellRenderer).
EXPAND_BUTTON = 'button[data-component-id$="runnamecellrenderer.tsx_46"]'
VAL_ERRORS_M = [0.12, 0.08, 0.05, 0.04]


def _git(repo: Path, *args: str) -> str:
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    return subprocess.run(["git", *args], cwd=repo, env=env, capture_output=True, text=True, check=True,
                          timeout=60).stdout.strip()


def _track_two_pipeline_runs(repo: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """exp-a (ingest, train_encoder) and exp-b (ingest) in ``repo``'s default store; returns the experiment id."""
    monkeypatch.setenv("DVC_EXP_BASELINE_REV", _git(repo, "rev-parse", "HEAD"))
    (repo / "data" / "raw" / "recordings").mkdir(parents=True)
    for exp_name, stages in (("exp-a", ("ingest", "train_encoder")), ("exp-b", ("ingest",))):
        monkeypatch.setenv("DVC_EXP_NAME", exp_name)
        for stage in stages:
            with tracking.stage_run(stage, {"seed": 0}, repo_root=repo) as run:
                if stage == "ingest":
                    run.log_input_dataset("recordings", "data/raw/recordings", repo)
                    run.log_metrics({"frames": 12})
                else:
                    for epoch, error in enumerate(VAL_ERRORS_M):
                        run.log_metrics({"val_id_error_m": error}, step=epoch)
    return run.experiment_id


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wait_healthy(server: subprocess.Popen, base: str, log_path: Path) -> None:
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while True:
        assert server.poll() is None, log_path.read_text()
        try:
            with urllib.request.urlopen(f"{base}/health", timeout=10) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        assert time.monotonic() < deadline, f"mlflow server did not answer /health: {log_path.read_text()[-2000:]}"
        time.sleep(0.5)


def _stop(server: subprocess.Popen) -> None:
    try:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=SERVER_STOP_TIMEOUT_S)
    except ProcessLookupError:
        return
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait(timeout=SERVER_STOP_TIMEOUT_S)


@pytest.mark.slow
def test_ui_opens_on_the_runs_with_stages_under_their_pipeline_run(tmp_path, monkeypatch, chromium):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (dev extra) is not installed")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    for key in ("DVC_ROOT", "DVC_STAGE"):
        monkeypatch.delenv(key, raising=False)
    repo = tmp_path / "repo"
    (repo / ".dvc").mkdir(parents=True)
    _git(repo, "init", "-q")
    (repo / "README").write_text("x\n")
    _git(repo, "add", "README")
    _git(repo, "commit", "-qm", "init")
    experiment_id = _track_two_pipeline_runs(repo, monkeypatch)

    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log_path = tmp_path / "server.log"
    env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true"}
    with log_path.open("w") as log:
        server = subprocess.Popen(
            [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", f"sqlite:///{repo}/mlflow.db",
             "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        _wait_healthy(server, base, log_path)
        with sync_api.sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(chromium), headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.goto(tracking.training_view_url(base, experiment_id))
                # The runs table, one row per pipeline run, not the GenAI "Send your first trace" page.
                parent = page.get_by_role("row").filter(has_text="exp-a")
                sync_api.expect(parent).to_be_visible(timeout=UI_TIMEOUT_MS)
                sync_api.expect(page.get_by_role("row").filter(has_text="exp-b")).to_be_visible()
                sync_api.expect(page.get_by_text("Send your first trace")).to_have_count(0)
                sync_api.expect(page.get_by_role("link", name="train_encoder")).to_have_count(0)
                parent.locator(EXPAND_BUTTON).click()
                encoder = page.get_by_role("link", name="train_encoder")
                sync_api.expect(encoder).to_be_visible(timeout=UI_TIMEOUT_MS)
                # exp-a's ingest appears beside exp-b's collapsed row: two links named ingest would mean
                # both parents expanded; exp-b's stays folded.
                sync_api.expect(page.get_by_role("link", name="ingest")).to_have_count(1)
                encoder.click()
                page.get_by_role("tab", name="Model metrics").click(timeout=UI_TIMEOUT_MS)
                chart = page.locator('h4[title="val_id_error_m"]')
                sync_api.expect(chart).to_be_visible(timeout=UI_TIMEOUT_MS)
                sync_api.expect(page.get_by_text("train_encoder (val_id_error_m)")).to_be_visible()
            finally:
                browser.close()
    finally:
        _stop(server)
