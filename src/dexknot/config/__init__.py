"""Typed schema of ``params.yaml``, the single source of truth for every knob.

The file is merged onto OmegaConf structured configs built from the frozen
dataclasses of this package, so an unknown key or a wrong type is refused by OmegaConf.
Ranges and choices live in each field's ``metadata`` (``min``, ``max``,
``choices``) and are checked by :func:`validate`. Every failure is raised as
:class:`ParamsError` naming the file, the dotted key, the value and what is
allowed. The ``cloud`` block is written once: each of :data:`CLOUD_USES` takes
from it every key it does not set itself.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dexknot.config.deploy import DeployParams
from dexknot.config.encoder import EncoderParams, EncoderScalingParams, PairsParams
from dexknot.config.evaluation import (EVALUATION_METHODS, CheckKnotsParams, DataScalingParams, EvaluateParams,
                                      LearningCurveParams, RobotClientParams)
from dexknot.config.ingest import AnnotateParams, IngestParams
from dexknot.config.perception import CloudParams, TrackParams
from dexknot.config.policy import METHODS, DemosParams, PolicyParams
from dexknot.config.schema import ParamsError, param, validate
from dexknot.config.sim import (ExpertParams, ExpertScriptParams, KnotParams, RobotParams, SynthDeformationParams,
                                SynthDepthNoiseParams, SynthFamilyParams, SynthHandParams, SynthParams,
                                SynthPhysicsParams, SynthStartParams, SynthWorldParams)
from dexknot.core.labels import DEFORMATION_LABELS

# One module per group of sections (config/sim.py, evaluation.py, ingest.py, perception.py, encoder.py,
# policy.py, deploy.py); the names are re-exported so that `from dexknot.config import X` works.
__all__ = ["CLOUD_USES", "DEFORMATION_LABELS", "EVALUATION_METHODS", "AnnotateParams", "CheckKnotsParams",
           "CloudParams", "DataScalingParams", "DemosParams", "DeployParams", "EncoderParams", "EncoderScalingParams", "EvaluateParams", "ExpertParams",
           "ExpertScriptParams", "IngestParams", "KnotParams", "LearningCurveParams", "MlflowParams", "PairsParams", "Params",
           "ParamsError", "PolicyParams", "RobotClientParams", "RobotParams", "SynthDeformationParams",
           "SynthDepthNoiseParams", "SynthFamilyParams", "SynthHandParams", "SynthParams", "SynthPhysicsParams",
           "SynthStartParams", "SynthWorldParams", "TrackParams", "leaves", "load_params", "param", "to_container",
           "to_yaml", "validate"]

# The clouds built from params.yaml ``cloud``: each use holds only the keys that differ from it.
CLOUD_USES = ("track.cloud", "demos.identify_cloud", "demos.policy_cloud")


@dataclass(frozen=True)
class MlflowParams:
    """MLflow tracking (shared by every stage)."""

    experiment: str = param("dexknot", help="MLflow experiment name")
    system_metrics_interval_s: float = param(10.0, min=0.1, help="the training stages log CPU/memory/disk/"
                                                                 "network/GPU as system/* metrics this often (s)")


@dataclass(frozen=True)
class Params:
    """Root of ``params.yaml``."""

    seed: int = param(0, min=0, max=2**32 - 1, help="root seed; each stage derives its own from it")
    trained_methods: list[str] = param(list(METHODS), choices=METHODS,
                                       help="policies the pipeline trains, one train_policy@<method> stage "
                                            "each (the ablation experiments train dexknot only)")
    mlflow: MlflowParams = field(default_factory=MlflowParams)
    synth: SynthParams = field(default_factory=SynthParams)
    expert: ExpertParams = field(default_factory=ExpertParams)
    robot: RobotParams = field(default_factory=RobotParams)
    knot: KnotParams = field(default_factory=KnotParams)
    check_knots: CheckKnotsParams = field(default_factory=CheckKnotsParams)
    cloud: CloudParams = field(default_factory=CloudParams)
    ingest: IngestParams = field(default_factory=IngestParams)
    track: TrackParams = field(default_factory=TrackParams)
    pairs: PairsParams = field(default_factory=PairsParams)
    encoder: EncoderParams = field(default_factory=EncoderParams)
    encoder_scaling: EncoderScalingParams = field(default_factory=EncoderScalingParams)
    demos: DemosParams = field(default_factory=DemosParams)
    policy: PolicyParams = field(default_factory=PolicyParams)
    annotate: AnnotateParams = field(default_factory=AnnotateParams)
    evaluate: EvaluateParams = field(default_factory=EvaluateParams)
    learning_curve: LearningCurveParams = field(default_factory=LearningCurveParams)
    data_scaling: DataScalingParams = field(default_factory=DataScalingParams)
    deploy: DeployParams = field(default_factory=DeployParams)
    robot_client: RobotClientParams = field(default_factory=RobotClientParams)

    def __post_init__(self) -> None:
        # A method evaluated or deployed but not trained would read a stale folder (or none).
        trained = set(self.trained_methods)
        untrained = [m for m in self.evaluate.methods if m in METHODS and m not in trained]
        if untrained:
            raise ValueError(f"evaluate.methods: {untrained} are not trained; add them to trained_methods "
                             f"({self.trained_methods}) or drop them from evaluate.methods")
        uncurved = [m for m in self.learning_curve.methods if m not in trained]
        if uncurved:
            raise ValueError(f"learning_curve.methods: {uncurved} are not trained; add them to trained_methods "
                             f"({self.trained_methods}) or drop them from learning_curve.methods")
        if self.deploy.method not in trained:
            raise ValueError(f"deploy.method: {self.deploy.method!r} is not trained; expected one of "
                             f"trained_methods {self.trained_methods}")


def load_params(path: str | Path = "params.yaml", overrides: list[str] | None = None) -> Params:
    """Load, type-check and range-check a params file.

    Args:
        path: the YAML file.
        overrides: dotlist overrides such as ``["ingest.workers=2"]`` (as ``dvc exp run -S``).
    Raises:
        ParamsError: naming the file, the key, the value and what was expected.
    """
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: params file not found")
    schema = OmegaConf.structured(Params)
    try:
        given = OmegaConf.merge(OmegaConf.load(path), OmegaConf.from_dotlist(overrides or []))
        merged = OmegaConf.merge(schema, _with_clouds(given, OmegaConf.merge(schema, given)))
        params = OmegaConf.to_object(merged)
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or "?"
        raise ParamsError(f"{path}: {key}: {exc.msg if hasattr(exc, 'msg') else exc}".splitlines()[0]) from exc
    except ValueError as exc:  # a dataclass __post_init__ check across several fields
        raise ParamsError(f"{path}: {exc}".splitlines()[0]) from exc
    except Exception as exc:  # YAML syntax errors come from the yaml parser
        raise ParamsError(f"{path}: cannot parse: {exc}") from exc
    try:
        validate(params)
    except ParamsError as exc:
        raise ParamsError(f"{path}: {exc}") from exc
    return params


def _with_clouds(given: DictConfig, merged: DictConfig) -> DictConfig:
    """``given`` (the file and overrides) with each of :data:`CLOUD_USES` filled from ``cloud``.

    A key a use sets itself wins; a key whose code default differs for that use (``_track_cloud``,
    ``_policy_cloud``) keeps it; every other key is the ``cloud`` block's (``merged``: the validated
    merge of ``given`` onto the schema).
    """
    defaults = Params()
    shared = OmegaConf.to_container(merged.cloud)
    filled = copy.deepcopy(given)
    for use in CLOUD_USES:
        own = OmegaConf.select(given, use)
        own_keys = set(own.keys()) if isinstance(own, DictConfig) else set()
        section, name = use.split(".")
        use_default = getattr(getattr(defaults, section), name)
        for key, value in shared.items():
            if key not in own_keys and getattr(use_default, key) == getattr(defaults.cloud, key):
                OmegaConf.update(filled, f"{use}.{key}", value, merge=False)
    return filled


def leaves(params: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``(dotted key, value)`` of every leaf of a params dataclass tree (lists are values)."""
    if dataclasses.is_dataclass(params):
        for f in dataclasses.fields(params):
            yield from leaves(getattr(params, f.name), f"{prefix}{f.name}.")
    else:
        yield prefix[:-1], params


def to_container(params: Any) -> dict:
    """The params as plain nested dicts (for logging and printing)."""
    return dataclasses.asdict(params)


def to_yaml(params: Any) -> str:
    """The resolved params as YAML text."""
    return OmegaConf.to_yaml(OmegaConf.create(to_container(params)))
