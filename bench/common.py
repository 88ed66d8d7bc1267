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


# Vector extensions that change CPU timings by integer factors (fp32 GEMM width, bf16 support).
VECTOR_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_model() -> dict[str, Any]:
    """The CPU's model name and vector extensions from ``/proc/cpuinfo`` (empty where there is none).

    Machines of one kind (2 cores) have come with CPUs 2.5x apart in the same benchmark, so
    every result names the CPU it was measured on.
    """
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    fields = {key.strip(): value.strip() for key, value in fields.items()}
    flags = set(fields.get("flags", "").split())
    return {"model_name": fields.get("model name", ""), "vector_flags": [f for f in VECTOR_FLAGS if f in flags]}


def machine() -> dict[str, Any]:
    return {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
            **cpu_model(), "python": platform.python_version()}


def write_result(name: str, result: dict[str, Any]) -> Path:
    """Write ``reports/bench/<name>.json`` with the machine description added."""
    path = RESULTS_DIR / f"{name}.json"
    atomic_write_json(path, {"benchmark": name, "machine": machine(), **result})
    return path
