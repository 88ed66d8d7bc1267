"""The one place where pipeline stages talk to MLflow.

Every stage opens one MLflow run with :func:`stage_run`, logs its flattened
params, metrics and artifacts through the yielded :class:`StageRun`, and writes
:meth:`StageRun.metrics_record` into its DVC metrics file so that
``dvc exp show`` links each experiment to its MLflow run.

Where runs land
---------------
Without ``MLFLOW_TRACKING_URI`` the store is ``sqlite:///<main>/mlflow.db`` and
artifacts go to ``<main>/mlruns/<experiment>/``, where ``<main>`` is the *main* repository
root. ``dvc exp run --queue`` and ``--temp`` execute stages in a throw-away copy
of the repository (dvc 3.67: ``<main>/.dvc/tmp/exps/tmpXXXXXXXX/`` for queued
runs, ``<main>/.dvc/tmp/exps/standalone/tmpXXXXXXXX/`` for ``--temp``; the copy
is deleted afterwards), so a store relative to the working directory would be
lost with it. :func:`main_repo_root` maps any path inside such a copy back to
``<main>``.

``import mlflow`` (~1.3 s) and ``import pytorch_lightning`` (~3.5 s) happen
inside the functions that need them; MLflow decides about usage reports when it
is imported, so :func:`disable_usage_reports` must run first (``stage_run``
does that).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import numbers
import os
import re
import subprocess
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dexknot.core.errors import DexKnotError

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from pytorch_lightning.loggers import MLFlowLogger

logger = logging.getLogger(__name__)

ParamValue = str | int | float | bool

DEFAULT_EXPERIMENT = "dexknot"
DEFAULT_DB_NAME = "mlflow.db"
DEFAULT_ARTIFACT_DIR = "mlruns"

# Usage-report switches, set only when the user has not chosen a value.
USAGE_REPORT_ENV_DEFAULTS: dict[str, str] = {
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "DVC_NO_ANALYTICS": "1",
}

# Tag keys written on every stage run.
TAG_STAGE = "dexknot.stage"
TAG_ERROR = "dexknot.error"
TAG_GIT_COMMIT = "mlflow.source.git.commit"
TAG_DVC_EXP_NAME = "dvc.exp_name"
TAG_DVC_BASELINE_REV = "dvc.baseline_rev"
TAG_DVC_STAGE = "dvc.stage"

# DVC's temporary experiment workspaces live below this relative path of the
# main repository (queued: tmpXXXX directly below it; --temp: standalone/tmpXXXX).
DVC_EXPS_PARTS = (".dvc", "tmp", "exps")

# `git rev-parse HEAD` is local and answers in milliseconds; the bound only
# keeps a wedged git (e.g. a stale lock on a network file system) from
# hanging a stage.
GIT_TIMEOUT_S = 10.0

# Creating a new MLflow sqlite schema took ~2 s here; waiting much longer
# means another process died holding the lock or the disk is wedged.
STORE_LOCK_TIMEOUT_S = 120.0

_SQLITE_PREFIX = "sqlite:///"


class TrackingError(DexKnotError, RuntimeError):
    """The tracking store or repository layout is not usable; the message says why."""


def disable_usage_reports() -> None:
    """Turn MLflow's and DVC's usage reports off unless the environment already decides.

    MLflow reads ``MLFLOW_DISABLE_TELEMETRY`` when it is imported (and again for
    each event), so call this before ``import mlflow``. ``DVC_NO_ANALYTICS``
    only affects ``dvc`` processes started from here; for the ``dvc`` command
    itself set it in the shell or ``dvc config core.analytics false``.
    """
    for key, value in USAGE_REPORT_ENV_DEFAULTS.items():
        os.environ.setdefault(key, value)


def main_repo_root(start: str | os.PathLike[str] | None = None) -> Path:
    """The root of the main repository that ``start`` belongs to (absolute path).

    ``start`` defaults to ``$DVC_ROOT`` (set by DVC in stage processes; dvc 3.67
    points it at the main repository even for queued runs) or else the current
    directory. A path inside a DVC temporary experiment workspace
    (``<main>/.dvc/tmp/exps/...``) maps to ``<main>``. Otherwise the nearest
    ancestor holding a ``.dvc`` directory, then one holding ``.git``, is the root.

    Raises:
        TrackingError: no DVC or git repository contains ``start``.
    """
    if start is None:
        start = os.environ.get("DVC_ROOT") or os.getcwd()
    path = Path(start).expanduser().resolve()
    parts = path.parts
    width = len(DVC_EXPS_PARTS)
    # The outermost match is the main repository: the temp copy itself has a
    # `.dvc` directory, so checking for `.dvc` first would return the copy.
    for i in range(len(parts) - width + 1):
        if parts[i : i + width] == DVC_EXPS_PARTS:
            return Path(*parts[:i])
    candidates = (path, *path.parents)
    for marker in (".dvc", ".git"):
        for candidate in candidates:
            if (candidate / marker).exists():
                return candidate
    raise TrackingError(
        f"no DVC or git repository contains {path}: run inside the DexKnot repository, "
        "pass repo_root explicitly, or set MLFLOW_TRACKING_URI"
    )


def _sqlite_path(uri: str) -> tuple[str, str] | None:
    """(database path, '?query' suffix) of a ``sqlite:///`` file URI, else None."""
    if not uri.startswith(_SQLITE_PREFIX):
        return None
    path, sep, query = uri[len(_SQLITE_PREFIX) :].partition("?")
    if path in ("", ":memory:"):
        return None
    return path, sep + query


