"""Test-wide environment and layers.

Keeps ROS 2 discovery on this machine and gives each test process its own domain. Each test
gets the marker of its layer from its folder: ``unit`` (tests/unit: no rclpy), ``ros``
(tests/ros: rclpy in this process), ``system`` (tests/system: process graphs, faults, builds).
"""

import os
import sys
import tempfile
from pathlib import Path

import pytest

# Set before anything imports rclpy: default discovery multicasts out of the machine.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_LOG_DIR", os.path.join(tempfile.gettempdir(), "iiwa_stiffness_ros_log"))
# A distinct domain per test process (pytest-xdist workers or parallel CI jobs).
os.environ.setdefault("ROS_DOMAIN_ID", str(20 + os.getpid() % 80))

TESTS = Path(__file__).resolve().parent
LAYERS = ("unit", "ros", "system")
# the shared helpers (stiffness_synthetic, ...) live beside this file
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test with the layer of its folder; a test outside the layers is an error."""
    for item in items:
        layer = Path(item.fspath).resolve().relative_to(TESTS).parts[0]
        if layer not in LAYERS:
            raise pytest.UsageError(
                f"{item.nodeid}: tests live in one of tests/{{{','.join(LAYERS)}}}"
            )
        item.add_marker(getattr(pytest.mark, layer))
