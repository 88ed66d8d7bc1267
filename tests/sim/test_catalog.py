from pathlib import Path

import pytest
import yaml

from dexknot.sim.catalog import CatalogError, load_catalog

from .conftest import CATALOG


def test_shipped_catalog_sets(catalog):
    corr = set(catalog.bag_ids("correspondence"))
    demo = set(catalog.bag_ids("demonstration"))
    evaluation = set(catalog.bag_ids("evaluation"))
    assert len(corr) >= 6
    assert len(demo) == 3 and len(demo & corr) == 2
    assert len(evaluation) >= 3 and not evaluation & (corr | demo)
    sizes = {(b.body.width, b.body.height, b.body.depth, b.body.shape) for b in catalog.bags.values()}
    assert len(sizes) == len(catalog.bags), "bags differ in size and shape"


def _write_bad(tmp_path: Path, bag: str, path: tuple[str, ...], value) -> Path:
    data = yaml.safe_load(CATALOG.read_text())
    node = data["bags"][bag]
    for key in path[:-1]:
        node = node[key]
    if value is None:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    out = tmp_path / "bags.yaml"
    out.write_text(yaml.safe_dump(data))
    return out


@pytest.mark.parametrize("path,value,field", [
    (("body", "width"), -0.3, "body.width"),
    (("handle", "length"), 0.05, "handle.length"),
    (("handle", "rope_radius"), None, "handle.rope_radius"),
    (("deformations",), ["VC", "XX"], "deformations"),
    (("colour", "body"), [1.0, 2.0, 0.0], "colour.body"),
])
def test_bad_entry_names_file_bag_and_field(tmp_path, path, value, field):
    bad = _write_bad(tmp_path, "bag03", path, value)
    with pytest.raises(CatalogError) as info:
        load_catalog(bad)
    message = str(info.value)
    assert str(bad) in message and "bag03" in message and field in message


def test_unknown_bag_in_set(tmp_path):
    data = yaml.safe_load(CATALOG.read_text())
    data["sets"]["evaluation"].append("bag99")
    bad = tmp_path / "bags.yaml"
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(CatalogError, match="bag99"):
        load_catalog(bad)


def test_misspelt_key_is_refused_not_defaulted(tmp_path):
    """Issue 21.6: ``deformation: [VC]`` (for ``deformations``) silently gave the bag all five states."""
    data = yaml.safe_load(CATALOG.read_text())
    data["bags"]["bag03"].pop("deformations", None)
    data["bags"]["bag03"]["deformation"] = ["VC"]
    data["bags"]["bag04"]["handle"]["youngs"] = 1.0
    bad = tmp_path / "bags.yaml"
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(CatalogError, match=r"bag 'bag03'.*unknown key\(s\) \['deformation'\]"):
        load_catalog(bad)
    data["bags"]["bag03"]["deformations"] = data["bags"]["bag03"].pop("deformation")
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(CatalogError, match=r"bag 'bag04': field 'handle': unknown key\(s\) \['youngs'\]"):
        load_catalog(bad)


def test_duplicate_key_is_refused(tmp_path):
    """Issue 21.6: a key given twice took the last value."""
    text = CATALOG.read_text()
    bad = tmp_path / "bags.yaml"
    bad.write_text(text.replace("bags:\n", "bags:\n  bag03: {}\n", 1))
    with pytest.raises(CatalogError, match="duplicate key 'bag03'"):
        load_catalog(bad)


def test_range_message_prints_plain_numbers(tmp_path):
    """Issue 21.7: ranges printed ``<= inf``."""
    bad = _write_bad(tmp_path, "bag03", ("body", "mass"), -1.0)
    with pytest.raises(CatalogError) as info:
        load_catalog(bad)
    assert "expected a number > 0, got -1.0" in str(info.value)
