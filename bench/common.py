"""Shared by the benchmarks: machine description and result writing."""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dexknot.io.atomic import atomic_write_json  # noqa: E402

# The smoke run in CI (tests/test_bench.py) sends its results elsewhere, so reports/bench keeps the measured ones.
RESULTS_DIR = Path(os.environ.get("DEXKNOT_BENCH_DIR", Path(__file__).resolve().parents[1] / "reports" / "bench"))


def machine() -> dict[str, Any]:
    return {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
            "python": platform.python_version()}


def write_result(name: str, result: dict[str, Any]) -> Path:
    """Write ``reports/bench/<name>.json`` with the machine description added."""
    path = RESULTS_DIR / f"{name}.json"
    atomic_write_json(path, {"benchmark": name, "machine": machine(), **result})
    return path
