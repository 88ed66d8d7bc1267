"""The knot check's validation suite: each family does what its name says, the matrix counts it right."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dexknot.config import (CheckKnotsParams, ExpertScriptParams, KnotParams, ParamsError, RobotParams, SynthParams,
                            load_params)
from dexknot.config.evaluation import KNOT_CASE_FAMILIES, LabelPullsParams
from dexknot.core.seeds import stage_seed
from dexknot.evaluation.knot_validation import (UNTHREADING_FAMILIES, Case, _factory, case_label, confusion, expert_stages,
                                               plan_cases, pulls_verdict, run_case, verify_knot)
from dexknot.sim.catalog import load_catalog
from dexknot.sim.episode import simulate_episode
from dexknot.sim.knot_tug import TugResult
from tests.conftest import CATALOG

SYNTH = SynthParams(catalog=str(CATALOG))
CHECK = CheckKnotsParams()


def _run(family: str, steps: int = 60, seed: int = 0):
    case = Case(family, "bag04", "VC", 0, steps)
    episode = simulate_episode(load_catalog(CATALOG).bags["bag04"], "VC", SYNTH, RobotParams(), KnotParams(),
                               case.seed(seed), _factory(case, ExpertScriptParams(), CHECK, RobotParams().control_rate), steps,
                               render=False)
    return episode, episode.commander.world


def _part(world, handle: str, vertex: int) -> str:
    n = len(world.vertices(handle))
    return "inner" if vertex >= int(np.ceil(KnotParams().inner_fraction * (n - 1))) else "outer"


def test_hooks_without_threading_hold_both_hook_parts_and_never_thread() -> None:
    episode, world = _run("hooks_without_threading")
    right, left = world.grasps.held["right"], world.grasps.held["left"]
    assert right is not None and right.handle == "left" and _part(world, "left", right.vertex) == "inner"
    assert left is not None and left.handle == "right" and _part(world, "right", left.vertex) == "outer"
    assert episode.knot.reached["S1"] is None and not episode.knot.success


def test_own_handle_holds_pinch_each_hand_on_its_own_handle() -> None:
    episode, world = _run("own_handle_holds")
    assert world.grasps.held["right"].handle == "right" and world.grasps.held["left"].handle == "left"
    assert not episode.knot.success


def test_threaded_then_released_ends_with_open_hands_and_is_no_knot() -> None:
    episode, world = _run("threaded_released", steps=100)
    assert world.grasps.held == {"left": None, "right": None}
    assert episode.knot.tug is not None and not episode.knot.success


def test_plan_covers_every_family_and_state_with_the_configured_counts() -> None:
    check = dataclasses.replace(CHECK, negatives_per_deformation=2, random_per_deformation=3,
                                positives_per_deformation=1)
    cases = plan_cases(check, str(CATALOG), expert_steps=80)
    assert {c.family for c in cases} == set(KNOT_CASE_FAMILIES)
    assert sum(c.family == "random" for c in cases) == 3 * len(check.deformations)
    assert sum(c.family == "still" for c in cases) == 2 * len(check.deformations)
    assert {c.deformation for c in cases if c.family == "expert"} == set(check.positive_deformations)
    assert len({c.name for c in cases}) == len(cases)


def _row(family: str, label: bool | None, counted: bool, unstable: str | None = None) -> dict:
    return {"family": family, "deformation": "VC", "label": label, "counted": counted, "unstable": unstable,
            "ran_to_end": unstable is None, "staged": True,
            "knot": {"passage": None}, "start_rejections": 1}


def test_confusion_counts_each_cell_of_the_matrix() -> None:
    rows = [_row("still", False, False), _row("still", False, True), _row("expert", True, True),
            _row("expert", True, False), _row("random", False, False, "NaN in the state")]
    summary = confusion(rows)
    assert summary["overall"] == {"cases": 5, "tp": 1, "fp": 1, "tn": 2, "fn": 1, "unlabelled": 0,
                                  "unlabelled_counted": 0, "label_rejected": 0, "unstable": 1, "passages": 0,
                                  "start_rejections": 5}
    assert summary["false_positives"] == 1 and summary["negatives"] == 3 and summary["positives"] == 2
    assert summary["true_positive_rate"] == pytest.approx(0.5)
    assert summary["families"]["still"]["fp"] == 1 and summary["families"]["expert"]["by_deformation"]["VC"]["tp"] == 1


def test_unlabelled_cases_stay_out_of_the_matrix_but_are_counted() -> None:
    rows = [_row("threaded_released", None, True), _row("threaded_released", False, False), _row("expert", True, True)]
    summary = confusion(rows)
    family = summary["families"]["threaded_released"]
    assert (family["fp"], family["tn"], family["unlabelled"], family["unlabelled_counted"]) == (0, 1, 1, 1)
    assert summary["negatives"] == 1 and summary["false_positives"] == 0


@pytest.mark.parametrize("family", UNTHREADING_FAMILIES)
def test_an_undone_threading_is_a_negative_only_once_the_bight_has_left_the_eye(family: str) -> None:
    assert case_label(family, ran_to_end=True, staged=True, through_eye=None) is False
    assert case_label(family, ran_to_end=True, staged=True, through_eye="right") is None


def test_a_positive_needs_its_plan_run_and_a_handle_through_the_eye_at_the_end() -> None:
    assert case_label("expert", ran_to_end=True, staged=True, through_eye="right") is True
    assert case_label("expert", ran_to_end=True, staged=True, through_eye=None) is False  # the plan tied nothing
    assert case_label("expert", ran_to_end=True, staged=False, through_eye="right") is False
    assert case_label("expert", ran_to_end=False, staged=True, through_eye="right") is False
    assert case_label("constructed", ran_to_end=True, staged=False, through_eye="right") is True
    assert case_label("still", ran_to_end=True, staged=False, through_eye="right") is False  # never unlabelled


def test_a_vouched_positive_is_a_knot_only_if_the_label_pulls_hold() -> None:
    assert case_label("expert", ran_to_end=True, staged=True, through_eye="left", pulls_hold=False) is False
    assert case_label("constructed", ran_to_end=True, staged=False, through_eye="right", pulls_hold=False) is False
    assert case_label("expert", ran_to_end=True, staged=True, through_eye=None, pulls_hold=True) is False
    # The pulls verify positives only: a negative family's truth is its construction.
    assert case_label("still", ran_to_end=True, staged=False, through_eye=None, pulls_hold=True) is False
    assert case_label("threaded_released", ran_to_end=True, staged=True, through_eye="right", pulls_hold=False) is None


def test_the_label_pulls_need_a_strict_majority() -> None:
    held, free = TugResult(True, 0.02, 0.1, 0.03, True), TugResult(False, 0.12, 0.3, 0.01, True)
    assert pulls_verdict([held] * 4 + [free] * 3, 0.5)
    assert not pulls_verdict([held] * 3 + [free] * 4, 0.5)
    assert not pulls_verdict([held, free], 0.5)  # a tie is no majority
    assert pulls_verdict([], 0.5)  # no pulls configured: the family's word stands


def test_confusion_counts_rejected_labels_and_the_rate_over_every_vouched_case() -> None:
    rejected = {**_row("expert", False, False), "vouched": True}
    rows = [{**_row("expert", True, True), "vouched": True}, rejected, _row("still", False, False)]
    summary = confusion(rows)
    assert summary["label_rejected"] == 1 and summary["families"]["expert"]["label_rejected"] == 1
    assert summary["true_positive_rate"] == pytest.approx(1.0)
    assert summary["true_positive_rate_vouched"] == pytest.approx(0.5) and summary["vouched_positives"] == 2


def test_free_handles_hold_none_of_the_label_pulls() -> None:
    # A still robot's settled start: nothing interlocks, so every pull must separate the handles.
    _, world = _run("still", steps=5)
    pulls = verify_knot(world, KnotParams(), LabelPullsParams())
    assert len(pulls) == len(LabelPullsParams().force_n)
    assert not any(p.holds for p in pulls), [p.to_dict() for p in pulls]
    assert all(p.min_distance > 2 * KnotParams().tug_contact_distance for p in pulls)


def test_label_pulls_with_unequal_lists_are_refused() -> None:
    with pytest.raises(ParamsError, match="check_knots.label_pulls: .* one entry per pull"):
        load_params("params.yaml", ["check_knots.label_pulls.seconds=[1.0]"])


def test_a_snag_that_jams_the_first_tug_is_freed_by_the_confirming_tug() -> None:
    # Measured in the default suite: both hooks of the task without threading left two TF ribbons
    # of bag06 jammed 3.2 cm apart after the 0.5 N x 1 s tug; the 0.2 N x 3 s tug frees them.
    params = load_params("params.yaml")
    case = Case("hooks_without_threading", "bag06", "TF", 1, 100)
    result = run_case(case, params.synth, params.expert.script, params.robot, params.knot, params.check_knots,
                      stage_seed(params.seed, "check_knots"), False)
    tug = result["knot"]["tug"]
    assert tug["min_distance"] <= params.knot.tug_contact_distance  # the first tug alone would count it
    assert tug["confirm"]["min_distance"] > 2 * params.knot.tug_contact_distance
    assert not result["counted"]


def test_each_expert_plan_is_labelled_by_its_own_stages() -> None:
    assert expert_stages("thread_hook") == ("S1", "S2", "S3")
    assert expert_stages("clasp") == ("S1",)


@pytest.mark.slow
def test_a_clasp_the_expert_ties_that_holds_is_a_true_positive_not_a_false_one() -> None:
    # Measured 2026-12-24: this clasp episode threads (S1), never makes thread_hook's hooks (S2, S3)
    # and holds the tug; labelled by thread_hook's stages it was counted a false positive.
    params = load_params("params.yaml")
    script = dataclasses.replace(params.expert.script, plan="clasp")
    case = Case("expert", "bag06", "VC", 0, params.expert.steps)
    result = run_case(case, params.synth, script, params.robot, params.knot, params.check_knots, params.seed, False)
    assert result["unstable"] is None and result["knot"]["reached_step"]["S3"] is None
    assert result["counted"] and result["label"], result["knot"]


@pytest.mark.slow
def test_a_pull_back_that_left_the_bight_through_the_eye_is_unlabelled_not_a_false_positive() -> None:
    # Measured 2026-12-24 (default suite): the pull-back did not take the bight out of the leaned left
    # eye; the state holds the tug (1.9 cm) and a 10 s pull at 0.2 N like the expert's clasps, so it is
    # the clasp, not the negative its family promises (docs/knot_check.md).
    params = load_params("params.yaml")
    case = Case("threaded_pulled_back", "bag04", "HC", 0, params.check_knots.steps)
    result = run_case(case, params.synth, params.expert.script, params.robot, params.knot, params.check_knots,
                      stage_seed(params.seed, "check_knots"), False)
    assert result["unstable"] is None and result["through_eye"] == "right"
    assert result["counted"] and result["label"] is None


@pytest.mark.slow
def test_a_constructed_bight_through_the_eye_that_every_pull_frees_is_not_a_knot() -> None:
    # Measured 2026-12-24 (default suite): the ideal hands left the right bight through the left eye
    # of bag06 HC (case 4), yet the check's tug and 6 of the 7 label pulls separate the handles
    # (8.8-15 cm); the same family's bag04 HC case 3 holds all 7 (1.6-2.0 cm).
    params = load_params("params.yaml")
    seed = stage_seed(params.seed, "check_knots")
    results = {}
    for bag, index in (("bag06", 4), ("bag04", 3)):
        case = Case("constructed", bag, "HC", index, params.expert.script.plan_steps)
        results[bag] = run_case(case, params.synth, params.expert.script, params.robot, params.knot,
                                params.check_knots, seed, False)
    rejected, verified = results["bag06"], results["bag04"]
    assert rejected["vouched"] and rejected["label"] is False and not rejected["counted"], rejected["label_pulls"]
    assert rejected["label_pulls_held"] <= 1
    assert verified["vouched"] and verified["label"] and verified["counted"]
    assert verified["label_pulls_held"] == len(params.check_knots.label_pulls.force_n)
