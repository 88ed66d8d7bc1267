"""The ``deploy`` stage's work: bundle, check, push, register, and confirm with a running runtime.

1. :func:`dexknot.deploy.bundle.export_bundle` of ``deploy.method``'s policy export
   (``deploy.policy_dir/<method>/``, EMA weights) and, for keypoint methods, the encoder bundle,
   with the provenance (git commit, DVC experiment, MLflow run ids of this run and of the
   training stages read from their DVC metrics files);
2. the bundle is loaded and warmed up exactly as the runtime does (a bundle that would not
   serve is never pushed);
3. push to ``deploy.target``;
4. the bundle goes to the MLflow run's artifacts (``bundle/``) and becomes a version of the
   registered model ``deploy.registered_model`` (source ``runs:/<id>/bundle``, no pickle),
   tagged with its bundle version and the method's evaluation (``dexknot.eval.<split>.success_rate``
   and ``.successes`` from ``evaluate.metrics``; the success tables ``evaluate.tables_dir/{seen,unseen}.md``
   as its description), and gets the alias ``deploy.alias``;
5. with ``deploy.runtime_url`` set, the runtime's ``/status`` must report the new version active
   (an http target pushed it there; after a local or ssh push to the folder the runtime serves,
   the stage first asks it to ``POST /reload``); otherwise the stage fails.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from dexknot.core.errors import DexKnotError
from dexknot.deploy.bundle import BundleError, load_bundle
from dexknot.deploy.settings import runtime_settings
from dexknot.deploy.targets import HttpTarget, TargetError, parse_target, push
from dexknot.io.atomic import atomic_write_json

log = logging.getLogger(__name__)

BUNDLE_ARTIFACT = "bundle"
TAG_BUNDLE_VERSION = "dexknot.bundle_version"
TAG_EVAL_PREFIX = "dexknot.eval"
EVAL_SPLITS = ("seen", "unseen")


class DeployError(DexKnotError, RuntimeError):
    """The deploy cannot complete (names the file, target or runtime)."""


def training_run_ids(params: Any, method: str) -> dict[str, str]:
    """MLflow run ids of the stages that made the bundle's models, from their DVC metrics files."""
    sources = {f"train_policy@{method}": Path(params.policy.metrics_dir) / f"train_policy_{method}.json",
               "train_encoder": Path(params.encoder.metrics)}
    ids = {}
    for stage, path in sources.items():
        try:
            run_id = json.loads(path.read_text()).get("mlflow_run_id")
        except (OSError, json.JSONDecodeError):
            run_id = None
        if run_id:
            ids[stage] = run_id
    return ids


def provenance(params: Any, run: Any, method: str) -> dict[str, Any]:
    from dexknot.experiment_tracking import TAG_DVC_EXP_NAME, TAG_GIT_COMMIT

    tags = run.client.get_run(run.run_id).data.tags
    return {"git_commit": tags.get(TAG_GIT_COMMIT), "dvc_exp_name": tags.get(TAG_DVC_EXP_NAME),
            "mlflow_run_ids": {"deploy": run.run_id, **training_run_ids(params, method)}}


