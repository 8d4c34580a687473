"""The experiment's ROS graph as separate processes: start, watch and stop the nodes (no rclpy).

Each node runs in its own process (its own GIL): the robot's FRI-period loop, the IK command loop,
the perturbation loop and the recorder's batch loop would otherwise share one interpreter lock on
a two-core machine. A process is the node's console script when one is installed beside this
interpreter (what ``ros2 run`` would start), else the same entry point through ``python -c``; the
parameters of all nodes go into one YAML file (``--ros-args --params-file``), which the trial
keeps.

Every child gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the caller's environment sets
a range: DDS discovery stays on this machine. It also gets the graph's Fast DDS profile
(``config/fastdds_graph.xml`` of this package, as ``FASTRTPS_DEFAULT_PROFILES_FILE``) unless the
caller names a profile of its own: shared-memory ports and segments deep enough that a recorder
held off the CPU for 2 s at 500 Hz loses nothing (the file says why). The recorder's process
gets ``config/fastdds_recorder.xml`` in its place, the same transport whose ports also wait 3 s
before they take a held recorder for a dead one (:func:`node_environment`).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from iiwa_common.shm_files import remove_unused_fastdds_files

__all__ = [
    "NodeSpec",
    "NodeProcess",
    "ProcessGraph",
    "NODE_ENTRY_POINTS",
    "graph_environment",
    "FASTDDS_PROFILE",
    "fastdds_profile_path",
    "node_environment",
    "write_parameter_file",
]

#: console script -> (package, module) of every node the experiment starts.
NODE_ENTRY_POINTS: Mapping[str, tuple[str, str]] = {
    "sim_bridge": ("sim_bridge", "sim_bridge.bridge_node"),
    "iiwa_ik": ("iiwa_ik_node", "iiwa_ik_node.ik_node"),
    "perturbation": ("stiffness_node", "stiffness_node.perturbation_node"),
    "recorder": ("stiffness_node", "stiffness_node.recorder_node"),
}

#: the graph's Fast DDS profile, in this package's installed config folder
FASTDDS_PROFILE = "fastdds_graph.xml"
#: the profiles of nodes whose ports differ (by executable), in the same folder
NODE_FASTDDS_PROFILES: Mapping[str, str] = {"recorder": "fastdds_recorder.xml"}
#: what Fast DDS 2.x (rmw_fastrtps_cpp on Jazzy) reads the default profiles from
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"


def fastdds_profile_path(name: str = FASTDDS_PROFILE) -> Path:
    """Return an installed Fast DDS profile of the graph's processes (:data:`FASTDDS_PROFILE`).

    Raises
    ------
    FileNotFoundError
        The package's config folder or the file is not installed.
    """
    from iiwa_common.package_files import config_file

    return config_file("stiffness_node", name)


#: SIGINT lets a node finalise (the recorder writes metadata.yaml); then SIGTERM, then SIGKILL.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGKILL)


def graph_environment(
    base: Mapping[str, str] | None = None, domain_id: int | None = None
) -> dict[str, str]:
    """Return the environment of the node processes.

    ``base`` (default: this process's environment) with localhost discovery, the graph's Fast DDS
    profile (:func:`fastdds_profile_path`) and one BLAS thread unless set, unbuffered output and
    ``ROS_DOMAIN_ID`` when ``domain_id`` is given (0..232).
    """
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if not env.get(PROFILES_ENV):
        env[PROFILES_ENV] = str(fastdds_profile_path())
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"  # logs reach the file as they happen
    if domain_id is not None:
        if not 0 <= domain_id <= 232:
            raise ValueError(f"{domain_id=} must be within 0..232")
        env["ROS_DOMAIN_ID"] = str(domain_id)
    return env


def node_environment(executable: str, env: Mapping[str, str]) -> dict[str, str]:
    """Return the environment of node ``executable`` in a graph whose environment is ``env``.

    ``env`` itself, except that a node of :data:`NODE_FASTDDS_PROFILES` gets its own profile where
    ``env`` names the graph's (a caller's own profile stays).
    """
    node_env = dict(env)
    profile = NODE_FASTDDS_PROFILES.get(executable)
    if profile is not None and node_env.get(PROFILES_ENV) == str(fastdds_profile_path()):
        node_env[PROFILES_ENV] = str(fastdds_profile_path(profile))
    return node_env


def node_command(executable: str) -> list[str]:
    """Return the argv that starts the node ``executable`` (a key of NODE_ENTRY_POINTS)."""
    if executable not in NODE_ENTRY_POINTS:
        raise ValueError(f"unknown node {executable!r}; known: {sorted(NODE_ENTRY_POINTS)}")
    script = Path(sys.executable).parent / executable
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    found = shutil.which(executable)
    if found:
        return [found]
    module = NODE_ENTRY_POINTS[executable][1]
    return [sys.executable, "-c", f"import sys; from {module} import main; sys.exit(main())"]


class _ParameterFileDumper(yaml.SafeDumper):
    """YAML without anchors and aliases: rcl's parameter-file parser refuses them."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def write_parameter_file(path: Path, parameters: Mapping[str, Mapping[str, Any]]) -> Path:
    """Write one ROS 2 parameter file for all nodes and return its path.

    The layout is ``{node_name: {ros__parameters: {...}}}``; a value shared by several nodes is
    written out at each.
    """
    document = {name: {"ros__parameters": dict(values)} for name, values in parameters.items()}
    path.write_text(yaml.dump(document, Dumper=_ParameterFileDumper, sort_keys=False))
    return path


