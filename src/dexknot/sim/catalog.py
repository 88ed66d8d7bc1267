"""The bag catalog: a YAML file of bag instances and the sets they belong to.

Layout of the file (every field is documented in ``configs/bags.yaml``)::

    sets:
      correspondence: [bag01, ...]   # bags of the manual-deformation videos (carry keypoint markers)
      demonstration: [bag01, ...]    # bags of the scripted demonstrations (no markers)
      evaluation: [bag08, ...]       # novel bags for closed-loop evaluation
    bags:
      bag01:
        body: {shape: box, width: 0.30, height: 0.26, depth: 0.12, mass: 0.3}
        handle: {length: 0.36, rim_gap: 0.10, edge_inset: 0.03, ribbon_width: 0.03,
                 ribbon_thickness: 0.0015, rope_radius: 0.005, young: 2.0e6,
                 damping: 0.002, mass: 0.02}
        colour: {body: [r, g, b], body2: [r, g, b], handle: [r, g, b], handle2: [r, g, b],
                 marker: [r, g, b]}
        texture: {kind: checker, scale: 8, marks: 0.02}
        deformations: [VC, HC, DC, TF, IF]

Lengths are metres, mass kilograms, Young's modulus pascals, colours 0..1.
Every problem raises :class:`CatalogError` naming the file, the bag and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dexknot.core.errors import DexKnotError
from dexknot.core.labels import DEFORMATION_LABELS

BODY_SHAPES = ("box", "ellipsoid")
TEXTURE_KINDS = ("checker", "gradient", "flat")
SET_NAMES = ("correspondence", "demonstration", "evaluation")


class CatalogError(DexKnotError, ValueError):
    """A catalog file that is malformed; the message names file, bag and field."""

    def __init__(self, path: str | Path, bag: str | None, field: str, problem: str):
        where = f"bag '{bag}': " if bag is not None else ""
        super().__init__(f"{path}: {where}field '{field}': {problem}")
        self.path, self.bag, self.field, self.problem = str(path), bag, field, problem


@dataclass(frozen=True)
class BodySpec:
    """Rigid bag body, metres / kilograms. ``width`` runs left-right (bag y), ``depth`` front-back (bag x)."""

    shape: str
    width: float
    height: float
    depth: float
    mass: float


@dataclass(frozen=True)
class HandleSpec:
    """One handle (both handles of a bag are equal).

    ``length``: arc length of the handle between its two pins (m); ``rim_gap``: distance
    between the two pins on the rim (m); ``edge_inset``: distance of the outer pin from the
    body's side edge (m). Flat states use a box section ``ribbon_width`` x ``ribbon_thickness``;
    compressed states a circle of ``rope_radius``. ``young`` (Pa), ``damping`` (edge damping, N s/m),
    ``mass`` (kg per handle).
    """

    length: float
    rim_gap: float
    edge_inset: float
    ribbon_width: float
    ribbon_thickness: float
    rope_radius: float
    young: float
    damping: float
    mass: float


@dataclass(frozen=True)
class BagSpec:
    """One bag instance of the catalog. Colours are RGB triples in 0..1."""

    bag_id: str
    body: BodySpec
    handle: HandleSpec
    body_rgb: tuple[float, float, float]
    body2_rgb: tuple[float, float, float]
    handle_rgb: tuple[float, float, float]
    handle2_rgb: tuple[float, float, float]
    marker_rgb: tuple[float, float, float]
    texture_kind: str
    texture_scale: int
    texture_marks: float
    deformations: tuple[str, ...]

    def rim_height(self, y: float) -> float:
        """Height of the rim above the table at bag-frame ``y`` (m): flat for a box, the top of an ellipsoid."""
        if self.body.shape == "box":
            return self.body.height
        half_h = self.body.height / 2.0
        r = min(abs(y) / (self.body.width / 2.0), 1.0)
        return half_h + half_h * float(np.sqrt(1.0 - r * r))

    def pin_positions(self) -> dict[str, tuple[float, float]]:
        """y of each handle's (outer, inner) pin in the bag frame (m); left handle at +y."""
        half = self.body.width / 2.0
        outer = half - self.handle.edge_inset
        inner = outer - self.handle.rim_gap
        return {"left": (outer, inner), "right": (-outer, -inner)}


