"""Wilson intervals, the Markdown tables and the evaluation summary."""

from __future__ import annotations

import dataclasses

import pytest

from dexknot.evaluation.eval_report import render_table, summarise, wilson_interval
from dexknot.sim.grasp import GraspEvent

# Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score, no continuity correction).
NEWCOMBE = [((81, 263), (0.2553, 0.3662)), ((15, 148), (0.0624, 0.1605)), ((0, 20), (0.0, 0.1611)),
            ((1, 29), (0.0061, 0.1718))]


@pytest.mark.parametrize(("counts", "expected"), NEWCOMBE)
def test_wilson_interval_matches_published_values(counts, expected) -> None:
    low, high = wilson_interval(*counts)
    assert low == pytest.approx(expected[0], abs=5e-5) and high == pytest.approx(expected[1], abs=5e-5)


def test_wilson_interval_edges() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(9, 9)
    assert high == 1.0 and low == pytest.approx(0.7009, abs=5e-5)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(4, 3)


def _cell(k: int, n: int, reach: float = 0.5) -> dict:
    low, high = wilson_interval(k, n)
    return {"successes": k, "trials": n, "success_rate": round(k / n, 4), "ci95_low": round(low, 4),
            "ci95_high": round(high, 4), "stage_reach": {s: reach for s in ("S1", "S2", "S3", "S4")}, "unstable": 0}


FIXED = {"methods": {
    "dexknot": {"seen": {"VC": _cell(8, 9), "TF": _cell(6, 9), "all": _cell(14, 18)}},
    "dp3": {"seen": {"VC": _cell(8, 9), "TF": _cell(2, 9), "all": _cell(10, 18)}},
    "dp": {"seen": {"VC": _cell(0, 9), "TF": _cell(0, 9), "all": _cell(0, 18)}}}}

EXPECTED_SEEN = """## Seen bags (demonstration set) (simulated)

| Method | VC | TF | All |
|---|---|---|---|
| DexKnot | **8/9** [56–98%] | **6/9** [35–88%] | **14/18** [55–91%] |
| DP3 | **8/9** [56–98%] | 2/9 [6–55%] | 10/18 [34–75%] |
| DP | 0/9 [0–30%] | 0/9 [0–30%] | 0/18 [0–18%] |

Successes/trials in the simulated world (success: the knot held the tug); brackets: Wilson 95% interval; bold: best rate of the column among the learned policies.
"""


def test_table_renders_from_a_fixed_metrics_file_exactly() -> None:
    assert render_table(FIXED, "seen", ["VC", "HC", "TF"]) == EXPECTED_SEEN


def test_no_bold_when_every_method_fails() -> None:
    metrics = {"methods": {"dp": {"unseen": {"IF": _cell(0, 3), "all": _cell(0, 3)}},
                           "random": {"unseen": {"IF": _cell(0, 3), "all": _cell(0, 3)}}}}
    table = render_table(metrics, "unseen", ["IF"])
    assert "**" not in table and "| Random | 0/3 [0–56%] | 0/3 [0–56%] |" in table


def test_reference_rows_are_shown_but_never_bold() -> None:
    metrics = {"methods": {"dexknot": {"seen": {"VC": _cell(1, 3), "all": _cell(1, 3)}},
                           "oracle": {"seen": {"VC": _cell(3, 3), "all": _cell(3, 3)}}}}
    table = render_table(metrics, "seen", ["VC"])
    assert "| DexKnot | **1/3** [6–79%] | **1/3** [6–79%] |" in table
    assert "| Expert (oracle) | 3/3 [44–100%] | 3/3 [44–100%] |" in table
    assert "the expert and random rows are references" in table


def test_summary_counts_successes_stages_and_keypoint_error() -> None:
    def trial(method, split, label, success, stages, error=None, grasps=()):
        return {"method": method, "split": split, "deformation": label, "success": success, "unstable": None,
                "reached": {s: i < stages for i, s in enumerate(("S1", "S2", "S3", "S4"))},
                "keypoint_error_m": error, "keypoint_error_seen_m": None if error is None else error / 2,
                "keypoint_seen_share": None if error is None else 0.5,
                "grasps": [dataclasses.asdict(GraspEvent(step, side, "grasp", handle, 3, 0.01))
                           for step, side, handle in grasps]}

    # The expert's own log: each hand first on its own handle, the left hand regrasping the right one later.
    own, crossed = [(20, "left", "left"), (21, "right", "right"), (59, "left", "right")], [(20, "left", "right")]
    results = [trial("dexknot", "seen", "VC", True, 4, 0.01, own), trial("dexknot", "seen", "VC", False, 1, 0.03, crossed),
               trial("dexknot", "seen", "TF", False, 2, 0.02), trial("dp", "seen", "VC", False, 0)]
    metrics = summarise(results, ["dexknot", "dp"], ["VC", "HC", "TF"])
    seen = metrics["methods"]["dexknot"]["seen"]
    assert set(seen) == {"VC", "TF", "all"}
    assert seen["VC"]["successes"] == 1 and seen["VC"]["trials"] == 2 and seen["VC"]["success_rate"] == 0.5
    assert seen["all"]["stage_reach"] == {"S1": 1.0, "S2": 0.6667, "S3": 0.3333, "S4": 0.3333}
    assert seen["all"]["keypoint_error_m"] == pytest.approx(0.02)
    assert seen["all"]["keypoint_error_seen_m"] == pytest.approx(0.01) and seen["all"]["keypoint_seen_share"] == 0.5
    assert seen["VC"]["crossed_first_grasps"] == 1 and seen["TF"]["crossed_first_grasps"] == 0
    assert "keypoint_error_m" not in metrics["methods"]["dp"]["seen"]["VC"]
    assert "unseen" not in metrics["methods"]["dp"]
