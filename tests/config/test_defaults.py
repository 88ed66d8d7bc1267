"""One place per knob: every code default of the params schema is the value params.yaml ships.

params.yaml lists every knob (it is what users read and edit); the dataclass defaults are what a
library caller gets without a params file. The two must agree, so that a unit test or a script
building ``Params()`` runs what ``dvc repro`` runs.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterator

import yaml

from dexknot.config import Params, load_params
from tests.conftest import REPO_ROOT

PARAMS_FILE = REPO_ROOT / "params.yaml"


def _leaves(obj: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every leaf of a params dataclass tree."""
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            yield from _leaves(getattr(obj, f.name), f"{prefix}{f.name}.")
    else:
        yield prefix[:-1], obj


def _yaml_keys(node: Any, prefix: str = "") -> Iterator[str]:
    for key, value in node.items():
        if isinstance(value, dict) and value:
            yield from _yaml_keys(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}"


def test_code_defaults_equal_params_yaml() -> None:
    shipped, defaults = dict(_leaves(load_params(PARAMS_FILE))), dict(_leaves(Params()))
    differing = [f"{key}: params.yaml={shipped[key]!r} code={defaults[key]!r}"
                 for key in shipped if shipped[key] != defaults[key]]
    assert not differing, "code defaults differ from params.yaml (set the code default to the file's value):\n" \
                          + "\n".join(differing)


def test_params_yaml_lists_every_knob() -> None:
    written = set(_yaml_keys(yaml.safe_load(PARAMS_FILE.read_text())))
    missing = sorted(key for key, _ in _leaves(Params()) if key not in written)
    assert not missing, f"knobs missing from params.yaml (add them with their default): {missing}"
