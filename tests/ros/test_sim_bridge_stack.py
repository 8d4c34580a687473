"""The sim_bridge node in the lbr_stack profile, as a client of lbr_fri_ros2_stack sees it.

Launch-free, real rclpy, a private Context; the node and a test node in the /lbr namespace with
the stack's joint and frame names. The streams (/lbr/joint_states, the wrench) are taken
directly from deep reliable queues; the test's executor serves /lbr/iiwa/fri_state and the
restart client.
"""

from __future__ import annotations

import time

import numpy as np
import rclpy
import scipy.signal
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_graph import ThreadSpunGraph, graph_fixture
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from urdf_oracle import URDF  # tests/data/iiwa14.urdf, KUKA's joint convention, its own FK

from iiwa_common import ros_io
from sim_bridge import bridge_node
from sim_bridge.bridge_node import SimBridgeNode
from sim_bridge.lbr_stack import DEFAULT_FT_THRESHOLDS

LBR_NAMES = [f"lbr_A{i + 1}" for i in range(7)]
PERIOD_S = 0.005
UPDATE_NS = 10_000_000  # the controller manager's 100 Hz
STACK = {
    "interface_profile": "lbr_stack",
    "joint_names": LBR_NAMES,
    "base_frame": "lbr_link_0",
    "period_s": PERIOD_S,
}


class StackGraph(ThreadSpunGraph):
    """The sim node under /lbr and a test node there: forward commands out, streams in."""

    def build(self, **overrides):
        self.parameters = STACK | overrides
        self.fri_states: list[dict[str, str]] = []
        self.sim = self.add(
            SimBridgeNode(
                context=self.ctx,
                namespace="/lbr",
                parameter_overrides=[Parameter(k, value=v) for k, v in self.parameters.items()],
            )
        )
        node = self.test_node = self.add(
            rclpy.create_node("stack_client", context=self.ctx, namespace="/lbr")
        )
        self.subscribe_streams(
            node,
            (("joint_states", JointState), ("force_torque_broadcaster/wrench", WrenchStamped)),
        )
        node.create_subscription(
            DiagnosticArray, "iiwa/fri_state", self._on_fri_state, ros_io.DIAGNOSTICS_QOS
        )
        # what a client of the stack does: reliable, as the forward controller subscribes
        self.command_pub = node.create_publisher(
            Float64MultiArray, "forward_position_controller/commands", 10
        )
        self.restart_client = node.create_client(Trigger, "sim_bridge/restart")
        self.start_spinning()
        assert self.spin_until(
            lambda: (
                self.command_pub.get_subscription_count() >= 1
                and all(s.get_publisher_count() >= 1 for s in self.streams.values())
            )
        )

    def _on_fri_state(self, msg: DiagnosticArray) -> None:
        self.fri_states.append({kv.key: kv.value for kv in msg.status[0].values})

    def state(self) -> str:
        return self.fri_states[-1]["session_state"] if self.fri_states else ""

    @property
    def joint_states(self) -> list[JointState]:
        return self.received["joint_states"]

    def measured(self) -> np.ndarray:
        self.spin_once()
        return np.array(self.joint_states[-1].position)

    def command(self, q_kuka) -> None:
        self.command_pub.publish(ros_io.float64_multi_array(np.asarray(q_kuka)))

    def active(self) -> None:
        assert self.spin_until(lambda: self.state() == "COMMANDING_ACTIVE" and self.joint_states)

    def settled(self, timeout_s: float = 5.0) -> np.ndarray:
        """Wait until the joints stay put for 0.1 s; their position (KUKA)."""
        window = int(0.1 / (UPDATE_NS * 1e-9))

        def still() -> bool:
            last = self.joint_states[-window:]
            return len(last) == window and np.ptp([m.position for m in last], axis=0).max() < 1e-7

        assert self.spin_until(still, timeout_s)
        return np.array(self.joint_states[-1].position)

    def restart(self) -> Trigger.Response:
        assert self.restart_client.wait_for_service(timeout_sec=2.0)
        future = self.restart_client.call_async(Trigger.Request())
        assert self.spin_until(future.done)
        return future.result()


make_graph = graph_fixture(StackGraph)


def stamp(msg) -> int:
    return ros_io.stamp_to_ns(msg.header.stamp)


