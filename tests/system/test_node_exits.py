"""Every node's console script exits cleanly: 0 on SIGINT and SIGTERM, 1 on a start error, also
after a peer was SIGKILLed; never by a signal (a crash in teardown shows as a negative code).

Each graph runs in processes of its own, on a ROS domain of its own, discovery on this host only;
the recorder writes into the test's temporary directory.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
START_TIMEOUT_S = 60.0  # a start imports rclpy and loads kernels; slow on a loaded machine
EXIT_TIMEOUT_S = 30.0  # after a start error: the whole start up to it
#: a node's arguments for a quick, quiet start (the perturbation holds until stopped)
ARGS = {
    "iiwa_ik": [],
    "sim_bridge": ["-p", "period_s:=0.005"],
    "perturbation": ["-p", "end_action:=hold", "-p", "sample_rate_hz:=200.0"],
    "recorder": [],
}
#: an invalid parameter of each node: its start must fail with 1
INVALID = {
    "iiwa_ik": ["-p", "method:=no_such_method"],
    "sim_bridge": ["-p", "period_s:=0.003"],
    "perturbation": ["-p", "sample_rate_hz:=-1.0"],
    "recorder": ["-p", "qos_depth:=0"],
}


class Node:
    """A node's console script in a process of its own; its stderr goes to a file."""

    def __init__(self, name: str, domain: int, tmp_path: Path, extra: list[str]) -> None:
        self.name = name
        self.log = tmp_path / f"{name}_{domain}_{time.monotonic_ns()}.log"
        args = list(ARGS[name] if extra is None else extra)
        if name == "recorder":  # a bag of its own, in the test's directory
            args += ["-p", f"output_path:={tmp_path / f'bag_{domain}_{time.monotonic_ns()}'}"]
        env = dict(
            os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"
        )
        with open(self.log, "wb") as log:
            self.process = subprocess.Popen(
                [str(BIN / name), "--ros-args", *args],
                stdout=subprocess.DEVNULL,
                stderr=log,
                env=env,
                cwd=tmp_path,
            )

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_started(self) -> None:
        """Wait for the node's start line (it is up: publishers, subscriptions, loop)."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while f"{self.name} started: " not in self.text():
            assert self.process.poll() is None, f"{self.name} ended at start:\n{self.text()}"
            assert time.monotonic() < deadline, f"{self.name}: no start line:\n{self.text()}"
            time.sleep(0.05)

    def exit_code(self) -> int:
        try:
            return self.process.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            pytest.fail(f"{self.name} did not exit within {EXIT_TIMEOUT_S} s:\n{self.text()}")

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def domains(n: int) -> list[int]:
    """``n`` ROS domain ids, distinct, in this suite's range (100-199)."""
    return random.sample(range(100, 200), n)


@pytest.fixture
def start(tmp_path):
    """Start a node: ``start(name, domain, extra=None)``; what is left running is killed."""
    started: list[Node] = []

    def make(name: str, domain: int, extra: list[str] | None = None) -> Node:
        node = Node(name, domain, tmp_path, extra)
        started.append(node)
        return node

    yield make
    for node in started:
        node.stop()


def expect_exit(nodes: list[Node], code: int) -> None:
    codes = {node.name: node.exit_code() for node in nodes}
    assert codes == {node.name: code for node in nodes}, "\n".join(
        f"--- {node.name} ({codes[node.name]}):\n{node.text()[-3000:]}" for node in nodes
    )


def test_every_node_exits_0_on_sigint_and_on_sigterm(start):
    """Each node alone (the recorder twice); the others meet the other signal below."""
    plan = [
        ("iiwa_ik", signal.SIGINT),
        ("sim_bridge", signal.SIGTERM),
        ("perturbation", signal.SIGINT),
        ("recorder", signal.SIGTERM),
        ("recorder", signal.SIGINT),
    ]
    nodes = [
        start(name, domain) for (name, _), domain in zip(plan, domains(len(plan)), strict=True)
    ]
    for node in nodes:
        node.wait_started()
    for node, (_, signum) in zip(nodes, plan, strict=True):
        node.process.send_signal(signum)
    expect_exit(nodes, 0)


def test_every_node_exits_1_on_an_invalid_parameter(start):
    nodes = [
        start(name, domain, INVALID[name])
        for name, domain in zip(INVALID, domains(len(INVALID)), strict=True)
    ]
    expect_exit(nodes, 1)
    for node in nodes:
        assert f"{node.name}: invalid parameters: " in node.text()


def test_the_graph_exits_0_after_the_recorder_was_killed(start):
    """A recorder SIGKILLed under a running trial leaves its peers to stop cleanly.

    The IK node, the simulator and the perturbation, on one domain with the recorder; each peer
    gets the signal it does not get alone above.
    """
    domain = domains(1)[0]
    recorder = start("recorder", domain)
    peers = [start(name, domain) for name in ("iiwa_ik", "sim_bridge", "perturbation")]
    for node in (recorder, *peers):
        node.wait_started()
    time.sleep(1.0)  # the recorder has matched and takes the streams
    recorder.process.kill()
    assert recorder.exit_code() == -signal.SIGKILL
    time.sleep(0.5)  # the peers go on without it
    for node, signum in zip(peers, (signal.SIGTERM, signal.SIGINT, signal.SIGTERM), strict=True):
        assert node.process.poll() is None, f"{node.name} ended:\n{node.text()}"
        node.process.send_signal(signum)
    expect_exit(peers, 0)
