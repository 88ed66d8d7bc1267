"""Atomic writes clean up after writers that were killed (issue 21.4)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from dexknot.io.atomic import atomic_directory, atomic_write_bytes


def _dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_debris_of_a_killed_writer_is_removed(tmp_path: Path) -> None:
    dead = _dead_pid()
    target = tmp_path / "store"
    (tmp_path / f".store.{dead}.abc123.tmp" / "videos").mkdir(parents=True)
    (tmp_path / f".store.{dead}.abc123.tmp" / "videos" / "chunk").write_bytes(b"0" * 4096)
    (tmp_path / f".index.json.{dead}.x_9.tmp").write_text("{")
    (tmp_path / "unrelated.tmp").write_text("kept")
    with atomic_directory(target) as tmp:
        (tmp / "a").write_text("new")
    atomic_write_bytes(tmp_path / "index.json", b"{}\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.json", "store", "unrelated.tmp"]


def test_content_moved_aside_by_a_killed_writer_is_restored(tmp_path: Path) -> None:
    """Killed between its two renames, a writer leaves no `path`, the previous content in `.old`."""
    dead = _dead_pid()
    old = tmp_path / f".store.{dead}.k2.old"
    old.mkdir()
    (old / "a").write_text("previous")
    (tmp_path / f".store.{dead}.k1.tmp").mkdir()
    try:
        with atomic_directory(tmp_path / "store"):
            assert (tmp_path / "store" / "a").read_text() == "previous"
            raise RuntimeError("this write fails")
    except RuntimeError:
        pass
    assert (tmp_path / "store" / "a").read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_a_live_writers_temporary_is_left_alone(tmp_path: Path) -> None:
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (tmp_path / f".store.{live.pid}.abc.tmp").mkdir()
        with atomic_directory(tmp_path / "store"):
            pass
        assert (tmp_path / f".store.{live.pid}.abc.tmp").is_dir()
    finally:
        live.kill()
        live.wait()
