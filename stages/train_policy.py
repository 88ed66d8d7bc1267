"""DVC stage `train_policy@<method>`: one diffusion policy per method (models/policy/<method>/).

Usage: ``python stages/train_policy.py {dexknot,dp3,dp}`` (dvc.yaml runs it through ``foreach``).
"""

import sys
from functools import partial
from pathlib import Path

from dexknot.config import Params, to_container
from dexknot.config.policy import METHODS
from dexknot.core.seeds import stage_seed
from dexknot.experiment_tracking import lightning_logger
from dexknot.io.demo_store import DemoStoreError
from dexknot.pipeline import UserFacingError, run_stage
from dexknot.training.train_policy import PolicyTrainingError, train_policy


def metrics_file(params: Params, method: str) -> Path:
    return Path(params.policy.metrics_dir) / f"train_policy_{method}.json"


def train_policy_stage(params: Params, run, method: str) -> dict:
    cfg = params.policy
    run.set_tags({"dexknot.method": method})
    resolved = {"policy": to_container(cfg), "demos.keypoint_source": params.demos.keypoint_source}
    try:
        metrics = train_policy(cfg, method, params.demos.out_dir, stage_seed(params.seed, f"train_policy@{method}"),
                               logger=lightning_logger(run), resolved=resolved,
                               snapshots=method in params.learning_curve.methods, robot=params.robot)
    except (PolicyTrainingError, DemoStoreError) as exc:
        raise UserFacingError(str(exc)) from exc
    run.log_artifact(Path(cfg.figures_dir) / f"policy_{method}_samples.png", "figures")
    run.log_artifact(Path(cfg.out_dir) / method, "policy")
    return metrics


def main(argv: list[str]) -> None:
    if len(argv) != 2 or argv[1] not in METHODS:
        sys.exit(f"usage: python stages/train_policy.py {{{','.join(METHODS)}}}")
    method = argv[1]
    run_stage(f"train_policy@{method}", partial(train_policy_stage, method=method), section="policy",
              sections=("demos", "learning_curve", "robot"), metrics_path=lambda params: metrics_file(params, method),
              datasets=lambda params: {"replay": params.demos.out_dir}, system_metrics=True)


if __name__ == "__main__":
    main(sys.argv)