def resolve_tracking_uri(repo_root: str | os.PathLike[str] | None = None) -> str:
    """The MLflow tracking URI for a stage run.

    ``$MLFLOW_TRACKING_URI`` wins when set; a *relative* sqlite path in it
    (``sqlite:///x.db``) is taken relative to the main repository root rather
    than the working directory, so queued DVC experiments share one store.
    Otherwise ``sqlite:///<main root>/mlflow.db``. ``repo_root`` is any path in
    the repository (see :func:`main_repo_root`); it is only consulted when needed.
    """
    override = os.environ.get("MLFLOW_TRACKING_URI", "").strip()
    if override:
        sqlite = _sqlite_path(override)
        if sqlite is None or Path(sqlite[0]).is_absolute():
            return override
        db_path = main_repo_root(repo_root) / sqlite[0]
        logger.debug("relative sqlite store in MLFLOW_TRACKING_URI resolved to %s", db_path)
        return f"{_SQLITE_PREFIX}{db_path}{sqlite[1]}"
    return f"{_SQLITE_PREFIX}{main_repo_root(repo_root) / DEFAULT_DB_NAME}"


def resolve_artifact_location(tracking_uri: str, experiment: str) -> str | None:
    """Artifact root for a new experiment: ``<db dir>/mlruns/<experiment>`` for a sqlite file store.

    MLflow puts each run under ``<artifact root>/<run id>/artifacts``, so each
    experiment gets its own folder (characters other than letters, digits,
    ``._-`` become ``_``). None for other stores: an MLflow server decides its
    own artifact root.
    """
    sqlite = _sqlite_path(tracking_uri)
    if sqlite is None:
        return None
    folder = re.sub(r"[^A-Za-z0-9._-]", "_", experiment).strip(".") or "_"
    return (Path(sqlite[0]).parent / DEFAULT_ARTIFACT_DIR / folder).as_uri()


def _limit_param_value(key: str, value: str) -> str:
    from mlflow.utils.validation import MAX_PARAM_VAL_LENGTH

    if len(value) <= MAX_PARAM_VAL_LENGTH:
        return value
    marker = "..."
    logger.warning(
        "param %r is %d characters long; MLflow keeps at most %d, logging it truncated",
        key,
        len(value),
        MAX_PARAM_VAL_LENGTH,
    )
    return value[: MAX_PARAM_VAL_LENGTH - len(marker)] + marker


