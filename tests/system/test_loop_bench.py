"""Smoke test of benchmarks/loop_bench.py --quick.

The closed loop runs in separate processes and in one, commands flow, and the table has a row per
configuration with its measured numbers.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from graph_harness import next_domain_id

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "loop_bench.py"


def test_quick_loop_benchmark_prints_its_table():
    env = dict(os.environ, ROS_DOMAIN_ID=str(next_domain_id()))  # its own graph
    result = subprocess.run(
        [sys.executable, str(BENCH), "--quick", "--one-process"],
        capture_output=True,
        text=True,
        timeout=180,
        env=env,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    # rate, trigger, processes, commands, late %, held %, unanswered %, median, p99
    row = r"^ +500 +joint_state +(separate|one) +(\d+)" + r" +([0-9.]+)" * 3 + r" +(-?\d+)" * 2
    rows = re.findall(row, result.stdout, re.M)
    assert {row[0] for row in rows} == {"separate", "one"}, result.stdout
    assert re.search(
        r"500 Hz separate: [0-9.]+ % of its wake-ups more than one period late", result.stdout
    )
    for _processes, commands, late, held, unanswered, median, p99 in rows:
        # 3 s at 500 Hz: the loop kept running (how many periods it answered is the benchmark's
        # measurement, which a loaded machine lowers)
        assert int(commands) > 0.25 * 3 * 500
        assert 0 <= float(held) <= 100 and 0 <= float(late) <= 100
        assert 0 <= float(unanswered) < 100
        assert 0 < float(median) <= float(p99)  # latencies were measured
