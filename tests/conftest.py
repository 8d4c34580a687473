"""Test-wide environment, layers and the process-graph fixture.

Keeps ROS 2 discovery on this machine and gives each test process its own domain. Each test
gets the marker of its layer from its folder: ``unit`` (tests/unit: no rclpy), ``ros``
(tests/ros: rclpy in this process), ``system`` (tests/system: process graphs, faults, builds).
The ``trial_graph`` fixture brings the experiment's graph up for a system test
(``graph_harness``, imported only when a test asks for it: the unit layer imports no rclpy).
"""

import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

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


#: whether a test's call phase failed, for its fixtures' teardown
CALL_FAILED = pytest.StashKey[bool]()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> pytest.TestReport:
    report = yield
    if report.when == "call":
        item.stash[CALL_FAILED] = report.failed
    return report


@pytest.fixture
def trial_graph(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[..., Any]]:
    """Start the trial's graph mid-trial: ``trial_graph(duration_s=30.0, node_overrides=None,
    domain_id=None)``.

    Each call brings up a ``graph_harness.TrialGraph`` in ``tmp_path/graph<n>`` on a domain of
    its own (``domain_id``, else a new one) and returns it (a context manager: a test may close it
    early). Every graph is closed at teardown; when the test failed, the tails of the node logs
    are printed.
    """
    from graph_harness import TrialGraph, next_domain_id

    graphs: list[TrialGraph] = []

    def start(
        duration_s: float = 30.0,
        node_overrides: Mapping[str, Mapping[str, Any]] | None = None,
        domain_id: int | None = None,
    ) -> TrialGraph:
        graph = TrialGraph(
            tmp_path / f"graph{len(graphs)}",
            next_domain_id() if domain_id is None else domain_id,
            duration_s,
            node_overrides,
        )
        graphs.append(graph)
        graph.bring_up()
        return graph

    yield start
    failed = request.node.stash.get(CALL_FAILED, True)
    for graph in graphs:
        graph.close()
        if failed:
            print(f"node logs of {graph.graph.work_dir}:\n{graph.logs(40)}")
