"""Named presets (configs/presets/*.yaml) applied in one command: validated, atomic, comments kept."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from dexknot.cli import main
from dexknot.config import ParamsError, load_params
from dexknot.presets import apply_presets, load_preset, preset_names, presets_dir
from tests.conftest import REPO_ROOT

PARAMS_FILE = REPO_ROOT / "params.yaml"
SHIPPED = preset_names(presets_dir(PARAMS_FILE))


@pytest.fixture
def workspace(tmp_path: Path) -> Path:
    """A copy of params.yaml with the shipped presets beside it."""
    shutil.copy(PARAMS_FILE, tmp_path / "params.yaml")
    shutil.copytree(presets_dir(PARAMS_FILE), tmp_path / "configs" / "presets")
    return tmp_path / "params.yaml"


def test_paper_gpu_and_reading_presets_ship() -> None:
    assert {"paper", "gpu", "reading"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_preset_key_changes_a_shipped_value(name: str) -> None:
    overrides = load_preset(presets_dir(PARAMS_FILE), name)
    changed = {change.key for change in apply_presets(PARAMS_FILE, [name], dry_run=True)}
    assert set(overrides) <= changed, f"{name}: keys equal to params.yaml: {sorted(set(overrides) - changed)}"


def test_preset_command_writes_only_the_changed_lines(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    original = workspace.read_text()
    assert main(["--params", str(workspace), "preset", "paper", "gpu"]) == 0
    printed = capsys.readouterr().out
    assert "encoder.max_epochs: 8 -> 200" in printed and "policy.train.bf16: False -> True" in printed
    params = load_params(workspace)
    assert params.encoder.model.n_points == 4096 and params.encoder.accelerator == "gpu"
    assert params.evaluate.deformations == ["VC", "HC", "DC", "TF", "IF"]
    old_lines, new_lines = original.splitlines(), workspace.read_text().splitlines()
    assert len(old_lines) == len(new_lines)  # comments and layout kept: only value lines differ
    differing = [new for old, new in zip(old_lines, new_lines) if old != new]
    assert len(differing) == sum(len(load_preset(workspace.parent / "configs" / "presets", n)) for n in ("paper", "gpu"))
    assert main(["--params", str(workspace), "preset", "paper", "gpu"]) == 0
    assert "changed 0 values" in capsys.readouterr().out


def test_dry_run_writes_nothing(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    original = workspace.read_bytes()
    assert main(["--params", str(workspace), "preset", "paper", "--dry-run"]) == 0
    assert "would change" in capsys.readouterr().out
    assert workspace.read_bytes() == original


def test_invalid_preset_names_the_key_and_leaves_the_file(workspace: Path) -> None:
    folder = workspace.parent / "configs" / "presets"
    (folder / "broken.yaml").write_text(yaml.safe_dump({"encoder": {"max_epochs": 0}}))
    original = workspace.read_bytes()
    with pytest.raises(ParamsError, match=r"encoder.max_epochs.*below the minimum"):
        apply_presets(workspace, ["paper", "broken"])
    shipped = r"\['broken', 'gpu', 'paper', 'reading'\]"
    with pytest.raises(ParamsError, match=rf"unknown preset 'nope'; expected one of {shipped}"):
        apply_presets(workspace, ["nope"])
    assert workspace.read_bytes() == original
    assert [p.name for p in workspace.parent.iterdir() if p.is_file()] == ["params.yaml"]  # no temp file left
