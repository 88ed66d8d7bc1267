"""The package layers point one way: a module imports only its own package and those below it.

The order is the architecture (docs/architecture.md): ``core`` holds the shared vocabulary,
``config`` the params schema, ``io`` the file formats, then the robot model, the simulated
world, the correspondence encoder, perception, the policy, training, and the applications on
top. An import against the direction (module-level or inside a function) fails this test.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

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
    ("pipeline", "doctor"),
    ("cli",),
)
RANK = {package: rank for rank, packages in enumerate(LAYERS) for package in packages}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imported_modules(path: Path) -> set[str]:
    """Every ``dexknot.*`` module a file imports, at any depth (functions included)."""
    module = _module_name(path)
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            found.add(base)
    return {name for name in found if name == "dexknot" or name.startswith("dexknot.")}


def _package(module: str) -> str:
    return module.split(".")[1] if "." in module else ""


def all_modules() -> list[Path]:
    return sorted((SRC / "dexknot").rglob("*.py"))


def test_every_package_has_a_layer():
    packages = {_package(_module_name(path)) for path in all_modules()} - {""}
    assert packages <= set(RANK), f"packages without a layer in LAYERS: {sorted(packages - set(RANK))}"


@pytest.mark.parametrize("path", all_modules(), ids=lambda p: str(p.relative_to(SRC)))
def test_imports_point_down(path):
    own = _package(_module_name(path))
    if not own:
        return
    upward = sorted(name for name in _imported_modules(path)
                    if _package(name) and _package(name) != own and RANK[_package(name)] >= RANK[own])
    assert not upward, f"{path.relative_to(SRC)} (layer {own}) imports at or above its layer: {upward}"


def test_walk_sees_function_level_imports(tmp_path):
    """The walk must catch an import hidden inside a function (a real regression once)."""
    fake = SRC / "dexknot" / "io" / "_layer_probe.py"
    try:
        fake.write_text("def f():\n    from dexknot.policy.controller import x\n")
        assert "dexknot.policy.controller" in _imported_modules(fake)
    finally:
        fake.unlink()
