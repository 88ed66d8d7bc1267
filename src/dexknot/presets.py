"""Named presets: sets of params.yaml overrides applied in one command (``dexknot preset NAME``).

A preset is ``configs/presets/<name>.yaml`` (next to params.yaml): a nested mapping that
mirrors params.yaml and holds only the keys it changes. :func:`apply_presets` merges
presets in the order given onto params.yaml, validates the result with
:func:`dexknot.config.load_params` and replaces the file atomically, keeping its comments
and layout (ruamel.yaml round trip, as ``dvc exp run -S`` does).
"""

from __future__ import annotations

import dataclasses
import io
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from dexknot.config import ParamsError, leaves, load_params
from dexknot.io.atomic import atomic_write_bytes

PRESETS_DIR = Path("configs") / "presets"  # relative to the folder of the params file


@dataclasses.dataclass(frozen=True)
class Change:
    """One resolved value a preset changes: dotted key, value before and after."""

    key: str
    old: Any
    new: Any


def presets_dir(params_file: str | Path) -> Path:
    """The preset folder of a params file."""
    return Path(params_file).resolve().parent / PRESETS_DIR


def preset_names(folder: Path) -> list[str]:
    """The presets in ``folder`` (file stems), sorted."""
    return sorted(p.stem for p in folder.glob("*.yaml"))


def preset_summary(folder: Path, name: str) -> str:
    """The first comment line of a preset (what it is for)."""
    for line in (folder / f"{name}.yaml").read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def load_preset(folder: Path, name: str) -> dict[str, Any]:
    """The overrides of preset ``name`` as ``{dotted key: value}`` (lists are values)."""
    path = folder / f"{name}.yaml"
    if not path.is_file():
        raise ParamsError(f"unknown preset {name!r}; expected one of {preset_names(folder)} ({folder})")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ParamsError(f"{path}: expected a mapping of params sections")
    return dict(_flatten(data))


def _flatten(node: dict, prefix: str = "") -> Iterator[tuple[str, Any]]:
    for key, value in node.items():
        if isinstance(value, dict) and value:
            yield from _flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _round_trip_yaml() -> Any:
    from ruamel.yaml import YAML

    rt = YAML()  # round trip: comments, key order and flow-style lists are kept
    rt.width = 4096
    rt.preserve_quotes = True
    rt.indent(mapping=2, sequence=4, offset=2)
    return rt


def _yaml_value(value: Any, existing: Any) -> Any:
    from ruamel.yaml.comments import CommentedSeq

    if not isinstance(value, list):
        return value
    items = [_yaml_value(v, None) for v in value]
    if isinstance(existing, CommentedSeq):  # keep its style and comments
        existing.clear()
        existing.extend(items)
        return existing
    seq = CommentedSeq(items)
    seq.fa.set_flow_style()
    return seq


def _set(tree: Any, key: str, value: Any) -> None:
    from ruamel.yaml.comments import CommentedMap

    *sections, leaf = key.split(".")
    node = tree
    for section in sections:
        if not isinstance(node.get(section), dict):
            node[section] = CommentedMap()
        node = node[section]
    node[leaf] = _yaml_value(value, node.get(leaf))


def apply_presets(params_file: str | Path, names: list[str], dry_run: bool = False,
                  folder: Path | None = None) -> list[Change]:
    """Merge the presets ``names`` (in order) onto ``params_file``; return the resolved values that change.

    The result is validated by :func:`load_params` before anything is written; with ``dry_run``
    nothing is. Raises :class:`ParamsError` naming the presets, the key and what is allowed.
    """
    params_file = Path(params_file)
    folder = folder or presets_dir(params_file)
    overrides: dict[str, Any] = {}
    for name in names:
        overrides.update(load_preset(folder, name))
    before = dict(leaves(load_params(params_file)))
    rt = _round_trip_yaml()
    tree = rt.load(params_file.read_text())
    for key, value in overrides.items():
        _set(tree, key, value)
    text = io.StringIO()
    rt.dump(tree, text)
    with tempfile.TemporaryDirectory() as folder_tmp:  # validated before params_file is touched
        candidate = Path(folder_tmp) / params_file.name
        candidate.write_text(text.getvalue())
        try:
            after = dict(leaves(load_params(candidate)))
        except ParamsError as exc:
            raise ParamsError(str(exc).replace(str(candidate), f"{params_file} with presets {names}")) from None
    if not dry_run:
        atomic_write_bytes(params_file, text.getvalue().encode())
    return [Change(key, before.get(key), value) for key, value in after.items() if before.get(key) != value]
