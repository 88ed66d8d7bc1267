"""DVC stage `deploy`: bundle the chosen policy and the encoder, push to deploy.target, register in MLflow."""

from dexknot.deploy.bundle import BundleError
from dexknot.deploy.deploy_stage import DeployError, deploy
from dexknot.deploy.targets import TargetError
from dexknot.pipeline import UserFacingError, run_stage


def deploy_stage(params, run) -> dict:
    try:
        return deploy(params, run)
    except (BundleError, TargetError, DeployError) as exc:
        raise UserFacingError(str(exc)) from exc


if __name__ == "__main__":
    run_stage("deploy", deploy_stage, sections=("policy",))
