"""Smoke test of benchmarks/stiffness_accuracy.py --quick.

The tables are printed and the noise-free limb is recovered. No timing assertions: the machine is
shared.
"""

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "stiffness_accuracy.py"


@pytest.mark.timeout(60)
def test_quick_run_prints_the_tables():
    run = subprocess.run(
        [sys.executable, str(BENCH), "--quick"], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0, run.stderr
    out = run.stdout
    assert "## Recovery error over seeds" in out and "## End-to-end speed" in out
    assert "| noise-free | 1 | 0.00 % / 0.00 % | 0.00 % / 0.00 % | 0.00 % / 0.00 % | yes |" in out
    assert "| compliant robot + x noise, reference |" in out
