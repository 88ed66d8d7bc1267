"""DVC stage `demos`: demonstration episodes to the replay store for policy training (data/demos/)."""

from pathlib import Path

from dexknot.config import Params
from dexknot.core.seeds import stage_seed
from dexknot.io.atomic import atomic_write_json
from dexknot.io.demo_store import DemoStoreError
from dexknot.pipeline import UserFacingError, run_stage
from dexknot.policy.demo_preprocess import DemoPreprocessError, plot_keypoint_error, preprocess_demos

FIGURE = "demos_keypoint_error.png"


def demos_stage(params: Params, run) -> dict:
    cfg = params.demos
    try:
        report = preprocess_demos(cfg, params.track.tracker, params.track.keypoints, stage_seed(params.seed, "demos"),
                                  params.robot, similarity_threshold=params.encoder.similarity_threshold)
    except (DemoPreprocessError, DemoStoreError) as exc:
        raise UserFacingError(str(exc)) from exc
    atomic_write_json(cfg.report, report)
    run.log_artifact(cfg.report)
    figure = Path(cfg.figures_dir) / FIGURE
    plot_keypoint_error(report["keypoint_error"], cfg.keypoint_source, figure)
    run.log_artifact(figure, "figures")
    error = {f"keypoint_error_{key}": value for key, value in report["keypoint_error"].items()
             if isinstance(value, (int, float))}
    return {**report["stats"], **error}


if __name__ == "__main__":
    run_stage("demos", demos_stage, sections=("track",),
              datasets=lambda params: {"demonstrations": params.demos.demos_dir})
