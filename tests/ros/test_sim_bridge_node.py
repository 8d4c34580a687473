"""Launch-free tests of the sim_bridge node: real rclpy, private Context, an executor in a thread.

The fast streams (/joint_states, /iiwa/ee_pose, /iiwa/ee_wrench) are taken directly from deep
reliable queues (direct_take.take_all) so the test's executor only serves /iiwa/fri_state, the
ground truth and the service client.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.context import Context
from rclpy.parameter import Parameter
from ros_graph import ThreadSpunGraph, graph_fixture
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from urdf_oracle import URDF  # the URDF oracle (tests/data/iiwa14.urdf)

from iiwa_common import realtime, ros_io
from iiwa_common.kinematics import (
    JOINT_NAMES,
    KUKA_JOINT_SIGN,
    dh_from_kuka,
    geometric_jacobian,
    iiwa14_flange_model,
)
from sim_bridge import bridge_node
from sim_bridge.bridge_node import SimBridgeNode


class Graph(ThreadSpunGraph):
    """The sim node and a test node (command publisher, subscribers, service client), spun in a
    thread (:meth:`spin_once` only waits and takes the fast streams)."""

    namespace: str | None = None  # of the sim node and the test node (None: the root)

    def build(self, **overrides):
        self.joint_names = tuple(overrides.get("joint_names", JOINT_NAMES))
        self.fri_states: list[dict[str, str]] = []
        self.diagnostics: list[tuple[bytes, str, dict[str, str]]] = []  # (level, message, values)
        self.truths: list[dict] = []
        self.sim = self.add(
            SimBridgeNode(
                context=self.ctx,
                namespace=self.namespace,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
            )
        )
        node = self.test_node = self.add(
            rclpy.create_node("sim_test", context=self.ctx, namespace=self.namespace)
        )
        self.subscribe_streams(
            node,
            (
                (bridge_node.JOINT_STATE_TOPIC, JointState),
                (bridge_node.EE_POSE_TOPIC, PoseStamped),
                (bridge_node.EE_WRENCH_TOPIC, WrenchStamped),
                (bridge_node.COMMANDED_TOPIC, JointState),
            ),
        )
        node.create_subscription(
            DiagnosticArray,
            bridge_node.FRI_STATE_TOPIC,
            self._on_fri_state,
            ros_io.DIAGNOSTICS_QOS,
        )
        node.create_subscription(
            DiagnosticArray,
            bridge_node.DIAGNOSTICS_TOPIC,
            self._on_diagnostics,
            ros_io.DIAGNOSTICS_QOS,
        )
        self.command_pub = node.create_publisher(
            JointState, bridge_node.COMMAND_TOPIC, ros_io.RELIABLE_REALTIME_QOS
        )
        self.start_client = node.create_client(Trigger, bridge_node.START_SERVICE)
        self.start_spinning()
        assert self.spin_until(
            lambda: (
                self.command_pub.get_subscription_count() >= 1
                and all(s.get_publisher_count() >= 1 for s in self.streams.values())
            )
        )

    def _on_fri_state(self, msg: DiagnosticArray) -> None:
        status = msg.status[0]
        assert status.name == "fri"
        values = {kv.key: kv.value for kv in status.values}
        assert values["session_state"] == status.message
        self.fri_states.append(values)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        status = msg.status[0]
        assert status.name == "sim_bridge: FRI loop"
        self.diagnostics.append(
            (status.level, status.message, {kv.key: kv.value for kv in status.values})
        )

    def subscribe_ground_truth(self):
        self.test_node.create_subscription(
            String,
            bridge_node.GROUND_TRUTH_TOPIC,
            lambda m: self.truths.append(json.loads(m.data)),
            bridge_node.GROUND_TRUTH_QOS,
        )

    def state(self) -> str:
        return self.fri_states[-1]["session_state"] if self.fri_states else ""

    def measured_kuka(self) -> np.ndarray:
        self.take()
        return np.array(self.received[bridge_node.JOINT_STATE_TOPIC][-1].position)

    def command(self, q_kuka) -> None:
        self.command_pub.publish(ros_io.joint_state(self.joint_names, np.asarray(q_kuka), 0))

    def start_commanding(self):
        assert self.start_client.wait_for_service(timeout_sec=2.0)
        future = self.start_client.call_async(Trigger.Request())
        assert self.spin_until(future.done)
        return future.result()

    def activate(self) -> np.ndarray:
        """Wait for COMMANDING_WAIT (auto start), send the measured position; returns it (KUKA)."""
        assert self.spin_until(lambda: self.state() == "COMMANDING_WAIT")
        q = self.measured_kuka()
        n_before = len(self.fri_states)

        def active() -> bool:
            # any report since: a test thread held off the CPU may see the state only after the
            # session has already timed out again (nobody commands after this)
            return any(
                s["session_state"] == "COMMANDING_ACTIVE" for s in self.fri_states[n_before:]
            )

        assert self.spin_until(lambda: self.command(q) or active())
        return q


make_graph = graph_fixture(Graph)


def by_stamp(messages):
    return {ros_io.stamp_to_ns(m.header.stamp): m for m in messages}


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
    graph.spin_until(lambda: False, timeout_s=1.0)
    elapsed = time.monotonic() - started
    joint_states = graph.received[joint_topic]
    stamps = np.array([ros_io.stamp_to_ns(m.header.stamp) for m in joint_states])
    assert np.all(np.diff(stamps) > 0)
    # exactly periodic: every stamp on the grid; a gap only where the loop skipped ahead after a
    # stall of more than MAX_CATCH_UP_PERIODS (possible on a loaded machine, counted by the node)
    intervals = np.diff(stamps)
    period_ns = int(round(period_s * 1e9))
    assert np.all(intervals % period_ns == 0), intervals[intervals % period_ns != 0]
    assert np.sum(intervals // period_ns - 1) <= graph.sim.pacer.skipped_ticks
    # the published grid covers the second (less the periods skipped), and all of it arrived
    span_periods = (stamps[-1] - stamps[0]) // period_ns
    assert span_periods + graph.sim.pacer.skipped_ticks >= 0.8 * elapsed / period_s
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
        # the end effector is KUKA's flange: the URDF's iiwa_link_ee at the published angles
        np.testing.assert_allclose(
            ros_io.pose_to_matrix(pose.pose),
            URDF.link_poses(np.array(msg.position))["iiwa_link_ee"],
            atol=1e-9,
        )
        force = np.array([getattr(wrenches[stamp].wrench.force, axis) for axis in "xyz"])
        effort_dh = np.array(msg.effort) * KUKA_JOINT_SIGN
        jacobian = geometric_jacobian(q_dh, iiwa14_flange_model())[:3]
        np.testing.assert_allclose(effort_dh, jacobian.T @ force, atol=1e-9)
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
    assert graph.spin_until(
        lambda: np.max(np.abs(graph.measured_kuka() - q)) < 1e-4 or graph.command(q)
    )
    assert graph.state() == "COMMANDING_ACTIVE" and graph.fri_states[-1]["safety_stops"] == "0"

    jump = q + np.r_[0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0]
    graph.command(jump)
    assert graph.spin_until(lambda: graph.state() == "MONITORING_READY")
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
    assert graph.spin_until(lambda: graph.state() == "COMMANDING_WAIT")
    q_held = graph.measured_kuka()  # the client re-seeds from /joint_states
    assert graph.spin_until(lambda: graph.command(q_held) or graph.state() == "COMMANDING_ACTIVE")
    assert graph.start_commanding().message.startswith("already commanding")


def test_the_start_every_session_change_and_every_stop_are_logged_with_the_reason(
    make_graph, capfd
):
    graph = make_graph(period_s=0.005)
    q = graph.activate()
    too_fast = q + np.r_[0.0, 0.0, 0.0, 0.15, 0.0, 0.0, 0.0]  # 0.15 rad: 115 ms at v_max, no jump
    assert graph.spin_until(
        lambda: graph.command(too_fast) or graph.state() == "MONITORING_READY"
    )  # sent until taken: the command topic is best effort
    stop = graph.fri_states[-1]
    assert stop["last_stop_reason"] == "velocity_limit"
    err = ""

    def logged(text):
        nonlocal err
        err += capfd.readouterr().err
        return text in err

    assert graph.spin_until(lambda: logged("FRI safety stop"))
    lines = [line.split("[sim_bridge]: ", 1)[-1] for line in err.splitlines()]
    start = next(line for line in lines if line.startswith("sim_bridge started: "))
    assert "period_s=0.005, auto_start_commanding=True, command_timeout_periods=100, " in start
    assert ", mode=real time, scheduling=normal, " in start
    assert start.endswith(
        "scheduling=normal, publishes /iiwa/commanded_joint_states /iiwa/ee_pose "
        "/iiwa/ee_wrench /iiwa/fri_state /joint_states /sim_bridge/diagnostics "
        "/sim_bridge/ground_truth, "
        "subscribes /iiwa/joint_command"
    )
    sessions = [line for line in lines if line.startswith("FRI session: ")]
    assert sessions == [
        "FRI session: IDLE -> MONITORING_WAIT",
        "FRI session: MONITORING_WAIT -> MONITORING_READY",
        "FRI session: MONITORING_READY -> COMMANDING_WAIT",
        "FRI session: COMMANDING_WAIT -> COMMANDING_ACTIVE",
    ]
    (stop_line,) = [line for line in err.splitlines() if "FRI safety stop" in line]
    assert stop_line.startswith("[ERROR]")
    period = graph.sim.core.fri.history[-1].period_index
    assert (
        f"FRI safety stop: velocity_limit at period {period}: joint 4: 0.1500 rad in " in stop_line
    )
    assert "COMMANDING_ACTIVE -> MONITORING_READY" in stop_line
    assert stop["last_stop_detail"] in stop_line and "x v_max" in stop_line


def test_commands_in_any_joint_order_are_followed_and_a_missing_joint_stops(make_graph):
    """The command reader's fallback path (names not in the node's order), and its errors."""
    graph = make_graph(period_s=0.005)
    q = graph.activate() + np.r_[0.002, 0.0, 0.0, -0.002, 0.0, 0.0, 0.001]
    order = [6, 2, 0, 1, 5, 3, 4]
    shuffled = JointState(name=[JOINT_NAMES[i] for i in order], position=q[order].tolist())
    assert graph.spin_until(
        lambda: (
            graph.command_pub.publish(shuffled) or np.max(np.abs(graph.measured_kuka() - q)) < 1e-4
        )
    )
    assert graph.state() == "COMMANDING_ACTIVE"
    graph.command_pub.publish(JointState(name=list(JOINT_NAMES[:6]), position=q[:6].tolist()))
    assert graph.spin_until(lambda: graph.state() == "MONITORING_READY")
    assert graph.fri_states[-1]["last_stop_reason"] == "non_finite"


def test_ground_truth_reaches_a_late_subscriber(make_graph):
    graph = make_graph(period_s=0.01, seed=5, force_noise_std_n=0.2)
    graph.activate()
    time.sleep(0.2)
    graph.subscribe_ground_truth()  # after the node published it
    assert graph.spin_until(lambda: graph.truths)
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
    assert graph.spin_until(lambda: graph.state() == "MONITORING_READY")  # 50 ms without a command
    assert graph.fri_states[-1]["last_stop_reason"] == "command_timeout"


def test_lock_step_runs_one_period_per_answer_and_waits_for_it(make_graph):
    """lock_step_timeout_s > 0: while commanding, a period runs when the client has answered the
    sample before; unanswered, the robot waits (in real time 0.5 s would be 100 periods)."""
    period_ns = 5_000_000
    graph = make_graph(period_s=period_ns * 1e-9, lock_step_timeout_s=5.0)
    q = graph.activate()
    joint_states = graph.received[bridge_node.JOINT_STATE_TOPIC]
    graph.spin_for(0.3)  # what went out while the commands of the activation were answered
    unanswered = len(joint_states)
    graph.spin_for(0.5)
    assert len(joint_states) - unanswered <= 1
    before = len(joint_states)
    sent = [q + 1e-4 * np.arange(1, 8) * (i + 1) for i in range(20)]  # every joint, every answer
    for command in sent:
        n = len(joint_states)
        graph.command(command)
        assert graph.spin_until(lambda n=n: len(joint_states) > n, timeout_s=3.0)
    graph.spin_for(0.1)
    assert len(joint_states) == before + 20  # one period per answer, none more
    stamps = np.array([ros_io.stamp_to_ns(m.header.stamp) for m in joint_states[before - 1 :]])
    assert np.all(np.diff(stamps) == period_ns)  # on the grid, none skipped however long it took
    assert graph.state() == "COMMANDING_ACTIVE"
    # each sample reports the command the robot applied in the period before it, exactly
    commanded = by_stamp(graph.received[bridge_node.COMMANDED_TOPIC])
    for stamp, command in zip(stamps[1:], sent, strict=True):
        assert np.array_equal(commanded[stamp].position, command)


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
    assert graph.spin_until(lambda: len(graph.received[bridge_node.JOINT_STATE_TOPIC]) >= 20)
    assert graph.sim.loop_scheduling == "SCHED_OTHER (SCHED_FIFO 10 refused: refused for the test)"
    assert graph.sim.loop_timer_slack == "1 ns"


def test_a_failing_cycle_is_counted_and_reported_and_the_loop_goes_on(make_graph):
    graph = make_graph(period_s=0.005)
    sim = graph.sim
    take_command, failed = sim._take_command, []

    def take_command_once_failing():
        if not failed:
            failed.append(sim.pacer.tick)
            raise RuntimeError("the command reader broke")
        return take_command()

    sim._take_command = take_command_once_failing
    assert graph.spin_until(
        lambda: any(level == DiagnosticStatus.ERROR for level, *_ in graph.diagnostics)
    )
    _, message, values = next(d for d in graph.diagnostics if d[0] == DiagnosticStatus.ERROR)
    assert message == (
        "FRI loop: cycles failed since the last report: 1; "
        "last: RuntimeError: the command reader broke"
    )
    assert values["loop_errors"] == "1" and int(values["periods"]) > failed[0]
    # the loop went on: the next report is OK again, the samples after the failure came
    assert graph.spin_until(lambda: graph.diagnostics[-1][0] == DiagnosticStatus.OK)
    assert graph.diagnostics[-1][1] == "running" and sim.loop_errors == 1
    stamps = [
        ros_io.stamp_to_ns(m.header.stamp) for m in graph.received[bridge_node.JOINT_STATE_TOPIC]
    ]
    assert len(stamps) > failed[0] + 100


def test_diagnostics_keep_their_keys(make_graph):
    graph = make_graph(period_s=0.005)
    assert graph.spin_until(lambda: len(graph.diagnostics) >= 2)
    level, message, values = graph.diagnostics[-1]
    assert (level, message) == (DiagnosticStatus.OK, "running")
    timing = {"periods", "late_periods", "skipped_periods", "loop_cpu_share", "intervals"}
    timing |= {"period_error_over_budget", "loop_scheduling", "loop_timer_slack"}
    for name in ("period_error", "wake_latency", "cycle_time"):
        timing |= {f"{name}_p50_s", f"{name}_p99_s", f"{name}_max_s"}
    assert set(values) == timing | set(graph.sim.core.fri.counters)
    assert int(values["periods"]) >= 200 and 0.0 < float(values["loop_cpu_share"]) <= 1.0


class LbrGraph(Graph):
    namespace = "/lbr"


make_lbr_graph = graph_fixture(LbrGraph)


def test_in_the_lbr_namespace_with_its_joint_and_frame_names(make_lbr_graph):
    """``-r __ns:=/lbr -p joint_names:=[lbr_A1, ...] -p base_frame:=lbr_link_0``: every topic and
    the service under /lbr, joint states and commands by those names, poses in that frame."""
    names = [f"lbr_A{i + 1}" for i in range(7)]
    graph = make_lbr_graph(period_s=0.005, joint_names=names, base_frame="lbr_link_0")
    sim = graph.sim
    topics = {name for name, _ in sim.get_topic_names_and_types()}
    assert {"/lbr/joint_states", "/lbr/iiwa/joint_command", "/lbr/iiwa/ee_pose"} <= topics
    assert "/lbr/iiwa/start_commanding" in {name for name, _ in sim.get_service_names_and_types()}
    q = graph.activate()  # commands by the lbr names are taken
    joint_states = graph.received[bridge_node.JOINT_STATE_TOPIC]
    assert list(joint_states[-1].name) == names
    assert graph.received[bridge_node.EE_POSE_TOPIC][-1].header.frame_id == "lbr_link_0"
    target = q + 0.002
    n = len(joint_states)
    assert graph.spin_until(lambda: graph.command(target) or len(joint_states) > n + 200)
    np.testing.assert_allclose(graph.measured_kuka(), target, atol=1e-3)
    assert graph.state() == "COMMANDING_ACTIVE"
