"""`dexknot ingest` used outside the repository (issue 21.8)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from dexknot.cli import main
from dexknot.io.store import IngestedVideo, read_index, video_path
from tests.conftest import make_recording

REPO = Path(__file__).resolve().parents[2]


def test_ingest_without_params_file_uses_defaults_and_absolute_source(tmp_path: Path, monkeypatch) -> None:
    make_recording(tmp_path / "recs" / "a")
    monkeypatch.chdir(tmp_path)
    assert main(["ingest", "recs/a", "--out", "store"]) == 0
    source = IngestedVideo.open(video_path(tmp_path / "store", "a"))._group.attrs["source_path"]
    assert source == str(tmp_path / "recs" / "a")


def test_params_after_the_subcommand(tmp_path: Path, monkeypatch, capsys) -> None:
    make_recording(tmp_path / "recs" / "a")
    shutil.copy(REPO / "params.yaml", tmp_path / "mine.yaml")
    monkeypatch.chdir(tmp_path)
    assert main(["ingest", "recs/a", "--out", "store", "--params", "mine.yaml"]) == 0
    assert main(["ingest", "recs/a", "--out", "store", "--params", "absent.yaml"]) == 1
    assert "absent.yaml: params file not found" in capsys.readouterr().err


def test_folder_of_recordings_is_expanded(tmp_path: Path, monkeypatch, capsys) -> None:
    make_recording(tmp_path / "recs" / "a")
    make_recording(tmp_path / "recs" / "b", seed=1)
    monkeypatch.chdir(tmp_path)
    assert main(["ingest", "recs", "--out", "store"]) == 0
    assert [e["video_id"] for e in read_index(tmp_path / "store")] == ["a", "b"]
    (tmp_path / "empty").mkdir()
    assert main(["ingest", "empty", "--out", "store"]) == 1
    err = capsys.readouterr().err
    assert "no recordings found" in err and "meta.json: file missing" not in err
    assert json.loads((tmp_path / "store" / "index.json").read_text())["store_version"] == 1


@pytest.mark.parametrize("argv", [["--params", "x.yaml", "ingest", "--help"], ["ingest", "--help"]])
def test_ingest_help_names_params(argv: list[str], capsys) -> None:
    with pytest.raises(SystemExit):
        main(argv)
    assert "--params" in capsys.readouterr().out
