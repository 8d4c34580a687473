"""Smoke test of benchmarks/sim_bench.py --quick: it runs, and the node commanded at both rates."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "sim_bench.py"


def test_quick_benchmark_prints_both_tables():
    result = subprocess.run(
        [sys.executable, str(BENCH), "--quick"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout
    core_rows = re.findall(
        r"^\| (stiff|compliant) servo.*\| ([0-9.]+) \| ([0-9.]+) \|$", out, re.M
    )
    assert len(core_rows) == 4 and all(
        float(speed) > 1.0 for *_, speed in core_rows
    )  # faster than real time
    for rate in ("500 Hz", "1000 Hz"):
        row = next(line for line in out.splitlines() if line.startswith(f"| {rate} |"))
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        received, expected = (int(v) for v in cells[1].split(" / "))
        assert received >= 0.8 * expected, row
        assert cells[-1] == "COMMANDING_ACTIVE, stops 0", row
        assert 0.0 <= float(cells[5].rstrip(" %")) <= 100.0, row  # share of periods over 0.2 ms
        assert float(cells[-2].rstrip(" %")) > 0.0, row  # CPU was measured
        assert float(cells[-3].rstrip(" %")) > 0.0, row  # the loop thread's CPU was reported
    assert "Targets at 1 kHz: p99 loop period error < 0.2 ms" in out