def test_it_has_the_stacks_topics_and_none_of_the_fri_profiles(make_graph, capfd):
    graph = make_graph()
    sim = graph.sim
    published = {
        name for name, _ in sim.get_publisher_names_and_types_by_node("sim_bridge", "/lbr")
    }
    subscribed = {
        name for name, _ in sim.get_subscriber_names_and_types_by_node("sim_bridge", "/lbr")
    }
    services = {name for name, _ in sim.get_service_names_and_types_by_node("sim_bridge", "/lbr")}
    assert {
        "/lbr/joint_states",
        "/lbr/force_torque_broadcaster/wrench",
        "/lbr/iiwa/fri_state",
        "/lbr/sim_bridge/ground_truth",
        "/lbr/sim_bridge/diagnostics",
    } <= published
    assert not published & {
        "/lbr/iiwa/ee_pose",
        "/lbr/iiwa/ee_wrench",
        "/lbr/iiwa/commanded_joint_states",
    }
    assert "/lbr/forward_position_controller/commands" in subscribed
    assert "/lbr/iiwa/joint_command" not in subscribed
    assert "/lbr/sim_bridge/restart" in services and "/lbr/iiwa/start_commanding" not in services
    assert sim.count_publishers("/lbr/iiwa/ee_pose") == 0
    # the forward controller's subscription is reliable: a best-effort publisher does not connect
    best_effort = graph.test_node.create_publisher(
        Float64MultiArray,
        "forward_position_controller/commands",
        QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
    )
    graph.spin_for(0.3)
    assert best_effort.get_subscription_count() == 0
    assert graph.command_pub.get_subscription_count() == 1
    # a command of the wrong length is refused, as the forward controller refuses it
    graph.active()
    q = graph.settled()
    graph.command_pub.publish(ros_io.float64_multi_array(q[:6]))
    graph.spin_for(0.3)
    np.testing.assert_array_equal(graph.measured(), q)
    assert graph.state() == "COMMANDING_ACTIVE"
    err = capfd.readouterr().err
    assert "forward command of 6 values ignored: 7 expected" in err
    assert "interface_profile=lbr_stack, period_s=0.005, auto_start_commanding=True, " in err
    assert "controller_update_rate_hz=100, joint_position_tau_s=0.04, ft_update_rate_hz=100" in err


