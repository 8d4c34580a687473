"""The numerical cores stay free of rclpy and pass the type checker."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CORE_MODULES = ["iiwa_common.kinematics", "iiwa_ik_node.solvers", "iiwa_ik_node._ik_kernels"]


@pytest.mark.parametrize("module", CORE_MODULES)
def test_core_imports_no_rclpy(module):
    code = f"import sys, {module}; assert 'rclpy' not in sys.modules, sorted(m for m in sys.modules if 'rcl' in m)"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_cores_type_check():
    paths = [
        str(ROOT / module.split(".")[0] / (module.replace(".", "/") + ".py"))
        for module in CORE_MODULES
    ]
    completed = subprocess.run(
        [sys.executable, "-m", "mypy", "--ignore-missing-imports", "--no-error-summary", *paths],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr
