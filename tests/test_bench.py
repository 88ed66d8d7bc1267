"""Every benchmark in bench/ runs at a tiny size, so a change that breaks one fails CI.

A smoke run: it fails on an exception or a missing result, never on a time (speed is what
``make bench`` measures into ``reports/bench/``; this run writes to a temporary folder).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
# The smallest arguments each benchmark takes; the others have fixed small sizes.
TINY_ARGS = {
    "bench_demos": ["--episodes", "1"],
    "bench_encoder": ["--repeats", "2", "--steps", "1"],
    "bench_perception": ["--robot-frames", "3"],
    "bench_eval": ["--steps", "5", "--trial-steps", "5", "--throughput-trials", "2", "--frame-repeats", "2"],
    "bench_runtime": ["--episodes", "1", "--steps", "12", "--robots", "2", "--plan-ahead", "1"],
    "bench_policy": ["--train-batch", "2", "--train-steps", "1"],
    "bench_synth": ["--videos", "1"],
}
SCRIPTS = sorted(p.stem for p in BENCH.glob("bench_*.py"))

pytestmark = pytest.mark.slow


def test_every_benchmark_is_listed() -> None:
    assert set(TINY_ARGS) <= set(SCRIPTS), f"TINY_ARGS names benchmarks that do not exist: {set(TINY_ARGS) - set(SCRIPTS)}"


@pytest.mark.parametrize("script", SCRIPTS)
def test_benchmark_runs_and_writes_its_result(script: str, tmp_path: Path) -> None:
    env = {**os.environ, "DEXKNOT_BENCH_DIR": str(tmp_path), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run([sys.executable, str(BENCH / f"{script}.py"), *TINY_ARGS.get(script, [])], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"{script} failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    name = script.removeprefix("bench_")
    result = json.loads((tmp_path / f"{name}.json").read_text())
    assert result["benchmark"] == name and result["machine"]
