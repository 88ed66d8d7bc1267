"""DVC reruns exactly what a change affects: every stage depends on the code its script imports.

The code deps of each stage in ``dvc.yaml`` must equal the files its ``stages/`` script
reaches through imports (:mod:`tests.import_graph`; imports inside functions count). After
moving or adding an import, regenerate them with ``python -m tests.import_graph --write``.
"""

from __future__ import annotations

import pytest
import yaml

from tests.import_graph import REPO, is_code_dep, reached_files, rewrite_dvc_yaml, stage_code_deps

DVC_YAML = REPO / "dvc.yaml"
STAGES = yaml.safe_load(DVC_YAML.read_text())["stages"]


def _body(name: str) -> dict:
    return STAGES[name].get("do", STAGES[name])


@pytest.mark.parametrize("name", sorted(STAGES))
def test_stage_depends_on_exactly_the_code_it_imports(name):
    listed = [dep for dep in _body(name)["deps"] if is_code_dep(str(dep))]
    derived = stage_code_deps(_body(name)["cmd"])
    missing, extra = sorted(set(derived) - set(listed)), sorted(set(listed) - set(derived))
    assert not missing and not extra, (
        f"dvc.yaml stage {name}: code deps missing {missing}, not imported {extra}; "
        "run `python -m tests.import_graph --write`")


def test_every_listed_dep_exists():
    for name in STAGES:
        for dep in _body(name)["deps"]:
            if is_code_dep(str(dep)):
                assert (REPO / dep).exists(), f"dvc.yaml stage {name}: dep {dep} does not exist"


def test_rewrite_is_stable():
    assert rewrite_dvc_yaml(DVC_YAML.read_text()) == DVC_YAML.read_text()


def test_editing_the_normalizer_reruns_the_policies():
    normalizer = REPO / "src/dexknot/policy/normalizer.py"
    assert normalizer in reached_files(REPO / "stages/train_policy.py")
    assert "src/dexknot/policy/normalizer.py" in stage_code_deps(_body("train_policy")["cmd"])


def test_walk_follows_imports_inside_functions():
    """``deploy`` reaches the runtime's warm-up code only through a function-level import."""
    files = {str(f.relative_to(REPO)) for f in reached_files(REPO / "stages/deploy.py")}
    assert "src/dexknot/correspondence/identification.py" in files
