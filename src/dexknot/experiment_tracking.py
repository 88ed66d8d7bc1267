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

Pipeline runs
-------------
Each stage's run is nested under one parent run per pipeline run (:func:`pipeline_identity`:
the DVC experiment, or the commit of a plain ``dvc repro``), so the UI's runs table has one
row per pipeline run to expand or compare. The experiment is tagged for model development
(``mlflow.experimentKind``); :func:`training_view_url` is the link that opens MLflow 3.18's
runs table. Stage inputs are MLflow datasets whose digest is their DVC hash
(:meth:`StageRun.log_input_dataset`).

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
import warnings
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
# The MLflow UI (3.x) opens an experiment tagged with this kind on its runs table ("Model training");
# untagged experiments open in GenAI mode on "Send your first trace". Accepted values are the UI's
# ExperimentKind enum (genai_development, custom_model_development, finetuning, ...).
TAG_EXPERIMENT_KIND = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
# The UI nests a run under the run whose id this tag holds.
TAG_PARENT_RUN_ID = "mlflow.parentRunId"
# The stable key of one pipeline run (one `dvc exp run` / `dvc repro`): its stages find their parent by it.
TAG_PIPELINE_KEY = "dexknot.pipeline_key"
TAG_DVC_HASH = "dvc.hash"
DATASET_CONTEXT_TAG = "mlflow.data.context"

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
    """The id of experiment ``name`` (created if missing), tagged for model development unless the user chose a kind."""
    experiment_id = _find_or_create_experiment(client, name, artifact_location)
    if TAG_EXPERIMENT_KIND not in client.get_experiment(experiment_id).tags:
        client.set_experiment_tag(experiment_id, TAG_EXPERIMENT_KIND, EXPERIMENT_KIND)
    return experiment_id


def _find_or_create_experiment(client: MlflowClient, name: str, artifact_location: str | None) -> str:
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


def training_view_url(base_url: str, experiment_id: str) -> str:
    """The MLflow 3.18 UI's link to ``experiment_id``'s runs table in its "Model training" view.

    The UI's landing view is a per-browser setting (local storage ``mlflow.workflowType``,
    default "genai": "Send your first trace"), which overrides the experiment's
    ``mlflow.experimentKind``; the ``workflowType=machine_learning`` query opens the runs
    table whatever the browser had chosen. ``base_url``: e.g. ``http://127.0.0.1:5000``.
    """
    return f"{base_url.rstrip('/')}/#/experiments/{experiment_id}/runs?workflowType=machine_learning"


def pipeline_identity(commit: str | None) -> tuple[str, str]:
    """(key, run name) of the pipeline run the current stage belongs to.

    Under ``dvc exp run`` every stage process sees the same ``$DVC_EXP_NAME`` and
    ``$DVC_EXP_BASELINE_REV``: the key is ``exp:<name>@<baseline rev>`` and the name the
    experiment's. A plain ``dvc repro`` (or a stage script run by hand) belongs to the
    commit it runs on: key ``commit:<sha>``, name ``repro <sha[:8]>``; so all ``dvc repro``
    runs on one commit share a parent. Without git: key and name ``workspace``.
    """
    exp_name = os.environ.get("DVC_EXP_NAME")
    if exp_name:
        baseline = os.environ.get("DVC_EXP_BASELINE_REV") or commit or "workspace"
        return f"exp:{exp_name}@{baseline}", exp_name
    if commit:
        return f"commit:{commit}", f"repro {commit[:8]}"
    return "workspace", "workspace"


def _parent_run_id(client: MlflowClient, experiment_id: str, key: str, name: str, tags: Mapping[str, str],
                   db_path: str | None) -> str:
    """The id of the pipeline's parent run (tag ``dexknot.pipeline_key`` = ``key``), created on first use.

    Stages run one after another in separate processes; the store lock makes find-or-create
    atomic for a sqlite store (parallel queued experiments have different keys anyway).
    """
    from mlflow.entities import RunStatus

    quoted = key.replace("'", "\\'")
    with _store_init_lock(db_path):
        found = client.search_runs([experiment_id], filter_string=f"tags.`{TAG_PIPELINE_KEY}` = '{quoted}'",
                                   max_results=1, order_by=["attributes.start_time ASC"])
        if found:
            run_id = found[0].info.run_id
            client.update_run(run_id, status=RunStatus.to_string(RunStatus.RUNNING))
            return run_id
        run = client.create_run(experiment_id, tags={**tags, TAG_PIPELINE_KEY: key}, run_name=name)
        return run.info.run_id


