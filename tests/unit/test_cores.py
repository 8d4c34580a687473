"""The numerical cores stay free of rclpy and pass the type checker."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: every numerical core module of the four packages (the nodes wrap these; none may import rclpy)
CORE_MODULES = [
    "iiwa_common.kinematics",
    "iiwa_common.parameters",
    "iiwa_common.cdr",
    "iiwa_common.pacer",
    "iiwa_ik_node.solvers",
    "iiwa_ik_node._ik_kernels",
    "iiwa_ik_node.ik_core",
    "sim_bridge.robot",
    "sim_bridge.fri",
    "sim_bridge.limb",
    "sim_bridge.sim_core",
    "stiffness_node.perturbation",
    "stiffness_node.spectral",
    "stiffness_node.fit",
    "stiffness_node.bag_io",
    "stiffness_node.recorder",
]
#: the cores that pass mypy; cdr, ik_core, spectral, fit and bag_io join once their types hold
TYPED_CORE_MODULES = [
    "iiwa_common.kinematics",
    "iiwa_common.parameters",
    "iiwa_common.pacer",
    "iiwa_ik_node.solvers",
    "iiwa_ik_node._ik_kernels",
    "sim_bridge.robot",
    "sim_bridge.fri",
    "sim_bridge.limb",
    "sim_bridge.sim_core",
    "stiffness_node.perturbation",
    "stiffness_node.recorder",
]


def module_path(module: str) -> Path:
    package = module.split(".")[0]
    return ROOT / package / (module.replace(".", "/") + ".py")


def test_the_module_lists_name_existing_cores():
    assert set(TYPED_CORE_MODULES) <= set(CORE_MODULES)
    assert all(module_path(module).is_file() for module in CORE_MODULES)


@pytest.mark.parametrize("module", CORE_MODULES)
def test_core_imports_no_rclpy(module):
    code = (
        f"import sys, {module}; "
        "assert 'rclpy' not in sys.modules, sorted(m for m in sys.modules if 'rcl' in m)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_cores_type_check():
    paths = [str(module_path(module)) for module in TYPED_CORE_MODULES]
    completed = subprocess.run(
        [sys.executable, "-m", "mypy", "--ignore-missing-imports", "--no-error-summary", *paths],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr
