"""The package layers point one way: a module imports only its own package and those below it.

The order is the architecture (docs/architecture.md): ``core`` holds the shared vocabulary,
``config`` the params schema, ``io`` the file formats, then the robot model, the simulated
world, the correspondence encoder, perception, the policy, training, and the applications on
top. An import against the direction (module-level or inside a function) fails this test.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.import_graph import SRC, imported_modules, module_name

LAYERS: tuple[tuple[str, ...], ...] = (
    ("core",),
    ("config", "experiment_tracking"),
    ("io",),
    ("robot",),
    ("sim",),
    ("correspondence",),
    ("perception",),
    ("policy",),
    ("training",),
    ("evaluation",),
    ("deploy",),
    ("runtime",),
    ("annotate",),
    ("pipeline", "doctor", "presets"),
    ("cli",),
)
RANK = {package: rank for rank, packages in enumerate(LAYERS) for package in packages}


def _package(module: str) -> str:
    return module.split(".")[1] if "." in module else ""


def all_modules() -> list[Path]:
    return sorted((SRC / "dexknot").rglob("*.py"))


def test_every_package_has_a_layer():
    packages = {_package(module_name(path)) for path in all_modules()} - {""}
    assert packages <= set(RANK), f"packages without a layer in LAYERS: {sorted(packages - set(RANK))}"


@pytest.mark.parametrize("path", all_modules(), ids=lambda p: str(p.relative_to(SRC)))
def test_imports_point_down(path):
    own = _package(module_name(path))
    if not own:
        return
    upward = sorted(name for name in imported_modules(path)
                    if _package(name) and _package(name) != own and RANK[_package(name)] >= RANK[own])
    assert not upward, f"{path.relative_to(SRC)} (layer {own}) imports at or above its layer: {upward}"


def test_walk_sees_function_level_imports(tmp_path):
    """The walk must catch an import hidden inside a function (deploy_stage once hid its upward import so)."""
    fake = tmp_path / "probe.py"
    fake.write_text("def f():\n    from dexknot.policy.controller import x\n")
    assert "dexknot.policy.controller" in imported_modules(fake)