def dvc_hash(path: str | os.PathLike[str], repo_root: str | os.PathLike[str]) -> str | None:
    """DVC's md5 of ``path`` (``<md5>.dir`` for a folder): an out in ``dvc.lock``, else ``<path>.dvc``; else None.

    ``dvc repro`` rewrites ``dvc.lock`` after each stage, so the outputs of earlier stages
    carry their new hashes when a later stage starts.
    """
    import yaml

    root = Path(repo_root).resolve()
    target = Path(path)
    try:
        rel = (target if target.is_absolute() else root / target).resolve().relative_to(root).as_posix()
    except ValueError:
        return None
    lock = root / "dvc.lock"
    if lock.is_file():
        stages = (yaml.safe_load(lock.read_text()) or {}).get("stages", {})
        for entry in stages.values():
            for out in entry.get("outs", []) or []:
                if out.get("path") == rel and out.get("md5"):
                    return str(out["md5"])
    pointer = root / f"{rel}.dvc"
    if pointer.is_file():
        outs = (yaml.safe_load(pointer.read_text()) or {}).get("outs", []) or []
        if outs and outs[0].get("md5"):
            return str(outs[0]["md5"])
    return None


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

    def log_input_dataset(self, name: str, path: str | os.PathLike[str], repo_root: str | os.PathLike[str],
                          context: str = "input") -> str | None:
        """Log the file or folder ``path`` as an MLflow dataset input (the UI's Datasets column).

        The dataset's digest is its DVC hash (:func:`dvc_hash`; also tag ``dvc.hash``) so two
        runs on the same data show the same digest; data DVC does not track gets MLflow's own
        digest of name and source. Returns the DVC hash or None.

        Raises:
            FileNotFoundError: ``path`` does not exist.
        """
        from mlflow.data.dataset_source_registry import resolve_dataset_source
        from mlflow.data.meta_dataset import MetaDataset
        from mlflow.entities import DatasetInput, InputTag

        root = Path(repo_root)
        target = Path(path) if Path(path).is_absolute() else root / path
        if not target.exists():
            raise FileNotFoundError(f"dataset {name!r} of stage {self.stage!r}: {target} does not exist")
        digest = dvc_hash(target, root)
        with warnings.catch_warnings():
            # MLflow registers its local-file source for both "" and "file" schemes and warns that the
            # path "can be interpreted in multiple ways" (both are LocalArtifactDatasetSource).
            warnings.filterwarnings("ignore", message="The specified dataset source can be interpreted")
            source = resolve_dataset_source(target.resolve().as_uri())
        # MLflow keeps at most 36 digest characters; a DVC md5 is 32 (+ ".dir").
        dataset = MetaDataset(source, name=name, digest=digest[:36] if digest else None)
        tags = [InputTag(DATASET_CONTEXT_TAG, context)]
        if digest:
            tags.append(InputTag(TAG_DVC_HASH, digest))
        self.client.log_inputs(self.run_id, datasets=[DatasetInput(dataset._to_mlflow_entity(), tags=tags)])
        return digest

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

    def log_input_dataset(self, name: str, path: str | os.PathLike[str], repo_root: str | os.PathLike[str],
                          context: str = "input") -> str | None:
        """Nothing: rank 0 logs."""
        return None

    def metrics_record(self) -> dict[str, str]:
        return {}


