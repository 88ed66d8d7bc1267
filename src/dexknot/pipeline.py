"""What every stage entry script shares: params loading, logging, clean failure.

A stage script in ``stages/`` is a few lines::

    from dexknot.pipeline import run_stage
    run_stage("ingest", ingest_stage)

where ``ingest_stage(params, run)`` does the work with the validated params and
the stage's MLflow run. Errors the user can fix (any ``DexKnotError``: bad params, bad
recordings, a missing checkpoint) end the process with exit code 1 and one readable message, not a traceback.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from dexknot.config import Params, load_params, to_container
from dexknot.core.errors import DexKnotError
from dexknot.core.logs import configure_logging
from dexknot.core.parallel import ReplicaDone, is_training_replica
from dexknot.io.atomic import atomic_write_json

log = logging.getLogger("dexknot")

StageBody = Callable[[Params, Any], dict[str, Any]]


class UserFacingError(DexKnotError, RuntimeError):
    """An error about the user's data or setup found by a stage script: shown as one message, exit code 1."""


def run_stage(stage: str, body: StageBody, params_file: str | Path = "params.yaml",
              sections: tuple[str, ...] | None = None, section: str | None = None,
              metrics_path: Callable[[Params], str | Path] | None = None,
              datasets: Callable[[Params], Mapping[str, str | Path]] | None = None,
              system_metrics: bool = False) -> None:
    """Run one DVC stage: load params, open its MLflow run, call ``body``, write its metrics.

    ``datasets(params)`` names the stage's data inputs (``{"ingested": "data/ingested"}``): each is
    logged as an MLflow dataset with its DVC hash before ``body`` runs. ``system_metrics`` logs the
    machine's load every ``mlflow.system_metrics_interval_s`` (the training stages).

    ``body`` returns the stage's metrics; they are logged to MLflow (text entries as tags) and written,
    with the MLflow run id, to the path at ``params.<stage>.metrics``. A stage whose
    params section has another name (the ``train_policy@<method>`` stages read ``policy``)
    gives ``section``, and ``metrics_path(params)`` when the section has no single metrics file.
    """
    from dexknot.experiment_tracking import ReplicaRun, stage_run

    configure_logging()
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        params = load_params(params_file)
        section_name = section or stage
        section_params = getattr(params, section_name)
        if is_training_replica():
            # Lightning's ddp launcher re-runs this script per extra device: the replica trains, and
            # rank 0 alone owns the MLflow run and writes the outputs.
            try:
                body(params, ReplicaRun(stage))
            except ReplicaDone:
                return
            raise DexKnotError(f"stage {stage} ran as a training replica (LOCAL_RANK/NODE_RANK/RANK set) "
                               "but has no data-parallel fit")
        logged = {"seed": params.seed, section_name: to_container(section_params)}
        for name in sections or ():
            logged[name] = to_container(getattr(params, name))
        interval = params.mlflow.system_metrics_interval_s if system_metrics else None
        with stage_run(stage, logged, experiment=params.mlflow.experiment,
                       system_metrics_interval_s=interval) as run:
            for name, path in (datasets(params) if datasets is not None else {}).items():
                if Path(path).exists():
                    run.log_input_dataset(name, path, Path.cwd())
                else:
                    log.warning("stage %s: input %s (%s) does not exist; not logged as a dataset", stage, name, path)
            metrics = body(params, run)
            # Top-level text entries (e.g. which knot check scored the numbers) are run tags in MLflow.
            labels = {key: value for key, value in metrics.items() if isinstance(value, str)}
            run.set_tags(labels)
            run.log_metrics({key: value for key, value in metrics.items() if key not in labels})
            target = metrics_path(params) if metrics_path is not None else section_params.metrics
            atomic_write_json(target, {**metrics, **run.metrics_record()})
    except DexKnotError as exc:
        log.error("stage %s failed: %s", stage, exc)
        sys.exit(1)
