"""COCO and LabelMe imports: mapping to our keypoint order, and clear errors on bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dexknot.annotate.importers import AnnotationImportError, import_coco, import_labelme
from dexknot.core.keypoints import KEYPOINT_NAMES

IDS = ["bag01_VC_000", "bag01_HC_000"]
TRUE = np.stack([np.arange(10) * 10.0 + 5.0, np.arange(10) * 3.0 + 7.0], axis=1)


def coco(path: Path, names: list[str], order: list[int], visibility: int = 2, **changes) -> Path:
    """A COCO keypoints file for bag01_VC_000 whose category lists ``names`` (keypoint k of
    the category is our keypoint ``order[k]``)."""
    flat = []
    for k in order:
        flat += [float(TRUE[k, 0]), float(TRUE[k, 1]), visibility]
    data = {"images": [{"id": 7, "file_name": "bag01_VC_000/rgb/000000.png", "width": 640, "height": 480}],
            "annotations": [{"id": 1, "image_id": 7, "category_id": 1, "keypoints": flat, "num_keypoints": 10}],
            "categories": [{"id": 1, "name": "bag", "keypoints": names}]}
    data.update(changes)
    path.write_text(json.dumps(data))
    return path


def test_coco_with_our_names_in_any_order_maps_to_our_order(tmp_path):
    order = [3, 1, 4, 0, 9, 2, 6, 5, 8, 7]
    result = import_coco(coco(tmp_path / "c.json", [KEYPOINT_NAMES[k].upper() for k in order], order), IDS)
    assert list(result) == ["bag01_VC_000"]
    np.testing.assert_allclose(result["bag01_VC_000"], TRUE)


def test_coco_with_a_name_mapping(tmp_path):
    theirs = [f"kp{k}" for k in range(10)]
    order = list(range(10))[::-1]  # their kp0 is our keypoint 9
    file = coco(tmp_path / "c.json", [theirs[k] for k in range(10)], order)
    result = import_coco(file, IDS, names=[f"kp{9 - k}" for k in range(10)])
    np.testing.assert_allclose(result["bag01_VC_000"], TRUE)


@pytest.mark.parametrize("case, message", [
    ("nine_names", "not found"),
    ("unlabelled", "not labelled"),
    ("unknown_image", "matches 0 recordings"),
    ("short_keypoints", "triples"),
    ("not_coco", "expected an object with lists"),
])
def test_coco_bad_files_name_the_field(tmp_path, case, message):
    names = list(KEYPOINT_NAMES)
    order = list(range(10))
    file = tmp_path / "c.json"
    if case == "nine_names":
        coco(file, names[:9], order[:9])
    elif case == "unlabelled":
        coco(file, names, order, visibility=0)
    elif case == "unknown_image":
        coco(file, names, order, images=[{"id": 7, "file_name": "other_bag/rgb/000000.png"}])
    elif case == "short_keypoints":
        coco(file, names, order)
        data = json.loads(file.read_text())
        data["annotations"][0]["keypoints"] = data["annotations"][0]["keypoints"][:-3]
        file.write_text(json.dumps(data))
    else:
        file.write_text(json.dumps({"shapes": []}))
    with pytest.raises(AnnotationImportError, match=message) as error:
        import_coco(file, IDS)
    assert str(file) in str(error.value)


def labelme(path: Path, labels: list[str], image: str = "bag01_HC_000.png") -> Path:
    shapes = [{"label": label, "points": [[float(TRUE[k % 10, 0]), float(TRUE[k % 10, 1])]], "shape_type": "point"}
              for k, label in enumerate(labels)]
    shapes.append({"label": "bag", "points": [[0, 0], [5, 5]], "shape_type": "rectangle"})
    path.write_text(json.dumps({"shapes": shapes[::-1], "imagePath": image, "imageWidth": 640,
                                "imageHeight": 480}))
    return path


def test_labelme_points_map_to_our_order(tmp_path):
    result = import_labelme([labelme(tmp_path / "a.json", list(KEYPOINT_NAMES))], IDS)
    np.testing.assert_allclose(result["bag01_HC_000"], TRUE)


@pytest.mark.parametrize("labels, message", [
    (list(KEYPOINT_NAMES) + ["left_apex"], "appear more than once"),
    (list(KEYPOINT_NAMES[:8]), "not found"),
])
def test_labelme_bad_labels_are_refused(tmp_path, labels, message):
    file = labelme(tmp_path / "a.json", labels)
    with pytest.raises(AnnotationImportError, match=message) as error:
        import_labelme([file], IDS)
    assert str(file) in str(error.value)


def test_labelme_point_with_two_coordinates_pairs_is_refused(tmp_path):
    file = labelme(tmp_path / "a.json", list(KEYPOINT_NAMES))
    data = json.loads(file.read_text())
    data["shapes"][1]["points"] = [[1, 2], [3, 4]]
    file.write_text(json.dumps(data))
    with pytest.raises(AnnotationImportError, match=r"shapes\[1\].points"):
        import_labelme([file], IDS)