def evaluation_summary(params: Any, method: str) -> tuple[dict[str, str], str]:
    """(model version tags, description) of ``method``'s evaluation: overall success per split and the tables.

    Raises:
        DeployError: ``evaluate.metrics`` is missing or unreadable, or has no results for ``method``.
    """
    path = Path(params.evaluate.metrics)
    try:
        results = json.loads(path.read_text())["methods"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DeployError(f"{path} (evaluate.metrics): no evaluation results to register with the policy "
                          f"({type(exc).__name__}: {exc}); run the evaluate stage first") from None
    if method not in results:
        raise DeployError(f"{path}: no evaluation of deploy.method {method!r} (evaluated: {sorted(results)}); "
                          "add it to evaluate.methods")
    tags = {}
    for split, table in results[method].items():
        overall = table.get("all")
        if overall:
            tags[f"{TAG_EVAL_PREFIX}.{split}.success_rate"] = str(overall["success_rate"])
            tags[f"{TAG_EVAL_PREFIX}.{split}.successes"] = f"{overall['successes']}/{overall['trials']}"
    tables = [Path(params.evaluate.tables_dir) / f"{split}.md" for split in EVAL_SPLITS]
    description = "\n".join(table.read_text() for table in tables if table.is_file())
    return tags, description


def register(run: Any, bundle_dir: Path, name: str, alias: str, version: str,
             evaluation: tuple[dict[str, str], str] = ({}, "")) -> str:
    """Log the bundle to the run, add a registered model version and point ``alias`` at it; returns the version.

    ``evaluation``: (tags, description) of the version, from :func:`evaluation_summary`.
    """
    from mlflow.exceptions import MlflowException

    run.log_artifact(bundle_dir, BUNDLE_ARTIFACT)
    client = run.client
    try:
        client.get_registered_model(name)
    except MlflowException:
        client.create_registered_model(name, description="DexKnot policy bundles deployed to the robot "
                                                         "(safetensors + JSON, verified by manifest.json)")
    model_version = client.create_model_version(name, f"runs:/{run.run_id}/{BUNDLE_ARTIFACT}", run_id=run.run_id,
                                                tags={TAG_BUNDLE_VERSION: version, **evaluation[0]},
                                                description=evaluation[1] or None)
    client.set_registered_model_alias(name, alias, model_version.version)
    return str(model_version.version)


def download_registered(uri: str, dst: str | Path) -> Path:
    """The bundle of a registry URI (``models:/dexknot-policy@production``) in ``dst``, verified; raises BundleError."""
    from mlflow.artifacts import download_artifacts
    from mlflow.exceptions import MlflowException

    from dexknot.deploy.bundle import verify_bundle

    try:
        path = Path(download_artifacts(artifact_uri=uri, dst_path=str(dst)))
    except MlflowException as exc:
        raise BundleError(f"{uri}: cannot download from the MLflow registry ({exc.message})") from None
    verify_bundle(path)
    return path


def confirm_runtime(url: str, version: str, token_env: str, token_file_env: str, timeout_s: float) -> dict[str, Any]:
    """Ask the runtime at ``url`` for its status until it reports ``version`` active (or ``timeout_s`` passes)."""
    runtime = HttpTarget(url, token_env, token_file_env)
    deadline = time.monotonic() + timeout_s
    status: dict[str, Any] = {}
    while True:
        try:
            status = runtime.status(timeout_s=min(10.0, timeout_s))
        except TargetError as exc:
            status = {"error": str(exc)}
        if status.get("bundle_version") == version or time.monotonic() > deadline:
            break
        time.sleep(1.0)
    if status.get("bundle_version") != version:
        raise DeployError(f"runtime {url}: active bundle is {status.get('bundle_version')!r}, expected {version!r} "
                          f"({status.get('error', 'status ' + json.dumps(status))})")
    return status


def deploy(params: Any, run: Any) -> dict[str, Any]:
    """The stage body (see the module docstring); writes ``deploy.report``, returns the stage metrics."""
    from dexknot.deploy.bundle import export_bundle, warm_up

    cfg = params.deploy
    method = cfg.method
    # Before anything is pushed: a policy without evaluation results is not deployed.
    evaluation = evaluation_summary(params, method)
    obs_type = getattr(params.policy, method).obs_type
    start = time.perf_counter()
    manifest = export_bundle(cfg.bundle_dir, Path(cfg.policy_dir) / method,
                             cfg.encoder_dir if obs_type == "keypoints" else None,
                             runtime_settings(params, method), provenance(params, run, method))
    version = manifest["bundle_version"]
    export_s = time.perf_counter() - start
    bundle = load_bundle(cfg.bundle_dir)
    warm_up_s = warm_up(bundle)
    target = parse_target(cfg.target, cfg.keep_releases, cfg.server.token_env, cfg.server.token_file_env)
    start = time.perf_counter()
    result = push(target, cfg.bundle_dir, cfg.timeout_s)
    push_s = time.perf_counter() - start
    if result.active_version is not None and result.active_version != version:
        raise DeployError(f"target {cfg.target}: active version is {result.active_version}, expected {version}")
    model_version = register(run, Path(cfg.bundle_dir), cfg.registered_model, cfg.alias, version, evaluation)
    run.set_tags({TAG_BUNDLE_VERSION: version, "dexknot.deploy_target": cfg.target,
                  "dexknot.registered_model": f"{cfg.registered_model}/{model_version}@{cfg.alias}"})
    runtime_confirmed = False
    if cfg.runtime_url:
        if not isinstance(target, HttpTarget):
            # The bundle reached the runtime's folder by file copy: ask it to verify and load it.
            try:
                HttpTarget(cfg.runtime_url, cfg.server.token_env, cfg.server.token_file_env).reload(cfg.timeout_s)
            except TargetError as exc:
                raise DeployError(f"runtime {cfg.runtime_url}: reload refused: {exc}") from exc
        confirm_runtime(cfg.runtime_url, version, cfg.server.token_env, cfg.server.token_file_env, cfg.timeout_s)
        runtime_confirmed = True
    log.info("deployed %s to %s; registered %s version %s as @%s", version, cfg.target, cfg.registered_model,
             model_version, cfg.alias)
    atomic_write_json(cfg.report, {"bundle_version": version, "method": method, "target": cfg.target,
                                   "active_version": result.active_version, "previous_version": result.previous_version,
                                   "registered_model": cfg.registered_model, "model_version": int(model_version),
                                   "alias": cfg.alias, "runtime_url": cfg.runtime_url,
                                   "runtime_confirmed": runtime_confirmed, "provenance": manifest["provenance"]})
    return {"files": len(manifest["files"]),
            "bundle_bytes": sum(entry["bytes"] for entry in manifest["files"].values()),
            "export_s": round(export_s, 3), "warm_up_s": round(warm_up_s, 3), "push_s": round(push_s, 3),
            "registered_model_version": int(model_version), "runtime_confirmed": runtime_confirmed}


__all__ = ["BundleError", "DeployError", "deploy"]
