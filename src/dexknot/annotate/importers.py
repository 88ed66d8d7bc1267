"""Import first-frame keypoints from common annotation tools' exports.

- COCO keypoints JSON: ``categories[].keypoints`` names the points, each
  ``annotations[].keypoints`` is ``[x, y, v] * K`` for ``images[]`` entry ``image_id``;
  ``v = 0`` means not labelled.
- LabelMe: one JSON per image, ``shapes[]`` of ``shape_type`` ``"point"`` with a ``label``
  and ``points: [[x, y]]``; ``imagePath`` names the image.

Names map to our order (:data:`dexknot.sim.keypoints.KEYPOINT_NAMES`) either directly
(the export uses our names) or through ``names``: the export's 10 names listed in our
order. An image belongs to the recording whose video id is one of its path's parts or its
file stem (``bag01_VC_001/rgb/000000.png``, ``bag01_VC_001.png``). Every problem raises
:class:`AnnotationImportError` naming the file, the field and what was expected.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np

from dexknot.core.errors import DexKnotError
from dexknot.core.keypoints import KEYPOINT_NAMES
from dexknot.core.keypoints import N_KEYPOINTS


class AnnotationImportError(DexKnotError, ValueError):
    """An export that cannot be mapped to the 10 keypoints of a recording."""

    def __init__(self, path: str | Path, field: str, problem: str):
        super().__init__(f"{path}: {field}: {problem}")


def _load(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise AnnotationImportError(path, "(file)", "not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AnnotationImportError(path, "(file)", f"not valid JSON ({exc})") from None


def name_order(export_names: Sequence[str], names: Sequence[str] | None, path: Path, field: str) -> list[int]:
    """For each of our 10 keypoints, its position in ``export_names``.

    ``names``: the export's names in our order (None = the export uses ours, any case).
    """
    wanted = [n.lower() for n in (names if names is not None else KEYPOINT_NAMES)]
    if len(wanted) != N_KEYPOINTS:
        raise AnnotationImportError(path, "names", f"expected {N_KEYPOINTS} names in our keypoint order, "
                                                   f"got {len(wanted)}")
    have = [str(n).lower() for n in export_names]
    missing = [n for n in wanted if n not in have]
    if missing:
        raise AnnotationImportError(path, field, f"names {missing} not found among {list(export_names)}; expected "
                                                 f"the {N_KEYPOINTS} names {list(KEYPOINT_NAMES)} or a mapping "
                                                 "given with --names")
    duplicated = sorted({n for n in wanted if have.count(n) > 1})
    if duplicated:
        raise AnnotationImportError(path, field, f"names {duplicated} appear more than once")
    return [have.index(n) for n in wanted]


def match_recording(image_path: str, video_ids: Sequence[str], path: Path, field: str) -> str:
    """The video id an image path belongs to (a path part or the file stem)."""
    pure = PureWindowsPath(image_path) if "\\" in image_path else PurePosixPath(image_path)
    parts = {*pure.parts, pure.stem}
    found = [vid for vid in video_ids if vid in parts]
    if len(found) != 1:
        raise AnnotationImportError(path, field, f"image {image_path!r} matches {len(found)} recordings "
                                                 f"({found}); expected exactly one of {list(video_ids)}")
    return found[0]


def import_coco(path: str | Path, video_ids: Sequence[str], names: Sequence[str] | None = None
                ) -> dict[str, np.ndarray]:
    """Keypoints (10, 2) float64 pixels per video id from a COCO keypoints file."""
    path = Path(path)
    data = _load(path)
    if not isinstance(data, Mapping) or not all(isinstance(data.get(k), list)
                                                for k in ("images", "annotations", "categories")):
        raise AnnotationImportError(path, "(top level)", "expected an object with lists 'images', "
                                                         "'annotations' and 'categories'")
    orders = {}
    for i, category in enumerate(data["categories"]):
        if not isinstance(category, Mapping) or not isinstance(category.get("keypoints"), list):
            raise AnnotationImportError(path, f"categories[{i}].keypoints", "expected a list of keypoint names")
        orders[category.get("id")] = (name_order(category["keypoints"], names, path, f"categories[{i}].keypoints"),
                                      len(category["keypoints"]))
    images = {}
    for i, image in enumerate(data["images"]):
        if not isinstance(image, Mapping) or not isinstance(image.get("file_name"), str):
            raise AnnotationImportError(path, f"images[{i}].file_name", "expected a string")
        images[image.get("id")] = match_recording(image["file_name"], video_ids, path, f"images[{i}].file_name")
    out: dict[str, np.ndarray] = {}
    for i, ann in enumerate(data["annotations"]):
        field = f"annotations[{i}]"
        if not isinstance(ann, Mapping) or ann.get("image_id") not in images:
            raise AnnotationImportError(path, f"{field}.image_id", "expected the id of an entry of 'images'")
        if ann.get("category_id") not in orders:
            raise AnnotationImportError(path, f"{field}.category_id", "expected the id of an entry of 'categories'")
        order, count = orders[ann["category_id"]]
        try:
            triples = np.asarray(ann.get("keypoints"), dtype=np.float64).reshape(-1, 3)
        except (TypeError, ValueError):
            raise AnnotationImportError(path, f"{field}.keypoints", "expected a flat list [x, y, v, ...]") from None
        if len(triples) != count or triples.size != 3 * count:
            raise AnnotationImportError(path, f"{field}.keypoints", f"expected {count} [x, y, v] triples (the "
                                                                    f"category's names), got {triples.size} numbers")
        chosen = triples[order]
        unlabelled = [KEYPOINT_NAMES[k] for k in np.flatnonzero(chosen[:, 2] <= 0)]
        if unlabelled:
            raise AnnotationImportError(path, f"{field}.keypoints", f"keypoints {unlabelled} are not labelled "
                                                                    "(v = 0); all 10 are needed")
        video_id = images[ann["image_id"]]
        if video_id in out:
            raise AnnotationImportError(path, field, f"a second annotation for recording {video_id!r}")
        out[video_id] = chosen[:, :2].copy()
    return out


def import_labelme(paths: Sequence[str | Path], video_ids: Sequence[str], names: Sequence[str] | None = None
                   ) -> dict[str, np.ndarray]:
    """Keypoints (10, 2) float64 pixels per video id from LabelMe JSON files (one per image)."""
    out: dict[str, np.ndarray] = {}
    for file in (Path(p) for p in paths):
        data = _load(file)
        if not isinstance(data, Mapping) or not isinstance(data.get("shapes"), list):
            raise AnnotationImportError(file, "shapes", "expected a LabelMe file with a list 'shapes'")
        image_path = data.get("imagePath")
        video_id = match_recording(image_path if isinstance(image_path, str) else file.stem, video_ids, file,
                                   "imagePath")
        labels, points = [], []
        for i, shape in enumerate(data["shapes"]):
            if not isinstance(shape, Mapping) or shape.get("shape_type", "point") != "point":
                continue  # polygons and boxes of other labelling work are not keypoints
            pts = np.asarray(shape.get("points"), dtype=np.float64) if shape.get("points") is not None else None
            if pts is None or pts.shape != (1, 2):
                raise AnnotationImportError(file, f"shapes[{i}].points", "expected one [x, y] point")
            labels.append(str(shape.get("label")))
            points.append(pts[0])
        order = name_order(labels, names, file, "shapes[].label")
        if video_id in out:
            raise AnnotationImportError(file, "imagePath", f"a second file for recording {video_id!r}")
        out[video_id] = np.asarray(points)[order]
    return out
