"""The data-scaling curve: nested demonstration levels, their training budget, the table and figure."""

from __future__ import annotations

import dataclasses

import pytest

from dexknot.config import ExpertParams, KnotParams, ParamsError, RobotParams, load_params
from dexknot.evaluation.closed_loop import EvaluationError
from dexknot.evaluation.data_scaling import (level_attempts, level_episodes, level_epochs, link_episodes,
                                             plot_data_scaling, render_scaling_table)
from dexknot.sim.expert_demos import run_demos
from tests.sim.conftest import small_params


def _attempt(index: int, success: bool) -> dict:
    return {"attempt": index, "success": success, "completed": success, "unstable": None}


def _summary(cells: dict[str, list[bool]], probe: str | None = None) -> dict:
    entries = []
    for name, outcomes in cells.items():
        log = [_attempt(i, ok) for i, ok in enumerate(outcomes)]
        kept = [f"{name}_{k:03d}.hdf5" for k in range(sum(outcomes))]
        entries.append({"cell": name, "probe": False, "kept": kept, "attempt_log": log})
    if probe:
        entries.append({"cell": probe, "probe": True, "kept": [], "attempt_log": [_attempt(0, True)]})
    return {"keep": "knot", "cells": entries}


def test_a_level_keeps_what_the_expert_stage_would_with_its_own_budget() -> None:
    # bag04_VC succeeds at attempts 1, 4, 5, 8; bag06_VC at 0, 1, 2 (it stopped at 3 kept).
    summary = _summary({"bag04_VC": [False, True, False, False, True, True, False, False, True],
                        "bag06_VC": [True, True, True]}, probe="bag04_TF")
    # 1 per cell within 3 attempts: the first success of each cell.
    assert level_episodes(summary, 1, 3) == ["bag04_VC_000.hdf5", "bag06_VC_000.hdf5"]
    # 2 per cell within 6 attempts: bag04's third success (attempt 5) is past the level, not the budget.
    assert level_episodes(summary, 2, 6) == ["bag04_VC_000.hdf5", "bag04_VC_001.hdf5", "bag06_VC_000.hdf5",
                                             "bag06_VC_001.hdf5"]
    # 3 per cell within 4 attempts: the budget binds in bag04 (attempt 4 is the fifth).
    assert level_episodes(summary, 3, 4) == ["bag04_VC_000.hdf5", "bag06_VC_000.hdf5", "bag06_VC_001.hdf5",
                                             "bag06_VC_002.hdf5"]


def test_a_summary_whose_kept_episodes_do_not_match_its_attempts_is_refused() -> None:
    summary = _summary({"bag04_VC": [True, True]})
    summary["cells"][0]["kept"].pop()
    with pytest.raises(EvaluationError, match="bag04_VC: 1 kept episodes but 2 attempts pass expert.keep='knot'"):
        level_episodes(summary, 2, 6)


def test_the_attempt_budget_and_equal_step_epochs() -> None:
    params = load_params("params.yaml", ["policy.train.epochs=16"])
    assert level_attempts(params.data_scaling, 9) == params.expert.max_attempts_per_bag_deformation == 27
    assert level_attempts(dataclasses.replace(params.data_scaling, attempts_per_episode=1.5), 1) == 2
    assert level_epochs(params, 150, 41) == 16
    equal = dataclasses.replace(params, data_scaling=dataclasses.replace(params.data_scaling, equal_steps=True))
    assert [level_epochs(equal, n, 41) for n in (41, 82, 150, 2000)] == [16, 8, 4, 1]


@pytest.mark.parametrize("levels", ["[25,9]", "[9,9,25]", "[]"])
def test_levels_must_ascend_without_repeats(levels: str) -> None:
    with pytest.raises(ParamsError, match="data_scaling.episodes_per_cell: expected distinct levels in ascending"):
        load_params("params.yaml", [f"data_scaling.episodes_per_cell={levels}"])


def test_the_smallest_level_is_the_expert_stages_own_set_bit_for_bit(tmp_path) -> None:
    """Attempts are seeded per cell and index, so the demonstrations of a smaller run are those the
    larger run kept first: what makes one expert run serve every level."""
    world = small_params(width=128, height=96)

    def demos(name: str, per_cell: int, attempts: int) -> dict:
        expert = dataclasses.replace(ExpertParams(workers=1), steps=12, keep="stable", bags=["bag07"],
                                     deformations=["VC", "HC"], episodes_per_bag_deformation=per_cell,
                                     max_attempts_per_bag_deformation=attempts, probe_episodes=0,
                                     out_dir=str(tmp_path / name), summary=str(tmp_path / f"{name}.json"))
        return run_demos(world, expert, RobotParams(), KnotParams(), seed=11, progress=False)

    large, small = demos("large", 2, 3), demos("small", 1, 2)
    chosen = level_episodes(large, 1, 2)
    assert chosen == small["episodes"] and len(chosen) == 2
    linked = link_episodes(chosen, tmp_path / "large", tmp_path / "level")
    for name in chosen:
        assert (linked / name).read_bytes() == (tmp_path / "small" / name).read_bytes()
    assert sorted(p.name for p in linked.iterdir()) == sorted(chosen)


def _cell(successes: int, trials: int, s1: float) -> dict:
    return {"successes": successes, "trials": trials, "success_rate": successes / trials, "ci95_low": 0.0,
            "ci95_high": 0.5, "stage_reach": {"S1": s1, "S2": 0.0, "S3": 0.0, "S4": successes / trials},
            "unstable": 1}


def test_the_table_and_figure_show_every_level_against_the_expert(tmp_path) -> None:
    rows = [{"demonstrations": n, "episodes_per_cell": k, "epochs": 4, "steps": steps, "val_action_mse": mse,
             "val_pinch_error_m": pinch, "of_expert": share, **_cell(s, 20, 0.5)}
            for n, k, steps, mse, pinch, s, share in ((41, 9, 892, 0.022, 0.0634, 2, 0.2),
                                                       (120, 25, 2600, None, None, 6, 0.6))]
    result = {"method": "dexknot", "keypoint_source": {"demos": "ground_truth", "evaluate": "ground_truth"},
              "equal_steps": False, "trials_per_level": 20, "levels": rows,
              "reference": {"method": "oracle", **_cell(10, 20, 0.9)}}
    table = render_scaling_table(result).splitlines()
    assert table[0] == "# DexKnot: success against the number of demonstrations"
    assert "| 41 | 9 | 4 | 892 | 0.0220 | 6.3 cm | 2/20 (10 %, 0-50) | 20 % | 50 % | 1 |" in table
    assert "| 120 | 25 | 4 | 2600 | - | - | 6/20 (30 %, 0-50) | 60 % | 50 % | 1 |" in table
    assert table[-1] == "| expert (ceiling) | | | | | | 10/20 (50 %, 0-50) | | 90 % | 1 |"
    plot_data_scaling(result, tmp_path / "scaling.png")
    assert (tmp_path / "scaling.png").stat().st_size > 10_000
