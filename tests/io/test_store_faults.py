"""The store under faults: a failed, killed or interrupted ingest leaves the old store or the new one, never a mix.

The fault-injection tests run ingest in a child process and kill it (``SIGKILL``) at
random times and at every rename of the commit, then check that the store, as a
reader sees it, is byte for byte the old store or the new one and that no debris
is left behind.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dexknot.io.ingest import IngestError, discover_recordings, ingest_recordings
from dexknot.io.store import (WORK_DIR, IngestedVideo, StoreError, StoreTransaction, read_index, store_lock,
                              video_path)
from tests.conftest import make_recording

REPO = Path(__file__).resolve().parents[2]

# Run in the child: ingest `recs` into `store` (the stage's semantics: the store becomes exactly the run's
# videos). With a kill count k, os.replace in the ingest process exits at its k-th call, before renaming:
# a kill at each step of the commit.
_CHILD = """
import os, sys
from pathlib import Path
recs, store, kill_at = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
if kill_at:
    real, calls = os.replace, [0]
    def replace(src, dst):
        calls[0] += 1
        if calls[0] == kill_at:
            os._exit(9)
        return real(src, dst)
    os.replace = replace
from dexknot.io.ingest import discover_recordings, ingest_recordings
ingest_recordings(discover_recordings(recs), store, workers=2, progress=False)
if kill_at:
    print("replace calls:", calls[0])
"""


def _ingest(recordings_dir: Path, out: Path, **kwargs):
    return ingest_recordings(discover_recordings(recordings_dir), out, workers=2, progress=False, **kwargs)


def _snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (hidden ones too) by relative path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _child(recs: Path, store: Path, kill_at: int = 0) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": f"{REPO / 'src'}{os.pathsep}{REPO}"}
    return subprocess.Popen([sys.executable, "-c", _CHILD, str(recs), str(store), str(kill_at)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _alive_in_group(pgid: int) -> list[int]:
    """Processes of the process group ``pgid`` that still run (zombies count as dead)."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(int(stat.parent.name))
    return alive


def _two_stores(tmp_path: Path) -> tuple[Path, Path, dict[str, bytes], dict[str, bytes]]:
    """Old recordings (a, b, c) ingested into a template store; new ones (a changed, b, d) and their store."""
    old_recs, new_recs = tmp_path / "old_recs", tmp_path / "new_recs"
    for name, seed, n in (("a", 0, 6), ("b", 1, 4), ("c", 2, 4)):
        make_recording(old_recs / name, n_frames=n, seed=seed)
    for name, seed, n in (("a", 10, 3), ("b", 1, 4), ("d", 3, 5)):
        make_recording(new_recs / name, n_frames=n, seed=seed)
    template = tmp_path / "template"
    _ingest(old_recs, template)
    expected_new = tmp_path / "expected_new"
    shutil.copytree(template, expected_new)
    _ingest(new_recs, expected_new)
    return new_recs, template, _snapshot(template), _snapshot(expected_new)


def test_failed_run_keeps_the_old_video(tmp_path: Path) -> None:
    """Issue 21.1: a valid new version of a stored video and a bad recording, on_error=fail."""
    make_recording(tmp_path / "recs" / "a", n_frames=15, seed=0)
    _ingest(tmp_path / "recs", tmp_path / "store")
    before = _snapshot(tmp_path / "store")
    shutil.rmtree(tmp_path / "recs")
    make_recording(tmp_path / "recs" / "a", n_frames=8, seed=4)
    bad = make_recording(tmp_path / "recs" / "b", seed=2)
    (bad / "meta.json").write_text("{")
    with pytest.raises(IngestError, match="store is unchanged"):
        _ingest(tmp_path / "recs", tmp_path / "store", merge_index=True)
    assert _snapshot(tmp_path / "store") == before
    assert IngestedVideo.open(video_path(tmp_path / "store", "a")).n_frames == 15


