"""Building blocks of the params schema, shared by :mod:`dexknot.config` and the
modules that own a group of knobs (their frozen dataclasses are composed into
the params.yaml schema).

A knob is declared with :func:`param`, which records its default, its allowed
range or choices and a help text in the dataclass field's metadata;
:func:`validate` checks them recursively.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from dexknot.core.errors import DexKnotError


class ParamsError(DexKnotError, ValueError):
    """A params file (or override) that does not match the schema."""


def param(default: Any, *, min: float | None = None, max: float | None = None,
          choices: tuple | None = None, help: str = "") -> Any:
    """A dataclass field with its allowed range; ``help`` documents it for ``params show``."""
    meta = {"min": min, "max": max, "choices": choices, "help": help}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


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


@dataclass(frozen=True)
class DataParallelParams:
    """Lightning's data-parallel knobs, shared by the training sections (``policy.train``, ``encoder``)."""

    devices: int = param(1, min=1, max=1024, help="devices per node; > 1 with strategy ddp trains data-parallel "
                                                  "(global batch = batch_size x devices x num_nodes)")
    num_nodes: int = param(1, min=1, max=1024, help="nodes of a multi-node run (Lightning num_nodes; set NODE_RANK, "
                                                    "MASTER_ADDR, MASTER_PORT on each node)")
    strategy: str = param("auto", choices=("auto", "ddp"),
                          help="Lightning strategy: ddp re-runs the stage script per extra device; rank 0 alone "
                               "logs to MLflow and writes the outputs (docs/scaling.md)")