def _jsonable(value: Any) -> Any:
    """Plain JSON types for mappings/sequences from YAML, OmegaConf or numpy."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (str, bytes)):
        return value if isinstance(value, str) else value.decode(errors="replace")
    if isinstance(value, Sequence):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars, torch tensors
        return value.tolist()
    if value is None or isinstance(value, (bool, int, float)):
        return value
    return str(value)


def _param_scalar(value: Any) -> ParamValue:
    if isinstance(value, (bool, int, float, str)):
        return value
    if value is None:
        return "null"
    if hasattr(value, "item") and getattr(value, "ndim", 0) == 0:  # numpy / torch scalars
        return _param_scalar(value.item())
    if isinstance(value, Sequence) or hasattr(value, "tolist"):
        return json.dumps(_jsonable(value))
    return str(value)


def flatten_params(mapping: Mapping[str, Any], prefix: str = "") -> dict[str, ParamValue]:
    """Nested params as one level of dotted keys, ready for MLflow.

    ``{"encoder": {"lr": 1e-3, "dims": [64, 128]}}`` gives
    ``{"encoder.lr": 0.001, "encoder.dims": "[64, 128]"}``: nested mappings become
    dotted keys, lists/tuples their JSON string, None ``"null"``, an empty mapping
    ``"{}"``. String values longer than MLflow's limit (6000 characters) are
    truncated with a warning.

    Raises:
        ValueError: two entries flatten to the same key (``"a.b"`` and ``{"a": {"b"}}``).
    """
    out: dict[str, ParamValue] = {}

    def walk(node: Mapping[str, Any], path: str) -> None:
        if not node and path:
            put(path, "{}")
            return
        for raw_key, value in node.items():
            key = f"{path}.{raw_key}" if path else str(raw_key)
            if isinstance(value, Mapping):
                walk(value, key)
            else:
                put(key, _param_scalar(value))

    def put(key: str, value: ParamValue) -> None:
        if key in out:
            raise ValueError(f"params: key {key!r} occurs twice after flattening nested keys with '.'")
        out[key] = _limit_param_value(key, value) if isinstance(value, str) else value

    walk(mapping, prefix)
    return out


def _flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for raw_key, value in metrics.items():
        key = f"{prefix}.{raw_key}" if prefix else str(raw_key)
        if isinstance(value, Mapping):
            out.update(_flatten_metrics(value, key))
            continue
        if isinstance(value, (str, bytes)) or not (
            isinstance(value, numbers.Real) or hasattr(value, "item")
        ):
            raise TypeError(f"metrics: {key!r} must be a real number, got {type(value).__name__} {value!r}")
        try:
            out[key] = float(value)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"metrics: {key!r} must be a real number (a scalar), got {value!r}") from exc
    return out


def _git_commit(cwd: Path) -> str | None:
    """``git rev-parse HEAD`` in ``cwd``, or None outside a git checkout / without git."""
    try:
        proc = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT_S,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        logger.debug("no git commit for %s: %s", cwd, exc)
        return None
    commit = proc.stdout.strip()
    return commit if proc.returncode == 0 and commit else None


@contextlib.contextmanager
def _store_init_lock(db_path: str | None) -> Iterator[None]:
    """Serialise the first use of a sqlite store across processes.

    Parallel queued experiments (``dvc queue start -j 2``) otherwise race in
    MLflow's schema migrations on a new database (measured: the second one fails
    with alembic "expected to match one row ... 0 found"). No-op for other stores.
    """
    if db_path is None:
        yield
        return
    from filelock import FileLock, Timeout

    lock = FileLock(f"{db_path}.lock")
    try:
        lock.acquire(timeout=STORE_LOCK_TIMEOUT_S)
    except Timeout as exc:
        raise TrackingError(
            f"MLflow store {db_path}: lock {lock.lock_file} still held after {STORE_LOCK_TIMEOUT_S:.0f} s"
        ) from exc
    try:
        yield
    finally:
        lock.release()


def _get_or_create_experiment(client: MlflowClient, name: str, artifact_location: str | None) -> str:
    from mlflow.exceptions import MlflowException
    from mlflow.protos.databricks_pb2 import RESOURCE_ALREADY_EXISTS, ErrorCode

    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        try:
            return client.create_experiment(name, artifact_location=artifact_location)
        except MlflowException as exc:
            # Parallel queue workers may create it between our lookup and create.
            if exc.error_code != ErrorCode.Name(RESOURCE_ALREADY_EXISTS):
                raise
            experiment = client.get_experiment_by_name(name)
            if experiment is None:
                raise
    if experiment.lifecycle_stage != "active":
        raise TrackingError(
            f"MLflow experiment {name!r} is deleted in this store; restore it "
            f"(`mlflow experiments restore --experiment-id {experiment.experiment_id}`) or use another name"
        )
    location = experiment.artifact_location or ""
    if "/".join(DVC_EXPS_PARTS) in location:
        logger.warning(
            "MLflow experiment %r stores artifacts in a DVC temporary workspace (%s); "
            "they are deleted with it. Recreate the experiment from the main repository.",
            name,
            location,
        )
    return experiment.experiment_id


class StageRun:
    """One stage's open MLflow run; get it from :func:`stage_run`.

    Attributes:
        run_id: MLflow run id.
        experiment_id: MLflow experiment id.
        tracking_uri: the store the run lives in.
        stage: the stage name.
        client: the ``MlflowClient`` used (for anything not wrapped here).
    """

    def __init__(self, client: MlflowClient, run_id: str, experiment_id: str, tracking_uri: str, stage: str):
        self.client = client
        self.run_id = run_id
        self.experiment_id = experiment_id
        self.tracking_uri = tracking_uri
        self.stage = stage

    def __repr__(self) -> str:
        return f"StageRun(stage={self.stage!r}, run_id={self.run_id!r}, tracking_uri={self.tracking_uri!r})"

    def log_params(self, params: Mapping[str, Any]) -> None:
        """Log more params, flattened like :func:`flatten_params`.

        MLflow refuses to change a param already logged with another value.
        """
        from mlflow.entities import Param
        from mlflow.utils.validation import MAX_PARAMS_TAGS_PER_BATCH

        items = [Param(k, str(v)) for k, v in flatten_params(params).items()]
        for i in range(0, len(items), MAX_PARAMS_TAGS_PER_BATCH):
            self.client.log_batch(self.run_id, params=items[i : i + MAX_PARAMS_TAGS_PER_BATCH])

    def log_metrics(self, metrics: Mapping[str, Any], step: int | None = None) -> None:
        """Log scalar metrics (nested mappings give dotted keys) at ``step`` (default 0).

        Raises:
            TypeError: a value is not a real scalar; the message names its key.
        """
        from mlflow.entities import Metric
        from mlflow.utils.validation import MAX_METRICS_PER_BATCH

        timestamp_ms = int(time.time() * 1000)
        items = [
            Metric(key, value, timestamp_ms, 0 if step is None else int(step))
            for key, value in _flatten_metrics(metrics).items()
        ]
        non_finite = [m.key for m in items if not math.isfinite(m.value)]
        if non_finite:
            logger.warning("stage %s logs non-finite metrics: %s", self.stage, ", ".join(non_finite))
        for i in range(0, len(items), MAX_METRICS_PER_BATCH):
            self.client.log_batch(self.run_id, metrics=items[i : i + MAX_METRICS_PER_BATCH])

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set run tags (values stringified)."""
        from mlflow.entities import RunTag
        from mlflow.utils.validation import MAX_PARAMS_TAGS_PER_BATCH

        items = [RunTag(str(k), str(v)) for k, v in tags.items()]
        for i in range(0, len(items), MAX_PARAMS_TAGS_PER_BATCH):
            self.client.log_batch(self.run_id, tags=items[i : i + MAX_PARAMS_TAGS_PER_BATCH])

    def log_artifact(self, path: str | os.PathLike[str], artifact_path: str | None = None) -> None:
        """Copy a file, or a directory's contents, into the run's artifacts under ``artifact_path``.

        Raises:
            FileNotFoundError: ``path`` does not exist.
        """
        path = Path(path)
        if path.is_dir():
            self.client.log_artifacts(self.run_id, str(path), artifact_path)
        elif path.is_file():
            self.client.log_artifact(self.run_id, str(path), artifact_path)
        else:
            raise FileNotFoundError(f"artifact {path} of stage {self.stage!r} does not exist")

    def log_dict(self, dictionary: Mapping[str, Any], artifact_file: str) -> None:
        """Store a mapping as a JSON (``.json``) or YAML (``.yaml``/``.yml``) artifact file."""
        self.client.log_dict(self.run_id, _jsonable(dictionary), artifact_file)

    def log_figure(self, figure: Any, artifact_file: str) -> None:
        """Store a matplotlib or plotly figure as an artifact (``.png``, ``.svg``, ``.html``...)."""
        self.client.log_figure(self.run_id, figure, artifact_file)

    def metrics_record(self) -> dict[str, str]:
        """What the stage puts into its DVC metrics file to link the experiment to this run."""
        return {"mlflow_run_id": self.run_id, "mlflow_experiment_id": self.experiment_id}


