"""Launch-free tests of the sim_bridge node: real rclpy, private Context, SingleThreadedExecutor in a thread.

The fast streams (/joint_states, /iiwa/ee_pose, /iiwa/ee_wrench) are taken directly from deep
reliable queues (ros_io.take_all) so the test's executor only serves /iiwa/fri_state, the ground
truth and the service client.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from iiwa_common import realtime, ros_io
from iiwa_common.kinematics import (
    JOINT_NAMES,
    KUKA_JOINT_SIGN,
    dh_from_kuka,
    forward_kinematics,
    geometric_jacobian,
)
from sim_bridge import bridge_node
from sim_bridge.bridge_node import SimBridgeNode
from sim_bridge.sim_core import SimConfig, config_yaml

CONFIG_YAML = Path(__file__).resolve().parents[2] / "sim_bridge" / "config" / "sim_bridge.yaml"


class Graph:
    """The sim node and a test node (command publisher, subscribers, service client), executor in a thread."""

    def __init__(self, **overrides):
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.sim = self.test_node = self.executor = None
        self.fri_states: list[dict[str, str]] = []
        self.truths: list[dict] = []
        try:
            self.sim = SimBridgeNode(
                context=self.ctx,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
            )
            node = self.test_node = rclpy.create_node("sim_test", context=self.ctx)
            direct = ros_io.DirectTakeCallbackGroup()
            self.streams = {
                topic: node.create_subscription(
                    kind, topic, lambda m: None, ros_io.RECORDER_QOS, callback_group=direct
                )
                for topic, kind in (
                    (bridge_node.JOINT_STATE_TOPIC, JointState),
                    (bridge_node.EE_POSE_TOPIC, PoseStamped),
                    (bridge_node.EE_WRENCH_TOPIC, WrenchStamped),
                )
            }
            self.received: dict[str, list] = {topic: [] for topic in self.streams}
            node.create_subscription(
                DiagnosticArray,
                bridge_node.FRI_STATE_TOPIC,
                self._on_fri_state,
                ros_io.DIAGNOSTICS_QOS,
            )
            self.command_pub = node.create_publisher(
                JointState, bridge_node.COMMAND_TOPIC, ros_io.RELIABLE_REALTIME_QOS
            )
            self.start_client = node.create_client(Trigger, bridge_node.START_SERVICE)
            self.executor = SingleThreadedExecutor(context=self.ctx)
            self.executor.add_node(self.sim)
            self.executor.add_node(node)
            self._spinner = threading.Thread(target=self._spin, daemon=True)
            self._spinner.start()
            assert self.wait_until(
                lambda: (
                    self.command_pub.get_subscription_count() >= 1
                    and all(s.get_publisher_count() >= 1 for s in self.streams.values())
                )
            )
        except BaseException:
            self.close()
            raise

    def _spin(self):
        while self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - the context shut down under the spin
                return

    def _on_fri_state(self, msg: DiagnosticArray) -> None:
        status = msg.status[0]
        assert status.name == "fri"
        values = {kv.key: kv.value for kv in status.values}
        assert values["session_state"] == status.message
        self.fri_states.append(values)

    def subscribe_ground_truth(self):
        self.test_node.create_subscription(
            String,
            bridge_node.GROUND_TRUTH_TOPIC,
            lambda m: self.truths.append(json.loads(m.data)),
            bridge_node.GROUND_TRUTH_QOS,
        )

    def take(self) -> None:
        for topic, sub in self.streams.items():
            self.received[topic].extend(msg for msg, _ in ros_io.take_all(sub))

    def wait_until(self, condition, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
            self.take()
        return True

    def state(self) -> str:
        return self.fri_states[-1]["session_state"] if self.fri_states else ""

    def measured_kuka(self) -> np.ndarray:
        self.take()
        return np.array(self.received[bridge_node.JOINT_STATE_TOPIC][-1].position)

    def command(self, q_kuka) -> None:
        self.command_pub.publish(ros_io.joint_state(JOINT_NAMES, np.asarray(q_kuka), 0))

    def start_commanding(self):
        assert self.start_client.wait_for_service(timeout_sec=2.0)
        future = self.start_client.call_async(Trigger.Request())
        assert self.wait_until(future.done)
        return future.result()

    def activate(self) -> np.ndarray:
        """Wait for COMMANDING_WAIT (auto start), send the measured position; returns it (KUKA)."""
        assert self.wait_until(lambda: self.state() == "COMMANDING_WAIT")
        q = self.measured_kuka()
        assert self.wait_until(lambda: self.command(q) or self.state() == "COMMANDING_ACTIVE")
        return q

    def close(self) -> None:
        if self.sim is not None:
            self.sim.destroy_node()  # stops the loop first
        if self.executor is not None:
            self.executor.shutdown()
        if self.test_node is not None:
            self.test_node.destroy_node()
        self.ctx.try_shutdown()


@pytest.fixture
def make_graph():
    graphs = []

    def make(**overrides) -> Graph:
        graphs.append(Graph(**overrides))
        return graphs[-1]

    yield make
    for graph in graphs:
        graph.close()


def by_stamp(messages):
    return {ros_io.stamp_to_ns(m.header.stamp): m for m in messages}


def test_yaml_equals_the_config_defaults():
    on_disk = yaml.safe_load(CONFIG_YAML.read_text())["sim_bridge"]["ros__parameters"]
    defaults = {
        f.name: list(f.default) if isinstance(f.default, tuple) else f.default
        for f in SimConfig.parameter_fields()
    }
    assert on_disk == defaults
    assert (
        CONFIG_YAML.read_text() == config_yaml()
    )  # regenerate with sim_core.config_yaml() after a change
    assert all(f.metadata["description"] for f in SimConfig.parameter_fields())


def test_publishes_every_period_with_exact_stamps_and_consistent_fk(make_graph):
    period_s = 0.002
    graph = make_graph(period_s=period_s)
    joint_topic, pose_topic, wrench_topic = (
        bridge_node.JOINT_STATE_TOPIC,
        bridge_node.EE_POSE_TOPIC,
        bridge_node.EE_WRENCH_TOPIC,
    )
    graph.activate()  # commanding: the hand's spring and its torques are on
    graph.received = {topic: [] for topic in graph.received}
    started = time.monotonic()
    graph.wait_until(lambda: False, timeout_s=1.0)
    elapsed = time.monotonic() - started
    joint_states = graph.received[joint_topic]
    stamps = np.array([ros_io.stamp_to_ns(m.header.stamp) for m in joint_states])
    assert len(stamps) >= 0.8 * elapsed / period_s  # about every period arrived
    assert np.all(np.diff(stamps) > 0)
    # exactly periodic: every stamp on the grid; a gap only where the loop skipped ahead after a
    # stall of more than MAX_CATCH_UP_PERIODS (possible on a loaded machine, counted by the node)
    intervals = np.diff(stamps)
    period_ns = int(round(period_s * 1e9))
    assert np.all(intervals % period_ns == 0), intervals[intervals % period_ns != 0]
    assert np.mean(intervals == period_ns) >= 0.99
    assert np.sum(intervals // period_ns - 1) <= graph.sim.timing.skipped_periods
    poses, wrenches = by_stamp(graph.received[pose_topic]), by_stamp(graph.received[wrench_topic])
    common = [
        m
        for m in joint_states
        if ros_io.stamp_to_ns(m.header.stamp) in poses.keys() & wrenches.keys()
    ]
    assert len(common) >= 0.9 * len(joint_states)
    for msg in common[::10]:
        stamp = ros_io.stamp_to_ns(msg.header.stamp)
        assert list(msg.name) == list(JOINT_NAMES)
        q_dh = dh_from_kuka(np.array(msg.position))
        pose = poses[stamp]
        assert pose.header.frame_id == "iiwa_link_0"
        np.testing.assert_allclose(
            ros_io.pose_to_matrix(pose.pose), forward_kinematics(q_dh), atol=1e-9
        )
        force = np.array([getattr(wrenches[stamp].wrench.force, axis) for axis in "xyz"])
        effort_dh = np.array(msg.effort) * KUKA_JOINT_SIGN
        np.testing.assert_allclose(effort_dh, geometric_jacobian(q_dh)[:3].T @ force, atol=1e-9)
    assert any(np.any(np.array(m.effort) != 0.0) for m in common)  # the hand is on the handle


def test_follows_commands_and_a_jump_stops_until_the_service_restarts(make_graph):
    graph = make_graph(period_s=0.005)
    q_start = graph.activate()
    step = np.r_[0.001, -0.001, 0.0, 0.001, 0.0, 0.0, 0.002]  # well below v_max * 5 ms
    q = q_start.copy()
    for _ in range(60):
        q = q + step
        graph.command(q)
        time.sleep(0.005)
    assert graph.wait_until(
        lambda: np.max(np.abs(graph.measured_kuka() - q)) < 1e-4 or graph.command(q)
    )
    assert graph.state() == "COMMANDING_ACTIVE" and graph.fri_states[-1]["safety_stops"] == "0"

    jump = q + np.r_[0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0]
    graph.command(jump)
    assert graph.wait_until(lambda: graph.state() == "MONITORING_READY")
    stopped = graph.fri_states[-1]
    assert (
        stopped["last_stop_reason"] == "jump"
        and stopped["safety_stops"] == "1"
        and stopped["commanding"] == "false"
    )
    for _ in range(20):  # ignored: the robot holds
        graph.command(jump)
        time.sleep(0.005)
    np.testing.assert_allclose(graph.measured_kuka(), q, atol=1e-3)

    response = graph.start_commanding()
    assert response.success and "COMMANDING_WAIT" in response.message
    assert graph.wait_until(lambda: graph.state() == "COMMANDING_WAIT")
    q_held = graph.measured_kuka()  # the client re-seeds from /joint_states
    assert graph.wait_until(lambda: graph.command(q_held) or graph.state() == "COMMANDING_ACTIVE")
    assert graph.start_commanding().message.startswith("already commanding")


def test_commands_in_any_joint_order_are_followed_and_a_missing_joint_stops(make_graph):
    """The command reader's fallback path (names not in the node's order), and its errors."""
    graph = make_graph(period_s=0.005)
    q = graph.activate() + np.r_[0.002, 0.0, 0.0, -0.002, 0.0, 0.0, 0.001]
    order = [6, 2, 0, 1, 5, 3, 4]
    shuffled = JointState(name=[JOINT_NAMES[i] for i in order], position=q[order].tolist())
    assert graph.wait_until(
        lambda: (
            graph.command_pub.publish(shuffled) or np.max(np.abs(graph.measured_kuka() - q)) < 1e-4
        )
    )
    assert graph.state() == "COMMANDING_ACTIVE"
    graph.command_pub.publish(JointState(name=list(JOINT_NAMES[:6]), position=q[:6].tolist()))
    assert graph.wait_until(lambda: graph.state() == "MONITORING_READY")
    assert graph.fri_states[-1]["last_stop_reason"] == "non_finite"


def test_ground_truth_reaches_a_late_subscriber(make_graph):
    graph = make_graph(period_s=0.01, seed=5, force_noise_std_n=0.2)
    graph.activate()
    time.sleep(0.2)
    graph.subscribe_ground_truth()  # after the node published it
    assert graph.wait_until(lambda: graph.truths)
    truth = graph.truths[-1]
    assert truth["seed"] == 5 and truth["force_noise_std"] == 0.2 and truth["period_s"] == 0.01
    assert truth["stiffness"][0] == [300.0, -60.0, 20.0]
    T = ros_io.pose_to_matrix(graph.received[bridge_node.EE_POSE_TOPIC][0].pose)
    np.testing.assert_allclose(
        truth["rest_position"], T[:3, 3], atol=1e-3
    )  # where commanding started


def test_initial_pose_and_a_timeout_after_the_commands_stop(make_graph):
    q_initial = [0.1, 0.5, -0.1, -1.2, 0.1, 1.0, 0.3]
    graph = make_graph(
        period_s=0.005, initial_joint_positions=q_initial, command_timeout_periods=10
    )
    np.testing.assert_allclose(graph.activate(), q_initial, atol=1e-12)
    assert graph.wait_until(lambda: graph.state() == "MONITORING_READY")  # 50 ms without a command
    assert graph.fri_states[-1]["last_stop_reason"] == "command_timeout"


@pytest.mark.parametrize(
    "name, value, match",
    [
        ("period_s", 0.003, "period_s"),
        ("servo_bandwidth_hz", 600.0, "servo_bandwidth_hz"),
        ("initial_joint_positions", [0.0] * 6, "initial_joint_positions"),
        ("limb_stiffness_n_per_m", [1.0] * 8, "stiffness"),
        ("qos_depth", 0, "qos_depth"),
        ("perod_s", 0.002, "unknown parameters"),
        ("realtime_priority", 100, "realtime_priority"),
        ("spin_wait_s", 0.002, "spin_wait_s"),
    ],
)
def test_invalid_parameters_refuse_to_start(name, value, match):
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(ValueError, match=match):
            SimBridgeNode(context=ctx, parameter_overrides=[Parameter(name, value=value)])
    finally:
        ctx.try_shutdown()


def test_main_exits_1_with_the_reason(capsys):
    assert bridge_node.main(["--ros-args", "-p", "period_s:=0.003"]) == 1
    assert "period_s" in capsys.readouterr().err


def test_a_refused_realtime_priority_leaves_the_loop_running_and_says_so(make_graph, monkeypatch):
    monkeypatch.setattr(
        realtime, "set_thread_realtime_priority", lambda priority: "refused for the test"
    )
    graph = make_graph(period_s=0.005, realtime_priority=10)
    assert graph.wait_until(lambda: len(graph.received[bridge_node.JOINT_STATE_TOPIC]) >= 20)
    assert graph.sim.loop_scheduling == "SCHED_OTHER (SCHED_FIFO 10 refused: refused for the test)"
    assert graph.sim.loop_timer_slack == "1 ns"


def test_loop_timing_counts_the_periods_over_the_jitter_budget():
    from sim_bridge.bridge_node import PERIOD_ERROR_BUDGET_NS, LoopTiming

    period_ns = 1_000_000
    timing = LoopTiming()
    late = {10: 300_000, 50: 150_000, 70: 250_000}  # wake-up latencies [ns] of three periods
    for k in range(1, 101):
        deadline = k * period_ns
        timing.add(deadline, deadline + late.get(k, 1_000), 50_000)
    values = timing.summary_and_reset(period_ns)
    errors = np.abs(
        np.diff([k * period_ns + late.get(k, 1_000) for k in range(1, 101)]) - period_ns
    )
    assert values["intervals"] == 99
    assert (
        values["period_error_over_budget"]
        == np.count_nonzero(errors > PERIOD_ERROR_BUDGET_NS)
        == 4
    )
    assert values["period_error_max_s"] == pytest.approx(0.299e-3)
    assert values["wake_latency_max_s"] == pytest.approx(0.3e-3)