@dataclass(frozen=True)
class Catalog:
    """A loaded catalog: ``bags`` by id and ``sets`` (set name -> bag ids)."""

    path: str
    bags: dict[str, BagSpec]
    sets: dict[str, tuple[str, ...]]

    def bag_ids(self, set_name: str) -> tuple[str, ...]:
        if set_name not in self.sets:
            raise CatalogError(self.path, None, f"sets.{set_name}", f"no such set; have {sorted(self.sets)}")
        return self.sets[set_name]


_BAG_KEYS = ("body", "handle", "colour", "texture", "deformations")
_SECTION_KEYS = {
    "body": ("shape", "width", "height", "depth", "mass"),
    "handle": ("length", "rim_gap", "edge_inset", "ribbon_width", "ribbon_thickness", "rope_radius", "young",
               "damping", "mass"),
    "colour": ("body", "body2", "handle", "handle2", "marker"),
    "texture": ("kind", "scale", "marks"),
}


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a mapping key given twice (it keeps the last one silently)."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode) -> dict:
    seen: set = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping)


def _known(path: Path, bag: str | None, data: Any, known: tuple[str, ...], where: str) -> None:
    """Refuse a misspelt key (``deformation:`` for ``deformations:`` would silently give all five states)."""
    if isinstance(data, dict):
        unknown = sorted(str(k) for k in data if k not in known)
        if unknown:
            raise CatalogError(path, bag, where or "<bag>", f"unknown key(s) {unknown}; expected only {list(known)}")


def _get(path: Path, bag: str | None, data: Any, key: str, where: str) -> Any:
    if not isinstance(data, dict):
        raise CatalogError(path, bag, where.rstrip("."), f"expected a mapping, got {type(data).__name__}")
    if key not in data:
        raise CatalogError(path, bag, f"{where}{key}", "missing")
    return data[key]


def _number(path: Path, bag: str, data: Any, key: str, where: str, *, lo: float = 0.0,
            strict: bool = True, hi: float = math.inf) -> float:
    value = _get(path, bag, data, key, where)
    if isinstance(value, str):
        # PyYAML reads exponent literals without a sign (``2.0e6``) as strings.
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CatalogError(path, bag, f"{where}{key}", f"expected a finite number, got {value!r}")
    if (value <= lo if strict else value < lo) or value > hi:
        cmp = ">" if strict else ">="
        upper = f" and <= {hi:g}" if math.isfinite(hi) else ""
        raise CatalogError(path, bag, f"{where}{key}", f"expected a number {cmp} {lo:g}{upper}, got {value!r}")
    return float(value)


