"""DVC stage `check_knots`: the knot check's labelled validation suite (reports/metrics/knot_check.json)."""

from dexknot.config import Params
from dexknot.core.seeds import stage_seed
from dexknot.evaluation.knot_validation import confusion, contact_sheet, run_suite
from dexknot.io.atomic import atomic_write_json
from dexknot.pipeline import run_stage


def check_knots_stage(params: Params, run) -> dict:
    cfg = params.check_knots
    results = run_suite(cfg, params.synth, params.expert, params.robot, params.knot, stage_seed(params.seed, "check_knots"))
    atomic_write_json(cfg.report, {"cases": [{k: v for k, v in r.items() if k != "frames"} for r in results]})
    run.log_artifact(cfg.report)
    run.log_artifact(str(contact_sheet(results, cfg.figure)), "figures")
    return confusion(results)


if __name__ == "__main__":
    run_stage("check_knots", check_knots_stage, sections=("knot", "synth", "robot"))