def test_fresh_store_run_removes_groups_outside_the_index(tmp_path: Path) -> None:
    new_recs, template, _, new = _two_stores(tmp_path)
    assert "videos/c.zarr/zarr.json" not in new and "videos/d.zarr/zarr.json" in new
    assert not any(name.startswith(WORK_DIR) for name in new)


def test_debris_of_killed_writers_is_removed_by_the_next_run(tmp_path: Path) -> None:
    """Issue 21.4: a hidden half-written group (the old writer's temp name) and a dead run's staging."""
    make_recording(tmp_path / "recs" / "a")
    _ingest(tmp_path / "recs", tmp_path / "store")
    clean = _snapshot(tmp_path / "store")
    (tmp_path / "store" / "videos" / ".a.zarr.x1y2.tmp" / "rgb").mkdir(parents=True)
    (tmp_path / "store" / "videos" / ".a.zarr.x1y2.tmp" / "rgb" / "c").write_bytes(b"0" * 1000)
    (tmp_path / "store" / WORK_DIR / "staging" / "a.zarr").mkdir(parents=True)
    _ingest(tmp_path / "recs", tmp_path / "store")
    assert _snapshot(tmp_path / "store") == clean


def test_group_moved_aside_by_a_killed_writer_is_restored(tmp_path: Path) -> None:
    """The writer before transactions, killed between its two renames, left `videos/.a.zarr.*.old` and no a."""
    make_recording(tmp_path / "recs" / "a")
    _ingest(tmp_path / "recs", tmp_path / "store")
    clean = _snapshot(tmp_path / "store")
    videos = tmp_path / "store" / "videos"
    os.replace(videos / "a.zarr", videos / ".a.zarr.q7w8.old")
    (videos / ".a.zarr.q7w9.tmp").mkdir()
    assert [e["video_id"] for e in read_index(tmp_path / "store")] == ["a"]
    assert _snapshot(tmp_path / "store") == clean


def test_damaged_index_is_named_before_anything_is_written(tmp_path: Path) -> None:
    """Issue 21.5: a damaged index.json gave a JSONDecodeError naming no file, after a video was written."""
    make_recording(tmp_path / "recs" / "a")
    _ingest(tmp_path / "recs", tmp_path / "store")
    (tmp_path / "store" / "index.json").write_text('{"store_version": 1, "videos": [')
    before = _snapshot(tmp_path / "store")
    make_recording(tmp_path / "recs" / "b", seed=3)
    with pytest.raises(IngestError, match=r"index\.json: damaged store index, not valid JSON"):
        _ingest(tmp_path / "recs", tmp_path / "store", merge_index=True)
    assert _snapshot(tmp_path / "store") == before
    with pytest.raises(StoreError, match=r"index\.json"):
        read_index(tmp_path / "store")


def test_second_writer_is_refused_while_one_holds_the_store(tmp_path: Path) -> None:
    make_recording(tmp_path / "recs" / "a")
    with store_lock(tmp_path / "store"):
        with pytest.raises(IngestError, match="another ingest is writing this store"):
            _ingest(tmp_path / "recs", tmp_path / "store")


def test_ctrl_c_is_a_message_and_the_store_is_unchanged(tmp_path: Path, monkeypatch) -> None:
    """Issue 21.5: Ctrl-C printed a KeyboardInterrupt traceback."""
    make_recording(tmp_path / "recs" / "a")
    _ingest(tmp_path / "recs", tmp_path / "store")
    before = _snapshot(tmp_path / "store")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(StoreTransaction, "commit", interrupted)
    with pytest.raises(IngestError, match=r"interrupted \(Ctrl-C\); the store is unchanged"):
        _ingest(tmp_path / "recs", tmp_path / "store")
    assert _snapshot(tmp_path / "store") == before


@pytest.mark.slow
def test_kill_at_every_commit_step_leaves_old_or_new_store(tmp_path: Path) -> None:
    new_recs, template, old, new = _two_stores(tmp_path)
    store = tmp_path / "store"
    shutil.copytree(template, store)
    out, err = _child(new_recs, store, kill_at=10_000).communicate(timeout=300)
    n_replace = int(out.split("replace calls:")[1])
    assert n_replace >= 5, out + err  # journal, 3 installs (one displacing the old a), index
    outcomes = []
    for kill_at in range(1, n_replace + 1):
        shutil.rmtree(store)
        shutil.copytree(template, store)
        child = _child(new_recs, store, kill_at)
        child.communicate(timeout=300)
        assert child.returncode == 9
        read_index(store)  # a reader completes a pending commit
        state = _snapshot(store)
        assert state in (old, new), f"kill at os.replace #{kill_at}: a mix of the old and the new store"
        outcomes.append("new" if state == new else "old")
    # Before the journal is written the run is lost, after it the commit completes.
    assert outcomes[0] == "old" and outcomes[-1] == "new" and outcomes == sorted(outcomes, reverse=True)


@pytest.mark.slow
def test_kill_at_random_points_leaves_old_or_new_store_and_no_debris(tmp_path: Path) -> None:
    """Issue 21.1 and 21.4: 20 SIGKILLs of a multi-video ingest, of the main process alone or of all."""
    new_recs, template, old, new = _two_stores(tmp_path)
    store = tmp_path / "store"
    shutil.copytree(template, store)
    start = time.monotonic()
    _child(new_recs, store).communicate(timeout=300)
    full = time.monotonic() - start
    rng = random.Random(21)
    seen = set()
    for attempt in range(20):
        shutil.rmtree(store)
        shutil.copytree(template, store)
        child = _child(new_recs, store)
        time.sleep(rng.uniform(0.0, full * 1.1))
        whole_group = attempt % 2 == 1
        if whole_group:
            os.killpg(child.pid, signal.SIGKILL)
        else:
            child.kill()
        child.communicate(timeout=60)
        # Workers die with the ingest process instead of finishing a video nobody will index.
        deadline = time.monotonic() + 10
        while _alive_in_group(child.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive_in_group(child.pid), f"attempt {attempt}: workers outlived the killed ingest"
        read_index(store)  # a reader completes a pending commit or removes a dead run's staging
        state = _snapshot(store)
        assert state in (old, new), f"attempt {attempt}: a mix of the old and the new store, or debris"
        seen.add("new" if state == new else "old")
    assert "old" in seen
    # The final run on the last state completes normally and gives the new store exactly.
    _ingest(new_recs, store)
    assert _snapshot(store) == new
    assert json.loads((store / "index.json").read_text())["videos"][0]["n_frames"] == 3
    np.testing.assert_array_equal(IngestedVideo.open(video_path(store, "d")).depth.shape, (5, 48, 64))


@pytest.mark.slow
def test_ctrl_c_of_the_command_is_one_line_and_the_store_is_unchanged(tmp_path: Path) -> None:
    """Issue 21.5: Ctrl-C (SIGINT to the whole process group, as a terminal sends it) printed tracebacks."""
    new_recs, template, old, _ = _two_stores(tmp_path)
    store = tmp_path / "store"
    shutil.copytree(template, store)
    env = {**os.environ, "PYTHONPATH": f"{REPO / 'src'}{os.pathsep}{REPO}"}
    child = subprocess.Popen([sys.executable, "-m", "dexknot.cli", "ingest", *map(str, sorted(new_recs.iterdir())),
                              "--out", str(store)], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    while not (store / WORK_DIR / "staging").is_dir() and time.monotonic() < deadline and child.poll() is None:
        time.sleep(0.02)
    os.killpg(child.pid, signal.SIGINT)
    _, err = child.communicate(timeout=120)
    if child.returncode == 0:
        pytest.skip("the ingest finished before the interrupt arrived")
    assert child.returncode == 1, err
    assert "interrupted (Ctrl-C)" in err and "Traceback" not in err, err
    assert _snapshot(store) == old
