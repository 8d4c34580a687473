"""Smoke test of benchmarks/ik_bench.py.

A --quick run (scipy peer only) makes every table and our LM solves the quick cases. No timing
assertions: the machine is shared.
"""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "ik_bench.py"


@pytest.fixture(scope="module")
def ik_bench():
    spec = importlib.util.spec_from_file_location("ik_bench", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["ik_bench"] = module  # dataclasses look their module up
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop("ik_bench", None)


@pytest.mark.timeout(180)  # a fresh clone compiles the numba kernels first
def test_quick_run_makes_the_tables(ik_bench, tmp_path, capsys):
    out_json = tmp_path / "bench.json"
    assert ik_bench.main(["--quick", "--peers", "scipy", "--json", str(out_json)]) == 0
    text = capsys.readouterr().out

    for heading in (
        "## 1. The thesis's experiment",
        "## 2. Teleoperation",
        "## 3. Cold targets",
        "## 4. Arbitrary seeds",
        "## 5. Targets",
        "## 6. Kernel costs",
    ):
        assert heading in text
    # the thesis's Table 5.3 is printed beside ours, for each method
    assert text.count("**thesis Table 5.3**") == 3
    assert "5.48 / 4.11" in text and "40.1 / 11.6" in text
    # the baseline of the ratio columns falls back to scipy trf without rtb
    assert "median / scipy least_squares trf median" in text
    for row in ("| ours lm |", "| ours bfgs restarts=50 |", "| scipy least_squares trf |"):
        assert row in text

    data = json.loads(out_json.read_text())
    results = data["results"]
    assert data["meta"]["n_cold"] == 20 and data["meta"]["quick"] is True
    # our LM succeeds on every quick case (success re-checked with our FK)
    assert results["cold"]["ours lm"]["success_rate"] == 1.0
    assert results["cold"]["ours lm restarts=50"]["success_rate"] == 1.0
    assert results["warm"]["ours lm"]["success_rate"] == 1.0
    assert results["warm"]["ours lm"]["jumps"] == 0
    assert results["warm"]["ours lm"]["n"] == data["meta"]["n_warm"]
    assert set(results["thesis"]) >= {
        "nr default",
        "lm thesis (Table 5.2)",
        "bfgs Table 5.2, thesis stop rules only",
    }
