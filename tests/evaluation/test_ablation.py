"""The ablation table from `dvc exp show --json` output."""

from __future__ import annotations

from dexknot.evaluation.ablation import experiments_from_exp_show, render_ablation


def _metrics(k: int) -> dict:
    cell = {"successes": k, "trials": 3}
    reach = {"S1": 1.0, "S2": 2 / 3, "S3": k / 3, "S4": k / 3}
    return {"methods": {"dexknot": {"seen": {"TF": cell, "all": {**cell, "stage_reach": reach,
                                                                   "keypoint_error_m": 0.1234}}}}}


def _data(keypoint_source: str, exclude: list[str], k: int | None) -> dict:
    metrics = {} if k is None else {"reports/metrics/eval.json": {"data": _metrics(k)}}
    if exclude:
        metrics["reports/metrics/encoder.json"] = {"data": {"held_out": {
            "TF": {"learned": {"mean_error_cm": 10.33}}, "all": {"learned": {"mean_error_cm": 8.0}}}}}
    metrics["reports/metrics/demos.json"] = {"data": {"keypoint_error_mean_m": 0.1344}}
    params = {"params.yaml": {"data": {"pairs": {"exclude_deformations": exclude},
                                       "demos": {"keypoint_source": keypoint_source},
                                       "evaluate": {"keypoint_source": keypoint_source}}}}
    return {"metrics": metrics, "params": params}


# The layout of DVC 3's `dvc exp show --json`: workspace, baseline commit, its experiments.
SHOWN = [
    {"rev": "workspace", "name": None, "data": _data("track", [], 3), "experiments": None},
    {"rev": "0123456789abcdef", "name": "main", "data": _data("track", [], 3), "experiments": [
        {"name": "wo-tap", "revs": [{"rev": "fedcba98", "name": "wo-tap", "data": _data("reidentify", [], 1),
                                     "experiments": None}]},
        {"name": "wo-tf-if", "revs": [{"rev": "aaaabbbb", "name": "wo-tf-if", "data": _data("track", ["TF", "IF"], 0),
                                       "experiments": None}], "executor": {"state": "success"}},
        # A running experiment shows its baseline's metrics until it finishes: never a row.
        {"name": "running", "revs": [{"rev": "ccccdddd", "name": "running", "data": _data("track", [], 3),
                                      "experiments": None}], "executor": {"state": "running"}}]}]


def test_experiments_with_eval_metrics_are_collected_in_order() -> None:
    # The unchanged workspace equals its baseline commit and is listed once, as the commit.
    experiments = experiments_from_exp_show(SHOWN)
    assert [e.label for e in experiments] == ["main", "wo-tap", "wo-tf-if"]
    changed = [dict(SHOWN[0], data=_data("reidentify", [], 2)), *SHOWN[1:]]
    assert [e.label for e in experiments_from_exp_show(changed)] == ["workspace", "main", "wo-tap", "wo-tf-if"]
    assert experiments[1].params["demos.keypoint_source"] == "reidentify"


def test_ablation_table_lists_params_and_successes() -> None:
    table = render_ablation(experiments_from_exp_show(SHOWN), "dexknot", ["VC", "TF"])
    lines = table.splitlines()
    header = ("| Experiment | pairs.exclude_deformations | demos.keypoint_source | evaluate.keypoint_source | TF | All "
              "| S1 / S2 / S3 / S4 reach | keypoint error |")
    assert header in lines
    assert ('| wo-tf-if | ["TF", "IF"] | track | track | 0/3 [0–56%] | 0/3 [0–56%] | 100 / 67 / 0 / 0 % '
            '| 12.3 cm |') in lines
    assert ("| main | [] | track | track | 3/3 [44–100%] | 3/3 [44–100%] | 100 / 67 / 100 / 100 % "
            "| 12.3 cm |") in lines
    assert "Unseen" not in table


def test_component_table_shows_identification_and_demo_keypoint_errors() -> None:
    lines = render_ablation(experiments_from_exp_show(SHOWN), "dexknot", ["VC", "TF"]).splitlines()
    assert "| Experiment | TF | All | demos keypoint error |" in lines
    assert "| wo-tf-if | 10.3 | 8.0 | 13.4 |" in lines
    assert "| main | – | – | 13.4 |" in lines
