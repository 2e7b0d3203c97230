"""The benchmark scripts still run (one short repeat each; their timings are not checked here)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_the_adapter_overhead_benchmark_prints_its_ratios() -> None:
    done = subprocess.run([sys.executable, str(BENCHMARKS / "overhead.py"), "--repeats", "1", "--batches", "1"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    header, row = done.stdout.strip().splitlines()[-2:]
    columns = header.split(" | ")
    assert "motion / @10" in columns and "x backbone" in columns
    values = dict(zip(columns, row.split(" | ")))
    assert values["batch"] == "1" and float(values["x backbone"]) > 0 and float(values["motion / @10"]) > 0
