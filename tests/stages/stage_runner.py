"""Run a stage script's body through ``run_stage`` in a temporary folder with its own MLflow store."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest
from omegaconf import OmegaConf

from tests.conftest import REPO_ROOT


def load_stage(name: str) -> ModuleType:
    """The module ``stages/<name>.py`` (imported, not run)."""
    spec = importlib.util.spec_from_file_location(f"stage_{name}", REPO_ROOT / "stages" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def prepare_workspace(root: Path, overrides: list[str], monkeypatch: pytest.MonkeyPatch) -> Path:
    """``root/params.yaml`` = the shipped params with ``overrides``; cwd and the MLflow store in ``root``."""
    params = OmegaConf.merge(OmegaConf.load(REPO_ROOT / "params.yaml"), OmegaConf.from_dotlist(overrides))
    OmegaConf.save(params, root / "params.yaml")
    monkeypatch.chdir(root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root}/mlflow.db")
    for key in ("DVC_EXP_NAME", "DVC_EXP_BASELINE_REV", "DVC_ROOT", "DVC_STAGE"):
        monkeypatch.delenv(key, raising=False)
    return root / "params.yaml"


def read_json(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())
