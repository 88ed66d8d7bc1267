"""Expert episodes and the demonstration writer: importer round trip, cells, success table."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest

from dexknot.config import ExpertParams, KnotParams, RobotParams
from dexknot.core.joints import N_JOINTS
from dexknot.io.demo_episode import read_demo_episode, write_demo_episode
from dexknot.sim.episode import run_expert_episode
from dexknot.sim.expert_demos import plan_cells, run_demos, success_table
from tests.sim.conftest import small_params


WORLD = small_params(width=128, height=96)


def _short(steps: int = 24, **expert) -> ExpertParams:
    return dataclasses.replace(ExpertParams(workers=1), steps=steps, **expert)


@pytest.fixture(scope="module")
def short_episode(catalog):
    return run_expert_episode(catalog.bags["bag07"], "VC", WORLD, _short(), RobotParams(), KnotParams(),
                              np.random.SeedSequence([3]), render=True)


def test_expert_episode_has_the_demo_layout_and_passes_the_importer(short_episode, tmp_path) -> None:
    episode = short_episode.episode
    n = episode.n_steps
    assert short_episode.unstable is None and n == 24
    assert episode.qpos.shape == (n, N_JOINTS) and episode.action.shape == (n, N_JOINTS)
    assert episode.head_rgb.shape == (n, 96, 128, 3) and episode.head_rgb.dtype == np.uint8
    assert episode.head_depth.shape == (n, 96, 128) and episode.head_depth.dtype == np.uint16
    assert episode.keypoints_3d_gt.shape == (n, 10, 3)
    np.testing.assert_allclose(np.diff(episode.timestamps), 0.1)
    # The arms move: the expert commands reach for the handles from the home posture.
    assert np.abs(episode.action[-1] - episode.action[0]).max() > 0.05
    path = write_demo_episode(tmp_path / "episode.hdf5", episode)
    back = read_demo_episode(path)
    np.testing.assert_array_equal(back.qpos, episode.qpos)
    np.testing.assert_array_equal(back.head_depth, episode.head_depth)
    assert back.meta.bag_id == "bag07" and back.meta.deformation == "VC"


def test_expert_episode_is_reproducible(catalog, short_episode) -> None:
    again = run_expert_episode(catalog.bags["bag07"], "VC", WORLD, _short(), RobotParams(), KnotParams(),
                               np.random.SeedSequence([3]), render=False)
    np.testing.assert_array_equal(again.episode.action, short_episode.episode.action)
    assert again.knot.to_dict() == short_episode.knot.to_dict()


def test_cells_cover_bags_and_deformations_then_probes(catalog) -> None:
    cells = plan_cells(_short(probe_episodes=1), catalog)
    kept = [c.name for c in cells if c.keep]
    assert kept == sorted(f"{b}_{d}" for b in catalog.bag_ids("demonstration") for d in ("VC", "HC"))
    probes = [c for c in cells if not c.keep]
    assert {c.deformation for c in probes} == {"DC", "TF", "IF"} and all(not c.render for c in probes)


def test_run_demos_counts_rejected_attempts_and_tables_them(tmp_path, caplog) -> None:
    expert = _short(steps=12, bags=["bag07"], deformations=["VC"], episodes_per_bag_deformation=1,
                    max_attempts_per_bag_deformation=2, probe_episodes=1, probe_deformations=["TF"],
                    out_dir=str(tmp_path / "demos"), summary=str(tmp_path / "demos_summary.json"))
    with caplog.at_level(logging.INFO, logger="dexknot.sim.expert_demos"):
        summary = run_demos(WORLD, expert, RobotParams(), KnotParams(), seed=5, progress=False)
    on_disk = json.loads((tmp_path / "demos_summary.json").read_text())
    progress = [r.getMessage() for r in caplog.records if "s per attempt" in r.getMessage()]
    assert len(progress) == sum(c["attempts"] for c in on_disk["cells"])  # one line per attempt, rate and bound
    assert progress[0].startswith("expert bag07_VC: attempt 1 of at most 2, kept ") and "min left" in progress[0]
    assert any(line.startswith("expert bag07_TF: attempt 1 of at most 1, probe") for line in progress)
    assert on_disk["n_episodes"] == len(on_disk["episodes"]) == len(list((tmp_path / "demos").glob("*.hdf5")))
    vc = next(c for c in on_disk["cells"] if c["cell"] == "bag07_VC")
    assert vc["attempts"] == vc["rejected"] + len(vc["kept"]) and vc["attempts"] >= 1
    table = success_table(summary)
    assert set(table["by_deformation"]) == {"VC", "TF"} and table["cells"]["bag07_TF"]["probe"]
    assert table["by_bag"]["bag07"]["attempts"] == sum(c["attempts"] for c in on_disk["cells"])


@pytest.mark.slow
def test_a_local_ray_cluster_writes_the_process_pool_demonstrations(tmp_path) -> None:
    pytest.importorskip("ray")
    runs = {}
    for backend, ray_address in (("pool", ""), ("ray", "local")):
        out = tmp_path / backend
        expert = dataclasses.replace(
            _short(steps=12, bags=["bag07"], deformations=["VC", "HC"], episodes_per_bag_deformation=1,
                   max_attempts_per_bag_deformation=1, probe_episodes=0, out_dir=str(out / "demos"),
                   summary=str(out / "summary.json")), workers=2, ray_address=ray_address)
        run_demos(WORLD, expert, RobotParams(), KnotParams(), seed=5, progress=False)
        files = {p.name: p.read_bytes() for p in sorted((out / "demos").glob("*.hdf5"))}
        summary = json.loads((out / "summary.json").read_text())
        for cell in summary["cells"]:
            cell.pop("seconds", None)
        runs[backend] = files, summary
    assert runs["pool"][0] and runs["ray"] == runs["pool"]
