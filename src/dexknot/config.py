"""Typed schema of ``params.yaml``, the single source of truth for every knob.

The file is merged onto OmegaConf structured configs built from the frozen
dataclasses below, so an unknown key or a wrong type is refused by OmegaConf.
Ranges and choices live in each field's ``metadata`` (``min``, ``max``,
``choices``) and are checked by :func:`validate`. Every failure is raised as
:class:`ParamsError` naming the file, the dotted key, the value and what is
allowed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

DEFORMATION_LABELS = ("VC", "HC", "DC", "TF", "IF")


class ParamsError(ValueError):
    """A params file (or override) that does not match the schema."""


def _spec(default: Any, *, min: float | None = None, max: float | None = None,
          choices: tuple | None = None, help: str = "") -> Any:
    """A dataclass field with its allowed range; ``help`` documents it for ``params show``."""
    meta = {"min": min, "max": max, "choices": choices, "help": help}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SynthParams:
    """The simulated bag world that writes the default recordings (``synth`` stage)."""

    catalog: str = _spec("configs/bags.yaml", help="bag catalog YAML (path relative to the repo root)")
    bags: list[str] = _spec([], help="correspondence bag ids to record; empty = every correspondence bag in the catalog")
    deformations: list[str] = _spec(list(DEFORMATION_LABELS), choices=DEFORMATION_LABELS,
                                    help="deformation states to record")
    videos_per_bag_deformation: int = _spec(1, min=1, help="videos per (bag, deformation)")
    frames_per_video: int = _spec(20, min=2, help="frames per manual-deformation video")
    fps: float = _spec(10.0, min=0.1, max=90.0, help="video frame rate (Hz)")
    width: int = _spec(640, min=64, max=4096, help="image width (px)")
    height: int = _spec(480, min=48, max=4096, help="image height (px)")
    annotation_noise_px: float = _spec(0.0, min=0.0, max=50.0,
                                       help="std of Gaussian noise on first-frame annotations (px)")
    max_handle_stretch: float = _spec(0.1, min=0.0, max=1.0,
                                      help="relative handle-length change that marks a video unstable")
    max_retries: int = _spec(3, min=0, help="regenerations with a new sub-seed before an unstable video fails")
    workers: int = _spec(0, min=0, help="parallel processes; 0 = all cores")
    out_dir: str = _spec("data/raw", help="where recordings/ and demos/ are written")
    figures_dir: str = _spec("reports/figures", help="contact sheet and preview GIF")
    metrics: str = _spec("reports/metrics/synth.json", help="DVC metrics file of the stage")


@dataclass(frozen=True)
class IngestParams:
    """Validation of raw recordings and the canonical chunked store (``ingest`` stage)."""

    recordings_dir: str = _spec("data/raw/recordings",
                                help="folder of recordings: recording folders, RealSense .bag/.db3 files")
    out_dir: str = _spec("data/ingested", help="canonical store: videos/<id>.zarr and index.json")
    on_error: str = _spec("fail", choices=("fail", "skip"),
                          help="bad recording: fail the stage, or skip it with the reason in the report")
    workers: int = _spec(0, min=0, help="parallel processes; 0 = all cores")
    frames_per_chunk: int = _spec(1, min=1, help="frames per zarr chunk (1 = random frame access)")
    compression_level: int = _spec(3, min=1, max=22, help="zstd level of the store")
    max_rotation_error: float = _spec(1e-3, min=0.0, max=0.1,
                                      help="tolerance on camera_to_base rotation orthonormality")
    report: str = _spec("reports/ingest.json", help="per-recording report (ingested, skipped with reason)")
    metrics: str = _spec("reports/metrics/ingest.json", help="DVC metrics file of the stage")


@dataclass(frozen=True)
class TrackingParams:
    """MLflow tracking (shared by every stage)."""

    experiment: str = _spec("dexknot", help="MLflow experiment name")


@dataclass(frozen=True)
class Params:
    """Root of ``params.yaml``."""

    seed: int = _spec(0, min=0, max=2**32 - 1, help="root seed; each stage derives its own from it")
    tracking: TrackingParams = field(default_factory=TrackingParams)
    synth: SynthParams = field(default_factory=SynthParams)
    ingest: IngestParams = field(default_factory=IngestParams)


def _check_value(key: str, value: Any, meta: dict) -> None:
    values = value if isinstance(value, (list, tuple)) else [value]
    for item in values:
        if meta.get("choices") is not None and item not in meta["choices"]:
            raise ParamsError(f"{key}: {item!r} is not allowed; expected one of {list(meta['choices'])}")
        if isinstance(item, (int, float)) and not isinstance(item, bool):
            if isinstance(item, float) and not math.isfinite(item):
                raise ParamsError(f"{key}: {item!r} is not a finite number")
            if meta.get("min") is not None and item < meta["min"]:
                raise ParamsError(f"{key}: {item!r} is below the minimum {meta['min']}")
            if meta.get("max") is not None and item > meta["max"]:
                raise ParamsError(f"{key}: {item!r} is above the maximum {meta['max']}")


def validate(params: Any, prefix: str = "") -> None:
    """Check every field's ``min``/``max``/``choices`` recursively; raise :class:`ParamsError`."""
    for f in dataclasses.fields(params):
        key = f"{prefix}{f.name}"
        value = getattr(params, f.name)
        if dataclasses.is_dataclass(value):
            validate(value, prefix=f"{key}.")
        else:
            _check_value(key, value, dict(f.metadata))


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
        loaded = OmegaConf.load(path)
        merged = OmegaConf.merge(schema, loaded, OmegaConf.from_dotlist(overrides or []))
        params = OmegaConf.to_object(merged)
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or "?"
        raise ParamsError(f"{path}: {key}: {exc.msg if hasattr(exc, 'msg') else exc}".splitlines()[0]) from exc
    except Exception as exc:  # YAML syntax errors come from the yaml parser
        raise ParamsError(f"{path}: cannot parse: {exc}") from exc
    try:
        validate(params)
    except ParamsError as exc:
        raise ParamsError(f"{path}: {exc}") from exc
    return params


def to_container(params: Any) -> dict:
    """The params as plain nested dicts (for logging and printing)."""
    return dataclasses.asdict(params)


def to_yaml(params: Any) -> str:
    """The resolved params as YAML text."""
    return OmegaConf.to_yaml(OmegaConf.create(to_container(params)))
