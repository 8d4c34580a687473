"""The cyclic-node base: one policy for failing loops, direct subscriptions, and ``run_node``.

The test nodes run cycles of 1 ms that do what a test tells them (raise, finish); ``run_node``
runs in this process on the default context, as a console script would.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from ros_graph import InProcessGraph, graph_fixture
from std_msgs.msg import String

from iiwa_common import cyclic_node, direct_take, ros_io
from iiwa_common.cyclic_node import CyclicNode, run_node

STATUS_TOPIC = "/cyclic_test/status"
TOPIC = "/cyclic_test/direct"


class Scripted(CyclicNode):
    """Cycle ``n`` calls ``script(n)`` (if given), then sleeps 1 ms; status at 20 Hz."""

    def __init__(self, script=None, begin=None, node_name: str = "scripted", **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self.cycles = 0
        self.ended = False
        self._script, self._begin = script, begin
        self._status_pub = self.create_publisher(
            DiagnosticArray, STATUS_TOPIC, ros_io.DIAGNOSTICS_QOS
        )
        self.direct_sub = self.create_direct_subscription(String, TOPIC, 10)
        self.create_timer(0.05, self._publish_status)
        self.start_loop(self._cycle, name="scripted loop", realtime_priority=0)

    def loop_begin(self) -> None:
        if self._begin is not None:
            self._begin(self)

    def loop_end(self) -> None:
        self.ended = True

    def _cycle(self) -> None:
        self.cycles += 1
        if self._script is not None:
            self._script(self, self.cycles)
        self.wait_or_stop(0.001)

    def _publish_status(self) -> None:
        self.publish_status(self._status_pub, "scripted", "", "OK", "running", {"n": 1})


@dataclass(frozen=True)
class Config:
    method: str = "dls"


class Graph(InProcessGraph):
    """A scripted node and a listener of its status."""

    def build(self, **kwargs):
        self.statuses: list[tuple[int, str, dict[str, str]]] = []
        self.listener = self.add(rclpy.create_node("listener", context=self.ctx))
        self.listener.create_subscription(
            DiagnosticArray, STATUS_TOPIC, self._on_status, ros_io.DIAGNOSTICS_QOS
        )
        self.publisher = self.listener.create_publisher(String, TOPIC, 10)
        self.node = self.add(Scripted(context=self.ctx, **kwargs))

    def _on_status(self, msg: DiagnosticArray) -> None:
        status = msg.status[0]
        values = {kv.key: kv.value for kv in status.values}
        self.statuses.append((status.level, status.message, values))


graph_factory = graph_fixture(Graph)


def raise_on(*failing: int):
    def script(node, n):
        if n in failing:
            raise RuntimeError(f"cycle {n} failed")

    return script


def test_a_cycle_that_raises_is_counted_reported_as_error_and_the_loop_goes_on(graph_factory):
    g = graph_factory(script=raise_on(3, 4))
    assert g.spin_until(lambda: g.node.cycles >= 50)
    assert g.node.loop_errors == 2 and g.node.last_loop_error == "RuntimeError: cycle 4 failed"
    assert g.node.loop_scheduling == "SCHED_OTHER" and g.node.loop_timer_slack == "1 ns"
    assert g.spin_until(lambda: g.statuses and g.statuses[-1][0] == DiagnosticStatus.OK)
    # ERROR exactly in the reports after which cycles had failed; the count in each
    reported = 0
    for level, message, values in g.statuses:
        errors = int(values.get("loop_errors", "0"))
        if errors > reported:
            assert level == DiagnosticStatus.ERROR and message == (
                f"scripted loop: cycles failed since the last report: {errors - reported}; "
                f"last: {values['last_loop_error']}"
            )
        else:
            assert (level, message) == (DiagnosticStatus.OK, "running")
        assert values["n"] == "1"  # the node's own values stay
        reported = errors
    assert reported == 2 and values["last_loop_error"] == "RuntimeError: cycle 4 failed"
    assert not g.node.finished.is_set() and g.node.exit_code is None


def test_a_dying_loop_reports_error_ends_and_says_why(graph_factory):
    def die(node, n):
        if n == 5:
            raise SystemExit("no way on")  # not an Exception: the cycle cannot go on from it

    g = graph_factory(script=die)
    assert g.spin_until(g.node.finished.is_set)
    assert g.node.exit_code == 1 and g.node.ended and g.node.cycles == 5
    assert g.spin_until(lambda: g.statuses and g.statuses[-1][0] == DiagnosticStatus.ERROR)
    assert g.statuses[-1][1] == "scripted loop died: SystemExit: no way on"


def test_destroy_stops_the_loop_quietly(graph_factory):
    g = graph_factory()
    assert g.spin_until(lambda: g.node.cycles >= 5)
    thread = g.node._loop_thread
    g.node.stop_loop()
    assert not thread.is_alive() and g.node.finished.is_set() and g.node.ended
    assert g.node.exit_code is None and g.node.loop_health("OK", "fine", {}) == ("OK", "fine")


def test_direct_subscriptions_are_left_to_the_loop(graph_factory):
    g = graph_factory()
    assert g.spin_until(lambda: g.node.direct_sub.get_publisher_count() >= 1)
    g.publisher.publish(String(data="for the loop"))
    g.spin_until(lambda: False, timeout_s=0.3)  # the executor spins the node meanwhile
    taken = direct_take.take_all(g.node.direct_sub)
    assert [msg.data for msg, _ in taken] == ["for the loop"]


def test_the_loop_log_takes_every_severity_and_the_start_line_says_what_runs(graph_factory, capfd):
    def warn_then_fail(node, n):
        if n == 1:
            node.loop_log.info("state", "a change of state")
        elif n == 2:
            node.loop_log.warning("odd", "an odd input")
        elif n == 3:
            raise RuntimeError("cycle 3 failed")  # an ERROR from the same throttled log

    g = graph_factory(script=warn_then_fail)
    assert g.spin_until(lambda: g.node.cycles >= 10)
    assert not g.node.finished.is_set() and g.node.loop_errors == 1
    g.node._config = Config()
    line = g.node.log_start("method", rate_hz=1000)
    assert line == (
        "scripted started: method=dls, rate_hz=1000, scheduling=normal, "
        f"publishes {STATUS_TOPIC}, subscribes {TOPIC}"
    )
    err = capfd.readouterr().err
    assert "[WARN]" in err and "an odd input" in err and "scripted loop: RuntimeError" in err
    assert "[INFO]" in err and "a change of state" in err
    assert f"[scripted]: {line}" in err


# -------------------------------------------------------------------------------- run_node
def test_run_node_returns_1_and_logs_why_when_the_loop_dies(capfd):
    def begin(node):
        raise RuntimeError("the device is gone")

    assert run_node(lambda: Scripted(begin=begin), "scripted", []) == 1
    assert "scripted loop died: RuntimeError: the device is gone" in capfd.readouterr().err


def test_run_node_returns_the_exit_code_the_node_finished_with():
    def finish(node, n):
        if n == 3:
            node.finish(3)

    assert run_node(lambda: Scripted(script=finish), "scripted", []) == 3


def test_run_node_keeps_a_loop_whose_cycles_fail_running_until_it_finishes():
    def fail_then_finish(node, n):
        if n == 40:
            node.finish(0 if node.loop_errors == 29 else 2)
        elif n > 10:
            raise RuntimeError(f"cycle {n}")

    started = time.monotonic()
    assert run_node(lambda: Scripted(script=fail_then_finish), "scripted", []) == 0
    assert time.monotonic() - started < 10.0


def test_run_node_exits_0_on_ctrl_c_while_it_prepares_the_process(monkeypatch):
    """A Ctrl-C between the node's start and the executor's first spin ends it cleanly too."""

    def interrupted(priority, logger):
        raise KeyboardInterrupt

    monkeypatch.setattr(cyclic_node, "prepare_process", interrupted)
    made = []

    def make():
        made.append(Scripted())
        return made[-1]

    assert run_node(make, "scripted", []) == 0
    assert made[0].finished.is_set() and made[0].ended and not rclpy.ok()


def test_run_node_refuses_invalid_parameters_with_the_reason(capsys):
    def invalid():
        raise ValueError("period_s=0 must be > 0")

    assert run_node(invalid, "scripted", []) == 1
    assert capsys.readouterr().err == "scripted: invalid parameters: period_s=0 must be > 0\n"


def test_run_node_reports_a_start_up_error_it_was_told_of(capsys):
    class BagExists(Exception):
        pass

    def refuse():
        raise BagExists("bags/trial exists already")

    assert run_node(refuse, "scripted", [], startup_errors=(BagExists,)) == 1
    assert capsys.readouterr().err == "scripted: bags/trial exists already\n"