@dataclass(frozen=True)
class NodeSpec:
    """One node process: which executable, its node name, parameters and topic remappings."""

    executable: str
    node_name: str
    parameters: Mapping[str, Any] = field(default_factory=dict)
    remappings: Mapping[str, str] = field(default_factory=dict)

    @property
    def parameter_key(self) -> str:
        """The node's key in a parameter file: its name, under its namespace (``__ns``) if any.

        rcl matches a key without a namespace to the root namespace only.
        """
        namespace = self.remappings.get("__ns", "").rstrip("/")
        return f"{namespace}/{self.node_name}" if namespace else self.node_name

    def argv(self, parameter_file: Path | None) -> list[str]:
        """Return the command line of the node: its executable, name, parameters, remappings."""
        ros_args = ["--ros-args", "-r", f"__node:={self.node_name}"]
        if parameter_file is not None:
            ros_args += ["--params-file", str(parameter_file)]
        for source, target in self.remappings.items():
            ros_args += ["-r", f"{source}:={target}"]
        return node_command(self.executable) + ros_args


class NodeProcess:
    """A started node: its process, log file, and a stop that lets it finalise."""

    def __init__(
        self, spec: NodeSpec, parameter_file: Path | None, log_dir: Path, env: Mapping[str, str]
    ) -> None:
        self.spec = spec
        self.log_path = log_dir / f"{spec.node_name}.log"
        # append: a node started again (fault tests) keeps the log of its previous process above
        self._log = self.log_path.open("ab")
        if self._log.tell():
            self._log.write(f"--- {spec.node_name} started again ---\n".encode())
            self._log.flush()
        self.started_at = time.monotonic()
        self.process = subprocess.Popen(
            spec.argv(parameter_file),
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=dict(env),
            start_new_session=True,
        )

    @property
    def name(self) -> str:
        """The node name."""
        return self.spec.node_name

    @property
    def pid(self) -> int:
        """The process id."""
        return self.process.pid

    def returncode(self) -> int | None:
        """Return the exit code, or None while the process runs."""
        return self.process.poll()

    def wait(self, timeout_s: float) -> int | None:
        """Wait up to ``timeout_s`` for the exit; return the exit code, or None on timeout."""
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, grace_s: float = 10.0) -> int:
        """Send SIGINT, then SIGTERM, then SIGKILL, each after ``grace_s`` without exit.

        Returns the exit code; the log file is closed.
        """
        for sig in STOP_SIGNALS:
            if self.process.poll() is not None:
                break
            self.process.send_signal(sig)
            if self.wait(grace_s) is not None:
                break
        code = self.process.wait()
        self._log.close()
        return code

    def kill(self) -> int:
        """Kill the process at once (SIGKILL: it cannot finalise); return the exit code."""
        self.process.kill()
        code = self.process.wait()
        self._log.close()
        return code

    def log_tail(self, lines: int = 20) -> str:
        """Return the last ``lines`` lines of the node's log."""
        if not self._log.closed:  # closed once the node was stopped or killed
            self._log.flush()
        text = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(text[-lines:])


class ProcessGraph:
    """Start node processes in order and stop them in reverse order; a context manager.

    Before any node starts, the Fast DDS shared-memory files that no process uses are removed
    (:func:`iiwa_common.shm_files.remove_unused_fastdds_files`, unless ``remove_unused_shm`` is
    false; the removed files are in ``removed_shm_files``): a node would otherwise reopen a port a
    killed process left behind, with that process's queue and health check instead of the graph's
    profile.
    """

    def __init__(
        self,
        specs: Sequence[NodeSpec],
        work_dir: Path,
        env: Mapping[str, str] | None = None,
        remove_unused_shm: bool = True,
    ) -> None:
        names = [spec.node_name for spec in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"node names must be unique: {names}")
        self.specs = list(specs)
        self.work_dir = Path(work_dir)
        self.log_dir = self.work_dir / "logs"
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.parameter_file = write_parameter_file(
            self.work_dir / "parameters.yaml",
            {spec.parameter_key: spec.parameters for spec in self.specs},
        )
        self.env = dict(graph_environment() if env is None else env)
        self.processes: dict[str, NodeProcess] = {}
        self.removed_shm_files = remove_unused_fastdds_files() if remove_unused_shm else []

    def start(self, node_name: str) -> NodeProcess:
        """Start one node of the graph, also again after it stopped; return its process.

        Raises
        ------
        RuntimeError
            The node is running.
        """
        spec = next(s for s in self.specs if s.node_name == node_name)
        running = self.processes.get(node_name)
        if running is not None and running.returncode() is None:
            raise RuntimeError(f"{node_name} is already running (pid {running.pid})")
        self.processes[node_name] = NodeProcess(
            spec, self.parameter_file, self.log_dir, node_environment(spec.executable, self.env)
        )
        return self.processes[node_name]

    def start_all(self) -> None:
        """Start every node, in the order of the specs."""
        for spec in self.specs:
            self.start(spec.node_name)

    def exited(self) -> dict[str, int]:
        """Return the nodes that have exited, with their exit codes."""
        return {
            name: code
            for name, process in self.processes.items()
            if (code := process.returncode()) is not None
        }

    def stop_all(self, grace_s: float = 10.0) -> dict[str, int]:
        """Stop the started nodes in reverse start order (:meth:`NodeProcess.stop`).

        Returns the exit codes by node name.
        """
        codes = {}
        for name in reversed(list(self.processes)):
            codes[name] = self.processes[name].stop(grace_s)
        return codes

    def __enter__(self) -> "ProcessGraph":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
