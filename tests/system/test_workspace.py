"""The colcon workspace builds the four ament_python packages as a ROS 2 machine would."""

import configparser
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ["iiwa_common", "iiwa_ik_node", "sim_bridge", "stiffness_node"]
#: what `ros2 run <package> <executable>` must find after `colcon build`
EXECUTABLES = {
    "iiwa_common": [],
    "iiwa_ik_node": ["iiwa_ik"],
    "sim_bridge": ["sim_bridge"],
    "stiffness_node": ["perturbation", "recorder", "stiffness", "stiffness_experiment"],
}


def read_setup_cfg(package: str) -> configparser.ConfigParser:
    config = configparser.ConfigParser()
    assert config.read(ROOT / package / "setup.cfg"), f"{package}/setup.cfg is missing"
    return config


@pytest.mark.parametrize("package", PACKAGES)
def test_ament_python_layout(package):
    root = ROOT / package
    manifest = ET.parse(root / "package.xml").getroot()
    assert manifest.get("format") == "3"
    assert manifest.findtext("name") == package
    assert manifest.find("export/build_type").text == "ament_python"
    assert (root / "resource" / package).is_file()
    config = read_setup_cfg(package)
    assert config["develop"]["script_dir"] == f"$base/lib/{package}"
    assert config["install"]["install_scripts"] == f"$base/lib/{package}"
    link = ROOT / "ros2_ws" / "src" / package
    assert link.is_symlink() and not os.path.isabs(os.readlink(link))
    assert link.resolve() == root


@pytest.mark.parametrize("package", PACKAGES)
def test_every_console_script_is_checked(package):
    """The console scripts declared in setup.cfg are the executables the colcon build checks."""
    config = read_setup_cfg(package)
    declared = config.get("options.entry_points", "console_scripts", fallback="")
    scripts = re.findall(r"^(\w+) = [\w.]+:main$", declared, re.MULTILINE)
    assert sorted(scripts) == sorted(EXECUTABLES[package])


def test_colcon_build(tmp_path):
    colcon = Path(sys.executable).parent / "colcon"
    env = dict(os.environ, COLCON_HOME=str(tmp_path / "colcon_home"))
    completed = subprocess.run(
        [
            str(colcon),
            "--log-base",
            str(tmp_path / "log"),
            "build",
            "--base-paths",
            str(ROOT / "ros2_ws" / "src"),
            "--build-base",
            str(tmp_path / "build"),
            "--install-base",
            str(tmp_path / "install"),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr
    install = tmp_path / "install"
    for package in PACKAGES:
        assert (
            install / package / "share" / "ament_index" / "resource_index" / "packages" / package
        ).exists()
        assert (install / package / "share" / package / "package.xml").exists()
        if EXECUTABLES[package]:  # every package with a node ships its parameter files
            assert list((install / package / "share" / package / "config").glob("*.yaml"))
        for executable in EXECUTABLES[package]:
            path = install / package / "lib" / package / executable
            assert path.is_file() and os.access(path, os.X_OK), path
    sites = [
        next((install / package / "lib").glob("python3*/site-packages")) for package in PACKAGES
    ]
    assert (sites[0] / "iiwa_common" / "kinematics.py").exists()
    # what `ros2 run iiwa_ik_node iiwa_ik` runs; an invalid parameter makes it exit at once, with
    # the reason
    executable = install / "iiwa_ik_node" / "lib" / "iiwa_ik_node" / "iiwa_ik"
    assert_refuses_bad_parameter(
        [str(executable)], dict(env, PYTHONPATH=os.pathsep.join(map(str, sites)))
    )


def assert_refuses_bad_parameter(command, env):
    completed = subprocess.run(
        [*command, "--ros-args", "-p", "method:=gauss"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert completed.returncode == 1, completed.stdout + completed.stderr
    assert "method='gauss' must be one of" in completed.stderr


def test_console_script_in_the_venv():
    assert_refuses_bad_parameter([str(Path(sys.executable).parent / "iiwa_ik")], dict(os.environ))


@pytest.mark.parametrize("package", ["sim_bridge", "stiffness_node"])
def test_the_simulator_and_the_analysis_import_nothing_of_the_ik_package(package):
    """The shared layer is iiwa_common: the simulator and the analysis need none of the solvers."""
    pattern = re.compile(r"^\s*(from|import)\s+iiwa_ik_node\b", re.MULTILINE)
    offenders = [
        str(path.relative_to(ROOT))
        for path in (ROOT / package).rglob("*.py")
        if pattern.search(path.read_text())
    ]
    assert offenders == []