@contextlib.contextmanager
def stage_run(
    stage: str,
    params: Mapping[str, Any],
    experiment: str = DEFAULT_EXPERIMENT,
    repo_root: str | os.PathLike[str] | None = None,
    system_metrics_interval_s: float | None = None,
) -> Iterator[StageRun]:
    """Open the MLflow run of one pipeline stage, nested under its pipeline run; end it when the block exits.

    The run is named ``stage`` and nested (tag ``mlflow.parentRunId``) under the parent run
    of the pipeline run it belongs to, found or created by :func:`pipeline_identity`'s key
    (named after ``$DVC_EXP_NAME`` under ``dvc exp run``, ``repro <commit>`` otherwise).
    Both carry ``mlflow.source.git.commit`` (HEAD of the working copy, when it is a git
    checkout), ``dvc.exp_name`` and ``dvc.baseline_rev`` (``$DVC_EXP_BASELINE_REV``) where
    set; the stage run also ``dexknot.stage`` and ``dvc.stage`` (``$DVC_STAGE``), and gets
    ``params`` flattened. A new experiment is created with its artifacts beside a sqlite
    store (``<main>/mlruns/<experiment>/<run id>/artifacts``) and tagged
    ``mlflow.experimentKind=custom_model_development`` so the UI opens on its runs.

    The run ends FINISHED; if the block raises it ends FAILED (KILLED on
    Ctrl-C) with the error in tag ``dexknot.error``, and the exception propagates.
    The parent takes the status of its latest stage.

    Args:
        stage: stage name (as in dvc.yaml).
        params: the stage's params (nested mappings allowed).
        experiment: MLflow experiment name.
        repo_root: any path inside the repository; default ``$DVC_ROOT`` or cwd.
        system_metrics_interval_s: log CPU, memory, disk, network (and GPU where
            ``nvidia-ml-py`` is installed) as ``system/*`` metrics every so many seconds
            while the block runs; None: none.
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
    pipeline_tags: dict[str, str] = {}
    commit = _git_commit(workspace)
    if commit:
        pipeline_tags[TAG_GIT_COMMIT] = commit
    for tag, env in ((TAG_DVC_EXP_NAME, "DVC_EXP_NAME"), (TAG_DVC_BASELINE_REV, "DVC_EXP_BASELINE_REV")):
        if os.environ.get(env):
            pipeline_tags[tag] = os.environ[env]
    # MLflow's git context looks at sys.argv[0]'s repository (pytest's, dvc's): ours is right.
    key, parent_name = pipeline_identity(commit)
    parent_id = _parent_run_id(client, experiment_id, key, parent_name,
                               resolve_tags(pipeline_tags, ignore=[GitRunContext]), sqlite[0] if sqlite else None)
    own_tags = {**pipeline_tags, TAG_STAGE: stage, TAG_PARENT_RUN_ID: parent_id}
    if os.environ.get("DVC_STAGE"):
        own_tags[TAG_DVC_STAGE] = os.environ["DVC_STAGE"]
    tags = resolve_tags(own_tags, ignore=[GitRunContext])
    run = client.create_run(experiment_id, tags=tags, run_name=stage)
    handle = StageRun(client, run.info.run_id, experiment_id, tracking_uri, stage)
    logger.info("stage %s: MLflow run %s under %s (%s) in %s", stage, handle.run_id, parent_name, parent_id,
                tracking_uri)
    monitor = None
    try:
        handle.log_params(params)
        if system_metrics_interval_s is not None:
            from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

            monitor = SystemMetricsMonitor(handle.run_id, sampling_interval=system_metrics_interval_s,
                                           tracking_uri=tracking_uri)
            monitor.start()
        yield handle
    except BaseException as exc:
        status = RunStatus.KILLED if isinstance(exc, KeyboardInterrupt) else RunStatus.FAILED
        # Recording the failure must never hide the stage's own exception.
        try:
            _stop_monitor(monitor, client, handle.run_id)
            handle.set_tags({TAG_ERROR: f"{type(exc).__name__}: {exc}"[:MAX_TAG_VAL_LENGTH]})
            client.set_terminated(handle.run_id, RunStatus.to_string(status))
            client.set_terminated(parent_id, RunStatus.to_string(status))
        except Exception:
            logger.exception("could not mark MLflow run %s as %s", handle.run_id, RunStatus.to_string(status))
        raise
    else:
        _stop_monitor(monitor, client, handle.run_id)
        client.set_terminated(handle.run_id, RunStatus.to_string(RunStatus.FINISHED))
        client.set_terminated(parent_id, RunStatus.to_string(RunStatus.FINISHED))


def _stop_monitor(monitor: Any, client: MlflowClient, run_id: str) -> None:
    """Stop a ``SystemMetricsMonitor`` before the run ends, with at least one sample logged.

    MLflow's monitor publishes a sample only after a whole sampling interval has passed, and
    drops what it collected when it is stopped sooner: a stage shorter than one interval (or whose
    monitor thread was not scheduled in time on busy cores) logged no system metrics at all.
    """
    if monitor is None:
        return
    monitor.finish()
    if not any(key.startswith("system/") for key in client.get_run(run_id).data.metrics):
        monitor.collect_metrics()
        monitor.publish_metrics(monitor.aggregate_metrics())
        monitor.mlflow_logger.flush()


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
    pl_logger = MLFlowLogger(tracking_uri=run.tracking_uri, run_id=run.run_id, prefix=prefix, log_model=False)
    # The logger sets mlflow's process-wide tracking URI the first time it touches its client (and only then):
    # touched here, with that URI put back, no later lookup in this process (a models:/ download) is sent to
    # this run's store instead of the one the environment names.
    with _process_tracking_uri_kept():
        _ = pl_logger.experiment
    return pl_logger


@contextlib.contextmanager
def _process_tracking_uri_kept() -> Iterator[None]:
    """Put mlflow's process-wide tracking URI back as it was on exit: its module global and ``MLFLOW_TRACKING_URI``.

    ``mlflow.set_tracking_uri`` writes both (the variable for subprocesses) and unsets the variable when given
    None, so each is saved and restored on its own. The module global is private (mlflow pinned in pyproject).
    """
    import mlflow
    from mlflow.tracking._tracking_service import utils as tracking_utils

    saved_uri = tracking_utils._tracking_uri
    saved_env = os.environ.get("MLFLOW_TRACKING_URI")
    try:
        yield
    finally:
        mlflow.set_tracking_uri(saved_uri)
        if saved_env is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = saved_env