def _rgb(path: Path, bag: str, data: Any, key: str) -> tuple[float, float, float]:
    value = _get(path, bag, data, key, "colour.")
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v <= 1.0 for v in value)):
        raise CatalogError(path, bag, f"colour.{key}", f"expected [r, g, b] with values in 0..1, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _parse_bag(path: Path, bag: str, data: Any) -> BagSpec:
    _known(path, bag, data, _BAG_KEYS, "")
    for section, keys in _SECTION_KEYS.items():
        if isinstance(data, dict):
            _known(path, bag, data.get(section), keys, section)
    body_d = _get(path, bag, data, "body", "")
    shape = _get(path, bag, body_d, "shape", "body.")
    if shape not in BODY_SHAPES:
        raise CatalogError(path, bag, "body.shape", f"expected one of {list(BODY_SHAPES)}, got {shape!r}")
    body = BodySpec(shape=shape,
                    width=_number(path, bag, body_d, "width", "body."),
                    height=_number(path, bag, body_d, "height", "body."),
                    depth=_number(path, bag, body_d, "depth", "body."),
                    mass=_number(path, bag, body_d, "mass", "body."))
    h = _get(path, bag, data, "handle", "")
    handle = HandleSpec(length=_number(path, bag, h, "length", "handle."),
                        rim_gap=_number(path, bag, h, "rim_gap", "handle."),
                        edge_inset=_number(path, bag, h, "edge_inset", "handle.", strict=False),
                        ribbon_width=_number(path, bag, h, "ribbon_width", "handle."),
                        ribbon_thickness=_number(path, bag, h, "ribbon_thickness", "handle."),
                        rope_radius=_number(path, bag, h, "rope_radius", "handle."),
                        young=_number(path, bag, h, "young", "handle."),
                        damping=_number(path, bag, h, "damping", "handle.", strict=False),
                        mass=_number(path, bag, h, "mass", "handle."))
    # A handle must arch: its length must clearly exceed the straight pin-to-pin gap.
    if handle.length <= 1.2 * handle.rim_gap:
        raise CatalogError(path, bag, "handle.length",
                           f"must exceed 1.2 x handle.rim_gap ({1.2 * handle.rim_gap:.4g} m), got {handle.length!r}")
    if handle.edge_inset + handle.rim_gap >= body.width / 2.0:
        raise CatalogError(path, bag, "handle.rim_gap",
                           f"edge_inset + rim_gap must be < body.width / 2 ({body.width / 2.0:.4g} m) so the "
                           f"two handles do not overlap, got {handle.edge_inset + handle.rim_gap:.4g}")
    if handle.ribbon_thickness >= handle.ribbon_width:
        raise CatalogError(path, bag, "handle.ribbon_thickness",
                           f"must be below handle.ribbon_width ({handle.ribbon_width!r}), got {handle.ribbon_thickness!r}")
    col = _get(path, bag, data, "colour", "")
    tex = _get(path, bag, data, "texture", "")
    kind = _get(path, bag, tex, "kind", "texture.")
    if kind not in TEXTURE_KINDS:
        raise CatalogError(path, bag, "texture.kind", f"expected one of {list(TEXTURE_KINDS)}, got {kind!r}")
    scale = _get(path, bag, tex, "scale", "texture.")
    if isinstance(scale, bool) or not isinstance(scale, int) or not 1 <= scale <= 64:
        raise CatalogError(path, bag, "texture.scale", f"expected an integer in 1..64, got {scale!r}")
    marks = _number(path, bag, tex, "marks", "texture.", strict=False, hi=0.5)
    defs = data.get("deformations", list(DEFORMATION_LABELS)) if isinstance(data, dict) else None
    if not isinstance(defs, list) or not defs:
        raise CatalogError(path, bag, "deformations", f"expected a non-empty list, got {defs!r}")
    for label in defs:
        if label not in DEFORMATION_LABELS:
            raise CatalogError(path, bag, "deformations",
                               f"unknown deformation label {label!r}; expected one of {list(DEFORMATION_LABELS)}")
    return BagSpec(bag_id=bag, body=body, handle=handle,
                   body_rgb=_rgb(path, bag, col, "body"), body2_rgb=_rgb(path, bag, col, "body2"),
                   handle_rgb=_rgb(path, bag, col, "handle"), handle2_rgb=_rgb(path, bag, col, "handle2"),
                   marker_rgb=_rgb(path, bag, col, "marker"),
                   texture_kind=kind, texture_scale=scale, texture_marks=marks, deformations=tuple(defs))


def load_catalog(path: str | Path) -> Catalog:
    """Load and validate a bag catalog YAML file.

    Raises:
        CatalogError: naming the file, the bag id and the field at fault.
    """
    path = Path(path)
    if not path.is_file():
        raise CatalogError(path, None, "<file>", "catalog file not found")
    try:
        data = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        raise CatalogError(path, None, "<file>", f"not valid YAML: {exc}") from exc
    _known(path, None, data, ("sets", "bags"), "<file>")
    bags_d = _get(path, None, data, "bags", "")
    if not isinstance(bags_d, dict) or not bags_d:
        raise CatalogError(path, None, "bags", "expected a non-empty mapping of bag id -> bag")
    bags = {str(bid): _parse_bag(path, str(bid), spec) for bid, spec in bags_d.items()}
    sets_d = _get(path, None, data, "sets", "")
    if not isinstance(sets_d, dict):
        raise CatalogError(path, None, "sets", "expected a mapping of set name -> list of bag ids")
    sets: dict[str, tuple[str, ...]] = {}
    for name, ids in sets_d.items():
        if name not in SET_NAMES:
            raise CatalogError(path, None, f"sets.{name}", f"unknown set; expected one of {list(SET_NAMES)}")
        if not isinstance(ids, list) or not ids:
            raise CatalogError(path, None, f"sets.{name}", f"expected a non-empty list of bag ids, got {ids!r}")
        for bid in ids:
            if bid not in bags:
                raise CatalogError(path, str(bid), f"sets.{name}", "bag id is not defined under 'bags'")
        sets[name] = tuple(str(b) for b in ids)
    return Catalog(path=str(path), bags=bags, sets=sets)
