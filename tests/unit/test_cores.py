"""The numerical cores stay free of rclpy and pass the type checker."""

import configparser
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: every numerical core module of the four packages (the nodes wrap these; none may import rclpy)
CORE_MODULES = [
    "iiwa_common.kinematics",
    "iiwa_common.parameters",
    "iiwa_common.cdr",
    "iiwa_common.pacer",
    "iiwa_common.shm_files",
    "iiwa_ik_node.solvers",
    "iiwa_ik_node._ik_kernels",
    "iiwa_ik_node.ik_core",
    "sim_bridge.robot",
    "sim_bridge.fri",
    "sim_bridge.limb",
    "sim_bridge.sim_core",
    "sim_bridge.lbr_stack",
    "stiffness_node.perturbation",
    "stiffness_node.spectral",
    "stiffness_node.fit",
    "stiffness_node.bag_io",
    "stiffness_node.recorder",
    "stiffness_node.robot_frames",
]


def module_path(module: str) -> Path:
    package = module.split(".")[0]
    return ROOT / package / (module.replace(".", "/") + ".py")


def test_the_module_list_names_existing_cores():
    assert all(module_path(module).is_file() for module in CORE_MODULES)


#: imports the cores one after another and names the first after which rclpy is loaded
NO_RCLPY_PROBE = """
import importlib, sys
for module in sys.argv[1:]:
    importlib.import_module(module)
    if "rclpy" in sys.modules:
        sys.exit(f"{module} imports rclpy")
"""


def test_no_core_imports_rclpy():
    completed = subprocess.run(
        [sys.executable, "-c", NO_RCLPY_PROBE, *CORE_MODULES],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert completed.returncode == 0, completed.stderr


def test_the_probe_names_a_module_that_imports_rclpy():
    completed = subprocess.run(
        [sys.executable, "-c", NO_RCLPY_PROBE, "iiwa_common.kinematics", "iiwa_common.ros_io"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert completed.returncode == 1 and "iiwa_common.ros_io imports rclpy" in completed.stderr


def test_every_typed_core_is_a_core():
    """The modules under mypy (mypy.ini, run by make lint) are cores of this list."""
    config = configparser.ConfigParser()
    config.read(ROOT / "mypy.ini")
    typed = config["mypy"]["files"].split(",")
    assert typed and {path.strip() for path in typed} <= {
        str(module_path(module).relative_to(ROOT)) for module in CORE_MODULES
    }
