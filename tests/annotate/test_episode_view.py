"""`dexknot view EPISODE`: a demonstration HDF5 logged to Rerun, read back with Rerun's own .rrd reader."""

from __future__ import annotations

import socket
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from dexknot import cli
from dexknot.annotate import episode_view
from dexknot.core.joints import JOINT_NAMES
from dexknot.io.demo_episode import write_demo_episode
from tests.policy.demo_data import make_episode

rr = pytest.importorskip("rerun", reason="rerun-sdk (the view extra) is not installed")

N_STEPS = 5


def _rows_per_entity(path: Path) -> Counter:
    rows: Counter = Counter()
    for chunk in rr.chunk.RrdReader(path).stream():
        rows[str(chunk.entity_path)] += chunk.num_rows
    return rows


@pytest.fixture
def episode_file(tmp_path: Path) -> Path:
    return write_demo_episode(tmp_path / "demos" / "bag01_VC_000.h5", make_episode(N_STEPS, seed=0))


@pytest.fixture
def no_viewer(monkeypatch: pytest.MonkeyPatch) -> None:
    """Point the viewer probe at a port nothing listens on (a viewer may run on this machine's 9876)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    monkeypatch.setattr(episode_view, "VIEWER_PORT", port)


def test_view_writes_a_readable_rrd_with_every_stream(episode_file, tmp_path, capsys):
    out = tmp_path / "view" / "episode.rrd"
    assert cli.main(["view", str(episode_file), "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    (recording,) = rr.chunk.RrdReader(out).recordings()
    assert recording.application_id == "dexknot"
    rows = _rows_per_entity(out)
    for entity in ("/world/camera/rgb", "/world/camera/depth", "/world/bag_cloud", "/world/keypoints/true"):
        assert rows[entity] == N_STEPS, (entity, rows[entity])
    for name in (JOINT_NAMES[0], JOINT_NAMES[-1]):
        assert rows[f"/joints/state/{name}"] == N_STEPS and rows[f"/joints/action/{name}"] == N_STEPS
    assert rows["/episode"] == 1 and rows["/world/camera"] >= 1
    assert not list(out.parent.glob(".*.tmp")), "temporary file left beside the .rrd"


def test_view_without_a_viewer_writes_under_reports(episode_file, tmp_path, monkeypatch, no_viewer):
    monkeypatch.chdir(tmp_path)  # no params.yaml here: the default cloud settings
    assert cli.main(["view", str(episode_file)]) == 0
    written = tmp_path / "reports" / "view" / "bag01_VC_000.rrd"
    assert _rows_per_entity(written)["/world/camera/rgb"] == N_STEPS
    assert not list(episode_file.parent.glob("*.rrd")), "the .rrd must not land in the (DVC-tracked) demos folder"


def test_bag_cloud_points_are_the_lifted_depth(episode_file, tmp_path):
    """The logged cloud is the perception's cloud of the episode's depth with its intrinsics (base frame)."""
    from dexknot.config.perception import CloudParams
    from dexknot.io.demo_episode import read_demo_episode
    from dexknot.perception.geometry import build_cloud

    out = episode_view.view_episode(episode_file, CloudParams(), out=tmp_path / "e.rrd")
    episode = read_demo_episode(episode_file)
    meta = episode.meta
    expected = build_cloud(episode.head_depth[0], None, meta.intrinsics, meta.depth_scale, meta.camera_to_base,
                           CloudParams(), np.random.default_rng(0))
    assert expected.n_unique > 0, "the test episode must give a non-empty cloud"
    (chunk,) = [c for c in rr.chunk.RrdReader(out).stream() if str(c.entity_path) == "/world/bag_cloud"][:1]
    batch = chunk.to_record_batch()
    positions = batch.column("Points3D:positions")[0].values.flatten().to_numpy()
    np.testing.assert_allclose(np.asarray(positions).reshape(-1, 3), expected.points, atol=1e-6)


def test_view_refuses_other_files_naming_them(tmp_path, capsys):
    other = tmp_path / "trial.json"
    other.write_text("{}")
    assert cli.main(["view", str(other), "--out", str(tmp_path / "x.rrd")]) == 1
    err = capsys.readouterr().err
    assert "trial.json" in err and "expected a demonstration episode" in err
    assert cli.main(["view", str(tmp_path / "missing.h5")]) == 1
    assert "missing.h5: no such file" in capsys.readouterr().err
