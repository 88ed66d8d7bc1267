"""DVC stage `evaluate`: closed-loop evaluation in the simulated world, the paper's tables (reports/)."""

from pathlib import Path

from dexknot.config import Params
from dexknot.evaluation.closed_loop import EvaluationError, params_context, plan_trials, run_trials
from dexknot.evaluation.eval_report import plot_funnel, plot_rows, plot_success, rollout_gif, summarise, write_tables
from dexknot.io.atomic import atomic_write_json
from dexknot.pipeline import UserFacingError, run_stage
from dexknot.policy.demo_preprocess import DemoPreprocessError
from dexknot.sim.catalog import CatalogError

SUCCESS_FIGURE, FUNNEL_FIGURE, ROLLOUT_GIF = "eval_success.png", "eval_stage_reach.png", "eval_rollouts.gif"
SUCCESS_PLOT, FUNNEL_PLOT = "eval_success.json", "eval_stage_reach.json"


def evaluate_stage(params: Params, run) -> dict:
    cfg = params.evaluate
    try:
        specs = plan_trials(cfg)
        ctx = params_context(params)
        results = run_trials(specs, ctx, cfg.workers, ray_address=cfg.ray_address)
    except (EvaluationError, CatalogError, DemoPreprocessError) as exc:
        raise UserFacingError(str(exc)) from exc
    metrics = summarise(results, cfg.methods, cfg.deformations)
    atomic_write_json(cfg.report, {"trials": [{k: v for k, v in r.items() if k != "frames"} for r in results]})
    run.log_artifact(cfg.report)
    for path in write_tables(metrics, cfg.deformations, cfg.tables_dir):
        run.log_artifact(path, "tables")
    success_rows, funnel_rows = plot_rows(metrics)
    atomic_write_json(Path(cfg.plots_dir) / SUCCESS_PLOT, success_rows)
    atomic_write_json(Path(cfg.plots_dir) / FUNNEL_PLOT, funnel_rows)
    figures = Path(cfg.figures_dir)
    plot_success(metrics, cfg.deformations, figures / SUCCESS_FIGURE)
    plot_funnel(metrics, figures / FUNNEL_FIGURE)
    figure_paths = [figures / SUCCESS_FIGURE, figures / FUNNEL_FIGURE]
    if rollout_gif(results, cfg.methods, figures / ROLLOUT_GIF, params.robot.control_rate / cfg.rollout_stride):
        figure_paths.append(figures / ROLLOUT_GIF)
    for path in figure_paths:
        run.log_artifact(path, "figures")
    seconds = sum(r["seconds"] for r in results)
    return {**metrics, "trials": len(results), "trial_seconds_mean": round(seconds / max(1, len(results)), 3)}


if __name__ == "__main__":
    run_stage("evaluate", evaluate_stage, sections=("demos", "knot"))
