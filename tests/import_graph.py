"""The import graph of ``src/dexknot`` and of the stage scripts, read from the source (no imports run).

Used by ``test_layers.py`` (imports point down the layers) and ``test_dvc_deps.py`` (every
stage depends on the code it runs). ``python -m tests.import_graph --write`` rewrites
the code deps of every stage in ``dvc.yaml`` from the graph (a package folder when every
module of it is reached); without ``--write`` it prints the result.
"""

from __future__ import annotations

import ast
import sys
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"


def module_name(path: Path) -> str:
    """``src/dexknot/sim/episode.py`` -> ``dexknot.sim.episode`` (a package's ``__init__`` -> the package)."""
    parts = list(path.resolve().relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def module_file(module: str) -> Path | None:
    """The source file of a ``dexknot`` module or package, or None if there is none."""
    base = SRC.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


@cache
def imported_modules(path: Path) -> frozenset[str]:
    """Every ``dexknot`` module a file imports, at any depth (imports inside functions included).

    ``from dexknot.pkg import name`` counts ``dexknot.pkg.name`` too when that is a module.
    """
    inside_src = SRC in path.resolve().parents
    package = []
    if inside_src:
        module = module_name(path)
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
            found.update(f"{base}.{alias.name}" for alias in node.names if module_file(f"{base}.{alias.name}"))
    return frozenset(name for name in found if name == "dexknot" or name.startswith("dexknot."))


def reached_files(script: Path) -> set[Path]:
    """Every source file under ``src/`` that running ``script`` can import (parent packages included)."""
    seen: set[Path] = set()
    todo = [script]
    while todo:
        path = todo.pop()
        for module in imported_modules(path):
            parts = module.split(".")
            for depth in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__ and a/b/__init__
                file = module_file(".".join(parts[:depth]))
                if file is not None and file not in seen:
                    seen.add(file)
                    todo.append(file)
    return seen


def compact(files: set[Path]) -> list[str]:
    """Repo-relative deps: a package folder when all of its modules are reached, else the files."""
    out: list[str] = []
    remaining = set(files)
    for package in sorted({f.parent for f in files}, key=lambda p: len(p.parts)):
        modules = set(package.rglob("*.py"))
        if package != SRC / "dexknot" and modules <= files:
            out.append(str(package.relative_to(REPO)))
            remaining -= modules
    covered = [REPO / entry for entry in out]
    out += [str(f.relative_to(REPO)) for f in remaining if not any(c in f.parents for c in covered)]
    return sorted(out)


def stage_code_deps(cmd: str) -> list[str]:
    """The code deps of a stage whose command is ``python stages/<name>.py ...``: its script first."""
    script = REPO / cmd.split()[1]
    return [str(script.relative_to(REPO)), *compact(reached_files(script))]


def is_code_dep(dep: str) -> bool:
    return dep.startswith(("stages/", "src/"))


def rewrite_dvc_yaml(text: str) -> str:
    """``dvc.yaml`` with each stage's code deps replaced by the derived ones (data deps, order and comments kept)."""
    import yaml

    stages = yaml.safe_load(text)["stages"]
    lines, out = text.split("\n"), []
    stage, in_deps, written = None, False, False
    for line in lines:
        stripped = line.strip()
        indent = len(line) - len(line.lstrip())
        if indent == 2 and stripped.endswith(":") and stripped[:-1] in stages:
            stage, in_deps = stripped[:-1], False
        if stripped == "deps:":
            in_deps, written, deps_indent = True, False, indent
            out.append(line)
            continue
        if in_deps and (not stripped.startswith("- ") or indent <= deps_indent):
            in_deps = False
        if in_deps and is_code_dep(stripped[2:]):
            if not written:
                body = stages[stage].get("do", stages[stage])
                out += [" " * indent + "- " + dep for dep in stage_code_deps(body["cmd"])]
                written = True
            continue
        out.append(line)
    return "\n".join(out)


def main(argv: list[str]) -> int:
    path = REPO / "dvc.yaml"
    new = rewrite_dvc_yaml(path.read_text())
    if "--write" in argv:
        path.write_text(new)
    else:
        sys.stdout.write(new)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