def test_commands_move_the_robot_through_the_smoothing_at_100_hz(make_graph):
    """A forward command on /lbr/forward_position_controller/commands moves the robot; the joint
    states come at 100 Hz, on the grid, by the lbr names, with finite-difference velocities, and
    their positions are the servo's response (scipy's lsim of the 20 Hz, 0.7 second-order servo,
    reference ramping between samples) to the smoothed command ``1 - exp(-t / 0.04 s)`` from the
    controller update that took the command on."""
    graph = make_graph()
    graph.active()
    q_start = graph.settled()
    n_before = len(graph.joint_states)
    target = q_start + np.r_[0.02, -0.03, 0.015, 0.03, -0.02, 0.025, -0.03]
    started = time.monotonic()
    graph.command(target)
    assert graph.spin_until(lambda: np.max(np.abs(graph.measured() - target)) < 1e-6)
    elapsed = time.monotonic() - started
    states = graph.joint_states[n_before - 1 :]
    assert graph.state() == "COMMANDING_ACTIVE"
    assert all(list(m.name) == LBR_NAMES for m in states)
    stamps = np.array([stamp(m) for m in states])
    intervals = np.diff(stamps)
    assert np.all(intervals > 0) and np.all(intervals % UPDATE_NS == 0)
    skipped_updates = np.sum(intervals // UPDATE_NS - 1)
    assert skipped_updates <= graph.sim.pacer.skipped_ticks
    assert len(states) >= 0.8 * elapsed / (UPDATE_NS * 1e-9)
    positions = np.array([m.position for m in states])
    velocities = np.array([m.velocity for m in states])
    # velocity: the difference of the measured positions over the controller period
    contiguous = intervals == UPDATE_NS
    np.testing.assert_allclose(
        velocities[1:][contiguous],
        (np.diff(positions, axis=0) / (UPDATE_NS * 1e-9))[contiguous],
        atol=1e-9,
    )
    # the controller update that took the command: the last sample before the robot moved
    moved = np.flatnonzero(np.any(positions != q_start, axis=1))[0]
    t_ns = stamps[moved - 1 :] - stamps[moved - 1]
    period_ns = int(PERIOD_S * 1e9)
    t = np.arange(t_ns[-1] // period_ns + 1) * PERIOD_S
    smoothed = 1.0 - np.exp(-t / 0.04)  # the command sent at sample j, reached at sample j
    wn, zeta = 2 * np.pi * 20.0, 0.7
    _, response, _ = scipy.signal.lsim(
        ([wn**2], [1.0, 2 * zeta * wn, wn**2]), smoothed, t, interp=True
    )
    expected = q_start + np.outer(response[t_ns // period_ns], target - q_start)
    np.testing.assert_allclose(positions[moved - 1 :], expected, rtol=0, atol=1e-9)
    assert len(t_ns) > 30  # the smoothing and the servo took their time


def urdf_flange_jacobian(q_kuka, h=1e-6):
    """(6x7 Jacobian of lbr_link_ee, its rotation): central differences of the URDF's FK."""
    T = URDF.link_poses(q_kuka)["iiwa_link_ee"]
    jacobian = np.empty((6, 7))
    for i in range(7):
        dq = np.eye(7)[i] * h
        plus, minus = (URDF.link_poses(q_kuka + s * dq)["iiwa_link_ee"] for s in (1, -1))
        jacobian[:3, i] = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
        S = (plus[:3, :3] - minus[:3, :3]) / (2 * h) @ T[:3, :3].T
        jacobian[3:, i] = [S[2, 1], S[0, 2], S[1, 0]]
    return jacobian, T[:3, :3]


def test_the_wrench_comes_in_the_flange_frame_at_100_hz_from_the_joint_torques(make_graph):
    """With the robot pushed away from where the hand relaxed, the estimate on
    /lbr/force_torque_broadcaster/wrench in lbr_link_ee, 100 Hz, equals the stack's estimate of
    the published joint state (the URDF's Jacobian, numpy's damped SVD pseudo-inverse, the
    deadband in the base frame, rotated into the flange)."""
    graph = make_graph()
    graph.active()
    q_start = graph.settled()
    target = q_start + np.r_[0.04, 0.05, 0.0, -0.05, 0.0, 0.0, 0.0]  # 2-3 cm: the hand pushes
    graph.command(target)
    assert graph.spin_until(lambda: np.max(np.abs(graph.measured() - target)) < 1e-5)
    wrenches = graph.received["force_torque_broadcaster/wrench"]
    n = len(wrenches)
    started = time.monotonic()
    graph.spin_for(1.0)
    elapsed = time.monotonic() - started
    window = wrenches[n:]
    assert all(w.header.frame_id == "lbr_link_ee" for w in window)
    stamps = np.array([stamp(w) for w in window])
    assert np.all(np.diff(stamps) % UPDATE_NS == 0) and np.all(np.diff(stamps) > 0)
    assert len(window) >= 0.8 * elapsed / (UPDATE_NS * 1e-9)
    joint_states = {stamp(m): m for m in graph.joint_states}
    checked = 0
    for w in window[::10]:
        js = joint_states[stamp(w)]  # the same controller update
        J, R = urdf_flange_jacobian(np.array(js.position))
        U, s, Vt = np.linalg.svd(J, full_matrices=False)
        f = (Vt.T @ np.diag(s / (s**2 + 0.2**2)) @ U.T).T @ np.array(js.effort)
        f = np.sign(f) * np.maximum(np.abs(f) - DEFAULT_FT_THRESHOLDS, 0.0)
        expected = np.r_[R.T @ f[:3], R.T @ f[3:]]
        force, torque = w.wrench.force, w.wrench.torque
        got = [force.x, force.y, force.z, torque.x, torque.y, torque.z]
        np.testing.assert_allclose(got, expected, atol=1e-5)
        checked += 1
    assert checked >= 8
    assert (
        min(np.linalg.norm([w.wrench.force.x, w.wrench.force.y, w.wrench.force.z]) for w in window)
        > 1.0
    )


def test_a_guard_stop_holds_the_robot_until_the_restart_service(make_graph, capfd):
    graph = make_graph()
    graph.active()
    q_start = graph.settled()
    too_far = q_start + np.r_[0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0]  # smoothed, still too fast
    graph.command(too_far)
    assert graph.spin_until(lambda: graph.state() == "MONITORING_READY")
    stop = graph.fri_states[-1]
    assert stop["last_stop_reason"] == "measured_velocity_limit" and stop["safety_stops"] == "1"
    assert stop["last_stop_detail"].startswith("joint 4 (lbr_A4): measured ")
    q_held = graph.settled()
    assert 0.0 < abs(q_held[3] - q_start[3]) < 0.1  # stopped on the way
    graph.command(too_far)  # held by the forward controller; the session does not take it
    graph.spin_for(0.3)
    np.testing.assert_allclose(graph.measured(), q_held, atol=1e-9)

    response = graph.restart()
    assert response.success and "COMMANDING_WAIT" in response.message
    graph.active()
    graph.spin_for(0.3)
    np.testing.assert_allclose(graph.measured(), q_held, atol=1e-9)  # the old command is gone
    target = q_held + np.r_[0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0]
    graph.command(target)
    assert graph.spin_until(lambda: np.max(np.abs(graph.measured() - target)) < 1e-6)
    assert graph.state() == "COMMANDING_ACTIVE" and graph.fri_states[-1]["safety_stops"] == "1"
    assert graph.restart().message.startswith("already commanding")
    err = capfd.readouterr().err
    stops = [line for line in err.splitlines() if "FRI safety stop" in line]
    assert len(stops) == 1 and stops[0].startswith("[ERROR]")
    assert "FRI safety stop: measured_velocity_limit at period " in stops[0]
    assert stop["last_stop_detail"] in stops[0]
    assert "until /lbr/sim_bridge/restart restarts commanding" in stops[0]


def test_the_module_names_the_topics_it_tests():
    assert bridge_node.FORWARD_COMMAND_TOPIC == "forward_position_controller/commands"
    assert bridge_node.STACK_WRENCH_TOPIC == "force_torque_broadcaster/wrench"
    assert bridge_node.RESTART_SERVICE == "~/restart"
