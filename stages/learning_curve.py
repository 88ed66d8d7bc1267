"""DVC stage `learning_curve`: closed-loop success of the EMA snapshots along training (reports/)."""

from dexknot.config import Params
from dexknot.evaluation.closed_loop import EvaluationError
from dexknot.evaluation.learning_curve import curve_metrics, plot_learning_curve, run_learning_curve
from dexknot.io.atomic import atomic_write_json
from dexknot.pipeline import UserFacingError, run_stage
from dexknot.policy.demo_preprocess import DemoPreprocessError
from dexknot.sim.catalog import CatalogError


def learning_curve_stage(params: Params, run) -> dict:
    cfg = params.learning_curve
    try:
        curve = run_learning_curve(params)
    except (EvaluationError, CatalogError, DemoPreprocessError) as exc:
        raise UserFacingError(str(exc)) from exc
    for row in curve["rows"]:
        # One MLflow series per method against the optimiser step: the UI draws the curve.
        run.log_metrics({f"{row['method']}/success_rate": row["success_rate"],
                         f"{row['method']}/stage_reached_S1": row["stage_reach"]["S1"]}, step=row["step"])
    plot_learning_curve(curve, cfg.figure)
    run.log_artifact(cfg.figure, "figures")
    return curve_metrics(curve)

if __name__ == "__main__":
    run_stage("learning_curve", learning_curve_stage, sections=("evaluate", "knot", "demos"))