class ReplicaRun:
    """The stand-in :class:`StageRun` of a data-parallel training replica: it logs nothing.

    Only global rank 0 owns the stage's MLflow run; a replica runs the same stage body up
    to the end of its fit (:class:`dexknot.core.parallel.ReplicaDone`).
    """

    run_id = ""
    experiment_id = ""
    tracking_uri = ""

    def __init__(self, stage: str):
        self.stage = stage

    def log_params(self, params: Mapping[str, Any]) -> None:
        """Nothing: rank 0 logs."""

    def log_metrics(self, metrics: Mapping[str, Any], step: int | None = None) -> None:
        """Nothing: rank 0 logs."""

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Nothing: rank 0 logs."""

    def log_artifact(self, path: str | os.PathLike[str], artifact_path: str | None = None) -> None:
        """Nothing: rank 0 logs."""

    def log_dict(self, dictionary: Mapping[str, Any], artifact_file: str) -> None:
        """Nothing: rank 0 logs."""

    def log_figure(self, figure: Any, artifact_file: str) -> None:
        """Nothing: rank 0 logs."""

    def metrics_record(self) -> dict[str, str]:
        return {}


@contextlib.contextmanager
def stage_run(
    stage: str,
    params: Mapping[str, Any],
    experiment: str = DEFAULT_EXPERIMENT,
    repo_root: str | os.PathLike[str] | None = None,
) -> Iterator[StageRun]:
    """Open the MLflow run of one pipeline stage; end it when the block exits.

    The run is named ``$DVC_EXP_NAME`` under ``dvc exp run`` and ``stage``
    otherwise, tagged ``dexknot.stage``, ``mlflow.source.git.commit`` (HEAD of
    the working copy, when it is a git checkout), ``dvc.exp_name``,
    ``dvc.baseline_rev`` (``$DVC_EXP_BASELINE_REV``) and ``dvc.stage``
    (``$DVC_STAGE``) where set, and gets ``params`` flattened. A new experiment
    is created with its artifacts beside a sqlite store
    (``<main>/mlruns/<experiment>/<run id>/artifacts``).

    The run ends FINISHED; if the block raises it ends FAILED (KILLED on
    Ctrl-C) with the error in tag ``dexknot.error``, and the exception propagates.

    Args:
        stage: stage name (as in dvc.yaml).
        params: the stage's params (nested mappings allowed).
        experiment: MLflow experiment name.
        repo_root: any path inside the repository; default ``$DVC_ROOT`` or cwd.
    """
    disable_usage_reports()
    from mlflow import MlflowClient
    from mlflow.entities import RunStatus
    from mlflow.tracking.context.git_context import GitRunContext
    from mlflow.tracking.context.registry import resolve_tags
    from mlflow.utils.validation import MAX_TAG_VAL_LENGTH

    tracking_uri = resolve_tracking_uri(repo_root)
    sqlite = _sqlite_path(tracking_uri)
    if sqlite is not None and not Path(sqlite[0]).parent.is_dir():
        raise TrackingError(f"MLflow store {tracking_uri}: directory {Path(sqlite[0]).parent} does not exist")
    with _store_init_lock(sqlite[0] if sqlite else None):
        # MlflowClient creates (and migrates) a sqlite schema in its constructor.
        client = MlflowClient(tracking_uri=tracking_uri)
        experiment_id = _get_or_create_experiment(
            client, experiment, resolve_artifact_location(tracking_uri, experiment)
        )

    workspace = Path(repo_root) if repo_root is not None else Path.cwd()
    own_tags = {TAG_STAGE: stage}
    commit = _git_commit(workspace)
    if commit:
        own_tags[TAG_GIT_COMMIT] = commit
    for tag, env in (
        (TAG_DVC_EXP_NAME, "DVC_EXP_NAME"),
        (TAG_DVC_BASELINE_REV, "DVC_EXP_BASELINE_REV"),
        (TAG_DVC_STAGE, "DVC_STAGE"),
    ):
        if os.environ.get(env):
            own_tags[tag] = os.environ[env]
    # MLflow's git context looks at sys.argv[0]'s repository (pytest's, dvc's): ours is right.
    tags = resolve_tags(own_tags, ignore=[GitRunContext])
    run_name = os.environ.get("DVC_EXP_NAME") or stage
    run = client.create_run(experiment_id, tags=tags, run_name=run_name)
    handle = StageRun(client, run.info.run_id, experiment_id, tracking_uri, stage)
    logger.info("stage %s: MLflow run %s (%s) in %s", stage, handle.run_id, run_name, tracking_uri)
    try:
        handle.log_params(params)
        yield handle
    except BaseException as exc:
        status = RunStatus.KILLED if isinstance(exc, KeyboardInterrupt) else RunStatus.FAILED
        # Recording the failure must never hide the stage's own exception.
        try:
            handle.set_tags({TAG_ERROR: f"{type(exc).__name__}: {exc}"[:MAX_TAG_VAL_LENGTH]})
            client.set_terminated(handle.run_id, RunStatus.to_string(status))
        except Exception:
            logger.exception("could not mark MLflow run %s as %s", handle.run_id, RunStatus.to_string(status))
        raise
    else:
        client.set_terminated(handle.run_id, RunStatus.to_string(RunStatus.FINISHED))


def lightning_logger(run: StageRun | ReplicaRun, prefix: str = "") -> MLFlowLogger | bool:
    """A Lightning ``MLFlowLogger`` writing into ``run`` (same store, same run id).

    Lightning marks the run FINISHED/FAILED when ``fit`` ends; the enclosing
    :func:`stage_run` sets the final status when the stage ends. The logger has
    no ``save_dir`` for a sqlite store: give ``ModelCheckpoint(dirpath=...)``.
    Module hyperparameters Lightning logs must not contradict params already
    logged under the same key (MLflow refuses changed param values).
    """
    from pytorch_lightning.loggers import MLFlowLogger

    if isinstance(run, ReplicaRun):
        return False
    return MLFlowLogger(tracking_uri=run.tracking_uri, run_id=run.run_id, prefix=prefix, log_model=False)
