"""Launch-free integration tests of the iiwa_ik node: real rclpy, private Context, one executor.

A fake robot node in the same executor publishes /joint_states (KUKA convention, shuffled joint
order) and follows every command perfectly; targets are published from the test thread.
"""

from __future__ import annotations

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped
from rclpy.context import Context
from rclpy.parameter import Parameter
from ros_graph import InProcessGraph, graph_fixture
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from urdf_oracle import URDF  # the URDF oracle (tests/data/iiwa14.urdf)

from iiwa_common import ros_io
from iiwa_common.kinematics import (
    FLANGE_OFFSET_M,
    JOINT_NAMES,
    dh_from_kuka,
    elbow_position,
    forward_kinematics,
    kuka_from_dh,
    pose_error,
)
from iiwa_common.throttled_log import ThrottledLog
from iiwa_ik_node import ik_node
from iiwa_ik_node.ik_node import IKNode

Q_HOME = np.array([0.1, 0.5, -0.1, -1.2, 0.1, 0.8, 0.2])  # DH
SHUFFLE = [3, 0, 6, 1, 5, 2, 4]
RELIABLE = {"qos_reliability": "reliable", "qos_depth": 100}
#: The fake robot follows in the test's executor, which shares the GIL with the node's loop: on a
#: loaded machine it reports a command late by far more than a robot's servo lag.
FAKE_ROBOT_LAG_S = 0.5


class Graph(InProcessGraph):
    """The IK node, a fake robot that follows its commands, and target/elbow publishers, all in
    the namespace ``namespace`` (None: the root)."""

    namespace: str | None = None

    def build(self, **overrides):
        overrides = {"follow_lag_s": FAKE_ROBOT_LAG_S, **overrides}
        self.joint_names = tuple(overrides.get("joint_names", JOINT_NAMES))
        self.ik = self.add(
            IKNode(
                context=self.ctx,
                namespace=self.namespace,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
            )
        )
        self.robot = self.add(
            rclpy.create_node("fake_robot", context=self.ctx, namespace=self.namespace)
        )
        qos = ros_io.realtime_qos(self.ik.config.qos_reliability, 100)
        self.target_pub = self.robot.create_publisher(PoseStamped, ik_node.TARGET_TOPIC, qos)
        self.elbow_pub = self.robot.create_publisher(PointStamped, ik_node.ELBOW_TARGET_TOPIC, qos)
        self.joint_pub = self.robot.create_publisher(JointState, ik_node.JOINT_STATE_TOPIC, qos)
        self.commands: list[tuple[int, np.ndarray]] = []  # (stamp_ns, q DH)
        self.commands_kuka: list[np.ndarray] = []  # the same, as published (KUKA convention)
        self.forward: list[np.ndarray] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.q_robot = Q_HOME.copy()
        self.robot_follows = True  # False: the robot is held (publishes a fixed joint state)
        self.after_joint_state = None  # called with the stamp of each joint state published
        self.published_states: list[np.ndarray] = []  # q DH of each joint state published
        # the position the robot reports it has applied, DH (None: it reports none)
        self.reported_reference: np.ndarray | None = None
        self.reference_pub = self.robot.create_publisher(JointState, ik_node.COMMANDED_TOPIC, qos)
        # a reader history deep enough for the whole test: a busy executor must not lose a command
        # (a lost one would look like a double step)
        command_qos = ros_io.realtime_qos(self.ik.config.qos_reliability, 20_000)
        self.robot.create_subscription(
            JointState, ik_node.COMMAND_TOPIC, self._on_command, command_qos
        )
        self.robot.create_subscription(
            Float64MultiArray,
            ik_node.FORWARD_COMMAND_TOPIC,
            lambda m: self.forward.append(np.array(m.data)),
            ros_io.RELIABLE_REALTIME_QOS,
        )
        self.robot.create_subscription(
            DiagnosticArray,
            ik_node.DIAGNOSTICS_TOPIC,
            self.diagnostics.append,
            ros_io.DIAGNOSTICS_QOS,
        )
        self.robot.create_timer(0.01, self._publish_joint_state)
        assert self.spin_until(
            lambda: (
                self.target_pub.get_subscription_count() >= 1
                and self.robot.count_publishers(ik_node.COMMAND_TOPIC) >= 1
            )
        )

    def _on_command(self, msg: JointState) -> None:
        q_kuka = ros_io.joint_positions(msg, self.joint_names)
        self.commands_kuka.append(q_kuka)
        q = dh_from_kuka(q_kuka)
        self.commands.append((ros_io.stamp_to_ns(msg.header.stamp), q))
        if self.robot_follows:
            self.q_robot = q

    def _publish_joint_state(self) -> None:
        q_kuka = kuka_from_dh(self.q_robot)
        msg = JointState(
            name=[self.joint_names[i] for i in SHUFFLE], position=list(q_kuka[SHUFFLE])
        )
        stamp_ns = self.now_ns()
        msg.header.stamp = ros_io.ns_to_stamp(stamp_ns)
        if self.reported_reference is not None:  # first, as the simulator does
            self.reference_pub.publish(
                ros_io.joint_state(
                    self.joint_names, kuka_from_dh(self.reported_reference), stamp_ns
                )
            )
        self.joint_pub.publish(msg)
        self.published_states.append(self.q_robot.copy())
        if self.after_joint_state is not None:
            self.after_joint_state(stamp_ns)

    def now_ns(self) -> int:
        return self.robot.get_clock().now().nanoseconds

    def send(
        self, T, stamp_ns: int | None = None, frame_id: str = "iiwa_link_0", quaternion=None
    ) -> int:
        stamp_ns = self.now_ns() if stamp_ns is None else stamp_ns
        msg = ros_io.pose_stamped(T, frame_id, stamp_ns)
        if quaternion is not None:
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = (float(v) for v in quaternion)
        self.target_pub.publish(msg)
        return stamp_ns

    def send_elbow(self, point) -> None:
        msg = PointStamped()
        msg.header.frame_id = "iiwa_link_0"
        msg.header.stamp = ros_io.ns_to_stamp(self.now_ns())
        msg.point.x, msg.point.y, msg.point.z = (float(v) for v in point)
        self.elbow_pub.publish(msg)

    def stamps(self) -> set[int]:
        return {stamp for stamp, _ in self.commands}


make_graph = graph_fixture(Graph)


def home_pose(model, offset=(0.0, 0.0, 0.0)):
    T = forward_kinematics(Q_HOME, model)
    T[:3, 3] += offset
    return T


def test_stream_of_targets_yields_commands_whose_fk_matches(make_graph):
    graph = make_graph(**RELIABLE)
    model = graph.ik.config.model
    sent = {}
    for k in range(60):  # 0.2 mm steps at ~200 Hz (4 cm/s): well within the velocity limits
        T = home_pose(model, (0.0, 0.0002 * k, 0.0))
        sent[graph.send(T)] = T
        graph.spin_for(0.005)
    assert graph.spin_until(lambda: max(sent) in graph.stamps())
    # between targets the node keeps stepping toward the solution at its period, same stamp:
    # the last command of each stamp is where the arm settled for that target
    settled = {stamp: q for stamp, q in graph.commands if stamp in sent}
    assert len(settled) >= 0.9 * len(sent)
    errors = np.array(
        [pose_error(forward_kinematics(q, model), sent[stamp]) for stamp, q in settled.items()]
    )
    assert np.all(errors[:, 0] < 1e-4) and np.all(errors[:, 1] < 1e-3), (
        graph.ik.core.counters,
        graph.ik.core.last_error,
    )
    # the published angles are KUKA's and the targets poses of KUKA's flange: read through the
    # iiwa 14 URDF, iiwa_link_ee is on the target
    last_stamp, _ = graph.commands[-1]
    flange = URDF.link_poses(graph.commands_kuka[-1])["iiwa_link_ee"]
    position_error, rotation_error = pose_error(flange, sent[last_stamp])
    assert position_error < 1e-4 and rotation_error < 1e-3


def test_joint_state_trigger_answers_each_robot_state_once(make_graph):
    """command_trigger joint_state: one command per joint state (the fake robot's 100 Hz), none
    between, when three targets come per state; the FK of the commands follows the targets."""
    graph = make_graph(**RELIABLE, command_trigger="joint_state")
    model = graph.ik.config.model
    joint_states = []
    graph.robot.create_subscription(
        JointState,
        ik_node.JOINT_STATE_TOPIC,
        joint_states.append,
        ros_io.realtime_qos("reliable", 100),
    )
    sent = {}

    # 0.03 mm steps, three per robot state: 9 mm/s, within what the rate limit lets the answers
    # of a 100 Hz robot follow (about 17 mm/s with a 1 ms command period)
    def send_three_targets(state_stamp_ns):
        for _ in range(3):
            T = home_pose(model, (0.00003 * len(sent), 0.0, 0.0))
            sent[graph.send(T)] = T

    graph.after_joint_state = send_three_targets
    assert graph.spin_until(lambda: len(sent) >= 90)
    graph.after_joint_state = None
    graph.spin_for(0.1)
    states, commands = len(joint_states), len(graph.commands)
    assert 0.5 * states <= commands <= states + 1  # at most one answer per state
    # targets were superseded, not answered one by one (that gives ~all)
    assert commands <= 0.85 * len(sent)
    last_stamp, q = graph.commands[-1]
    assert pose_error(forward_kinematics(q, model), sent[last_stamp])[0] < 1e-4


def test_joint_state_trigger_solves_the_next_states_target_before_that_state(make_graph):
    """A robot-clocked target source (one target per joint state, for the next state, as the
    perturbation sends them): each state is answered with the target due at it, solved ahead, so
    answering costs no solve."""
    graph = make_graph(**RELIABLE, command_trigger="joint_state")
    model = graph.ik.config.model
    sent = {}

    def send_next_target(
        state_stamp_ns,
    ):  # half a robot period (10 ms) ahead: due at the next state
        T = home_pose(model, (0.0001 * len(sent), 0.0, 0.0))
        sent[graph.send(T, stamp_ns=state_stamp_ns + 5_000_000)] = T

    graph.after_joint_state = send_next_target
    graph.spin_for(1.5)
    graph.after_joint_state = None
    answered = [(stamp, q) for stamp, q in graph.commands if stamp in sent]
    assert len(answered) >= 0.8 * len(graph.commands) and len(answered) > 40
    counters = graph.ik.core.counters
    assert counters["steps_solved_ahead"] >= 0.8 * len(answered), counters
    stamp, q = answered[-1]
    assert pose_error(forward_kinematics(q, model), sent[stamp])[0] < 1e-4


def test_elbow_target_is_honoured(make_graph):
    graph = make_graph(weight_elbow=1.0, **RELIABLE)
    model = graph.ik.config.model
    T = home_pose(model)
    elbow_home = elbow_position(Q_HOME, model)
    elbow_target = elbow_home + np.array([0.0, 0.1, 0.0])

    def moved():
        graph.send_elbow(elbow_target)
        graph.send(T)
        return bool(graph.commands) and np.linalg.norm(
            elbow_position(graph.commands[-1][1], model) - elbow_target
        ) < 0.5 * np.linalg.norm(elbow_home - elbow_target)

    # the elbow goes by a step per answered target (about 480 here; 2-4 s on an idle machine): a
    # loaded machine answers fewer per second, so the waits are long and end on the condition
    assert graph.spin_until(moved, timeout_s=60.0), len(graph.commands)
    q_before = graph.commands[-1][1]

    steps = []

    def still():  # every target is answered, so wait until the answers stop moving
        nonlocal q_before
        graph.send_elbow(elbow_target)
        graph.send(T)
        graph.spin_for(0.02)
        steps.append(np.max(np.abs(graph.commands[-1][1] - q_before)))
        q_before = graph.commands[-1][1]
        return steps[-1] < 1e-6

    assert graph.spin_until(still, timeout_s=60.0), (len(steps), steps[-5:])
    q = graph.commands[-1][1]
    assert np.linalg.norm(elbow_position(q, model) - elbow_target) < 0.5 * np.linalg.norm(
        elbow_home - elbow_target
    )
    position_error, rotation_error = pose_error(forward_kinematics(q, model), T)
    assert position_error < 1e-4 and rotation_error < 1e-3


BAD_INPUTS = {
    "nan_position": dict(offset=(np.nan, 0.0, 0.0)),
    "inf_position": dict(offset=(0.0, np.inf, 0.0)),
    "nan_quaternion": dict(quaternion=(np.nan, 0.0, 0.0, 1.0)),
    "zero_quaternion": dict(quaternion=(0.0, 0.0, 0.0, 0.0)),
    "wrong_frame": dict(frame_id="world"),
    "future_stamp": dict(future_s=10.0),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_rejected_and_the_next_good_one_served(make_graph, case):
    graph = make_graph(diagnostics_rate_hz=10.0)
    model = graph.ik.config.model
    bad = BAD_INPUTS[case]
    good_stamp = graph.send(home_pose(model))
    assert graph.spin_until(lambda: good_stamp in graph.stamps())
    bad_stamp = graph.now_ns() + int(bad.get("future_s", 0.0) * 1e9)
    rejected_before = graph.ik.core.counters["inputs_rejected"]

    def rejected():
        graph.send(
            home_pose(model, bad.get("offset", (0.0, 0.0, 0.0))),
            stamp_ns=bad_stamp,
            frame_id=bad.get("frame_id", "iiwa_link_0"),
            quaternion=bad.get("quaternion"),
        )
        return graph.ik.core.counters["inputs_rejected"] > rejected_before

    assert graph.spin_until(rejected)
    next_stamp = graph.send(home_pose(model, (0.0, 0.002, 0.0)))
    assert graph.spin_until(lambda: next_stamp in graph.stamps())
    assert bad_stamp not in graph.stamps()
    assert all(np.all(np.isfinite(q)) for _, q in graph.commands)

    def reported():
        values = {kv.key: kv.value for d in graph.diagnostics[-1:] for kv in d.status[0].values}
        return int(values.get("inputs_rejected", 0)) >= 1

    assert graph.spin_until(reported, timeout_s=2.0)


def test_a_30_cm_jump_is_followed_within_the_velocity_limits(make_graph):
    graph = make_graph(**RELIABLE)
    config = graph.ik.config
    T = home_pose(config.model)
    stamp = graph.send(T)
    assert graph.spin_until(lambda: stamp in graph.stamps())
    n_before = len(graph.commands)
    T_jump = home_pose(config.model, (0.0, 0.3, 0.0))

    def arrived():
        graph.send(T_jump)  # a teleop stream keeps the target fresh
        return (
            pose_error(forward_kinematics(graph.commands[-1][1], config.model), T_jump)[0] < 1e-4
        )

    assert graph.spin_until(arrived, timeout_s=10.0)
    q = np.array([q for _, q in graph.commands[n_before - 1 :]])
    assert len(q) > 100  # the jump took many rate-limited steps
    # dt between commands is capped at the period, so no step may exceed v_max * scale * period
    # from the previous command, or, after a re-seed, from a joint state the robot published
    ratios = np.max(np.abs(np.diff(q, axis=0)) / config.max_step_rad, axis=1)
    over = np.flatnonzero(ratios > 1.0 + 1e-6)
    states = np.array(graph.published_states)
    from_states = [
        np.min(np.max(np.abs(states - q[i + 1]) / config.max_step_rad, axis=1)) for i in over
    ]
    reseeds = graph.ik.core.counters["reseeds"]
    assert len(over) <= reseeds and all(r <= 1.0 + 1e-6 for r in from_states), (
        f"steps {over.tolist()} of {len(ratios)} over the bound ({ratios[over].tolist()} x), "
        f"from the nearest joint state {from_states} x; re-seeds: {reseeds}"
    )
    assert graph.ik.core.counters["rate_limited_steps"] > 100
    assert all(np.all(q >= config.model.q_min) and np.all(q <= config.model.q_max) for q in q)


def test_stale_target_holds_the_last_command(make_graph):
    # long enough for a loaded machine to start commanding; far shorter than the 30 cm move (> 1 s)
    graph = make_graph(stale_timeout_s=0.3, **RELIABLE)
    T_far = home_pose(graph.ik.config.model, (0.0, 0.3, 0.0))
    graph.send(T_far)
    assert graph.spin_until(lambda: len(graph.commands) > 5)
    graph.spin_for(0.5)  # the target went stale while the arm was still on its way
    n_held = len(graph.commands)
    graph.spin_for(0.3)
    assert len(graph.commands) == n_held and graph.ik.core.status.name == "HOLDING_STALE"
    # it stopped on the way, well before the 30 cm target
    model = graph.ik.config.model
    assert pose_error(forward_kinematics(graph.commands[-1][1], model), T_far)[0] > 0.05


def test_joint_state_trigger_holds_a_stale_target_by_answering_with_the_last_command(make_graph):
    """Answering every robot cycle (FRI style), the node keeps answering while the target is
    stale: the robot stands at the last command instead of stopping on its command timeout."""
    graph = make_graph(stale_timeout_s=0.3, command_trigger="joint_state", **RELIABLE)
    T_far = home_pose(graph.ik.config.model, (0.0, 0.3, 0.0))
    graph.send(T_far)
    assert graph.spin_until(lambda: len(graph.commands) > 5)
    graph.spin_for(0.5)  # the target went stale while the arm was still on its way
    assert graph.ik.core.status.name == "HOLDING_STALE"
    n_held, q_held = len(graph.commands), graph.commands[-1][1]
    graph.spin_for(0.5)  # 50 joint states of the fake robot
    held = [q for _, q in graph.commands[n_held:]]
    assert len(held) >= 10, "the node stopped answering the robot"
    assert all(np.array_equal(q, q_held) for q in held)
    # it stopped on the way, well before the 30 cm target
    model = graph.ik.config.model
    assert pose_error(forward_kinematics(q_held, model), T_far)[0] > 0.05


def test_a_held_robot_at_the_target_is_not_left_after_a_reseed(make_graph):
    """The robot is held (a fixed joint state) while a far target streams, then the target is
    the robot's own pose: after the next re-seed the command stays on the robot, no cycle of
    drift and re-seed."""
    graph = make_graph()
    model = graph.ik.config.model
    graph.robot_follows = False
    T_far = forward_kinematics(Q_HOME + np.array([0.8, 0.0, 0.8, 0.0, 0.0, 0.0, 0.0]), model)
    T_home = forward_kinematics(Q_HOME, model)
    target = [T_far]
    graph.after_joint_state = lambda _: graph.send(target[0])  # streamed at 100 Hz
    assert graph.spin_until(lambda: graph.ik.core.counters["reseeds"] >= 1, timeout_s=10.0)
    graph.spin_for(0.5)
    target[0] = T_home
    graph.spin_for(1.0)
    reseeds, n_commands = graph.ik.core.counters["reseeds"], len(graph.commands)
    graph.spin_for(2.0)
    graph.after_joint_state = None
    assert len(graph.commands) > n_commands  # still answering the streamed targets
    assert graph.ik.core.counters["reseeds"] == reseeds, "drifted off the robot again"
    assert all(np.max(np.abs(q - Q_HOME)) < 1e-6 for _, q in graph.commands[n_commands:])


class LogRecorder:
    """A logger for the node's ThrottledLog: keeps every line it is given."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, text: str) -> None:
        self.lines.append(("info", text))

    def warning(self, text: str) -> None:
        self.lines.append(("warning", text))

    def error(self, text: str) -> None:
        self.lines.append(("error", text))

    def texts(self) -> str:
        return "\n".join(text for _, text in self.lines)


def test_each_change_of_state_is_logged_once(make_graph):
    """Tracking, diverged (the robot held), re-seeded, holding a stale target: one line each."""
    graph = make_graph(stale_timeout_s=0.3)
    model = graph.ik.config.model
    recorder = LogRecorder()
    graph.ik.loop_log = ThrottledLog(recorder)
    target = [home_pose(model)]
    graph.after_joint_state = lambda _: graph.send(target[0])
    assert graph.spin_until(lambda: "state: tracking" in recorder.texts())
    graph.robot_follows = False
    target[0] = home_pose(model, (0.0, 0.3, 0.0))
    assert graph.spin_until(lambda: "re-seeded" in recorder.texts(), timeout_s=10.0)
    graph.after_joint_state = None
    assert graph.spin_until(lambda: "state: target stale" in recorder.texts())
    texts = recorder.texts()
    assert "state: robot not at the command" in texts
    assert "tracking, from the measured joints" in texts  # the start, and after the re-seed
    severity = {text: level for level, text in recorder.lines}
    assert severity["state: tracking, from the measured joints"] == "info"
    assert any(level == "warning" and "re-seeded" in text for level, text in recorder.lines)
    n_lines = len(recorder.lines)
    graph.spin_for(0.5)  # holding: no change, no line
    assert len(recorder.lines) == n_lines, recorder.lines[n_lines:]
    assert len(recorder.lines) < 20, recorder.lines  # one per change (and throttled)


def test_parameter_overrides_and_runtime_changes(make_graph):
    graph = make_graph(method="nr", command_period_s=0.002, tool_length_m=0.05, frame_id="world")
    node = graph.ik
    assert node.config.method == "nr" and node.config.command_period_s == 0.002
    # the tool is past KUKA's flange, itself past the thesis's frame 7
    assert node.config.model.tool_length_m == pytest.approx(FLANGE_OFFSET_M + 0.05, abs=1e-15)
    assert node.get_parameter("frame_id").value == "world"
    refused = node.set_parameters([Parameter("velocity_limit_scale", value=2.0)])[0]
    assert not refused.successful and "velocity_limit_scale" in refused.reason
    assert not node.set_parameters([Parameter("qos_depth", value=5)])[0].successful  # read-only
    assert node.set_parameters([Parameter("method", value="bfgs")])[0].successful
    assert node.config.method == "bfgs" and node.get_parameter("method").value == "bfgs"
    stamp = graph.send(home_pose(node.config.model), frame_id="world")
    assert graph.spin_until(lambda: stamp in graph.stamps())


def test_invalid_override_refuses_to_start():
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(ValueError, match="method"):
            IKNode(context=ctx, parameter_overrides=[Parameter("method", value="gauss")])
    finally:
        ctx.try_shutdown()


def test_a_misspelt_parameter_refuses_to_start():
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(ValueError, match="unknown parameters"):
            IKNode(context=ctx, parameter_overrides=[Parameter("velocity_limit_scal", value=0.1)])
    finally:
        ctx.try_shutdown()


def test_integers_are_accepted_for_float_parameters(make_graph):
    graph = make_graph(velocity_limit_scale=1, stale_timeout_s=1)
    node = graph.ik
    assert node.config.velocity_limit_scale == 1.0 and isinstance(
        node.config.velocity_limit_scale, float
    )
    assert node.set_parameters([Parameter("reseed_threshold_rad", value=1)])[0].successful
    assert node.config.reseed_threshold_rad == 1.0
    assert not node.set_parameters([Parameter("max_iterations", value=2.5)])[0].successful


def test_float64_multi_array_matches_the_joint_state(make_graph):
    graph = make_graph(publish_forward_commands=True, **RELIABLE)
    assert graph.spin_until(
        lambda: graph.robot.count_publishers(ik_node.FORWARD_COMMAND_TOPIC) >= 1
    )
    graph.spin_for(0.2)  # let the reliable forward subscription match
    T_far = home_pose(graph.ik.config.model, (0.0, 0.05, 0.0))

    def enough():
        graph.send(T_far)
        return len(graph.forward) >= 30

    assert graph.spin_until(enough)
    counts = (0, 0)

    def quiet():  # no target any more: the node holds once stale; then both streams are complete
        nonlocal counts
        graph.spin_for(0.1)
        done = counts == (len(graph.forward), len(graph.commands))
        counts = (len(graph.forward), len(graph.commands))
        return done

    assert graph.spin_until(quiet)
    # Published together; the forward publisher (reliable, keep last 1) may skip samples under
    # load, so its stream must be an ordered subsequence of the JointState stream, ending at the
    # same command.
    published = iter([q.tobytes() for _, q in graph.commands])
    assert all(dh_from_kuka(f).tobytes() in published for f in graph.forward)
    np.testing.assert_array_equal(dh_from_kuka(graph.forward[-1]), graph.commands[-1][1])


def test_solver_exception_is_caught_and_serving_continues(make_graph):
    graph = make_graph(**RELIABLE)
    core = graph.ik.core
    real_solve = core._solve

    def broken(*args):
        raise RuntimeError("boom")

    core._solve = broken
    stamp = graph.send(home_pose(graph.ik.config.model))
    assert graph.spin_until(lambda: core.counters["solver_errors"] >= 1)
    assert stamp not in graph.stamps()
    core._solve = real_solve
    stamp = graph.send(home_pose(graph.ik.config.model, (0.0, 0.001, 0.0)))
    assert graph.spin_until(lambda: stamp in graph.stamps())


def test_a_failing_cycle_is_counted_reported_and_serving_continues(make_graph):
    graph = make_graph(diagnostics_rate_hz=10.0, **RELIABLE)
    node = graph.ik
    command, failed = node._command, []

    def command_failing_once(*args, **kwargs):
        if not failed:
            failed.append(True)
            raise RuntimeError("the publisher broke")
        return command(*args, **kwargs)

    node._command = command_failing_once
    assert graph.spin_until(lambda: failed)
    stamp = graph.send(home_pose(node.config.model, (0.0, 0.001, 0.0)))
    assert graph.spin_until(lambda: stamp in graph.stamps())  # it went on

    def status(msg):
        return (
            msg.status[0].level,
            msg.status[0].message,
            {kv.key: kv.value for kv in msg.status[0].values},
        )

    assert graph.spin_until(
        lambda: any(status(d)[0] == DiagnosticStatus.ERROR for d in graph.diagnostics)
    )
    level, message, values = next(
        status(d) for d in graph.diagnostics if status(d)[0] == DiagnosticStatus.ERROR
    )
    assert message == (
        "command loop: cycles failed since the last report: 1; "
        "last: RuntimeError: the publisher broke"
    )
    assert values["loop_errors"] == "1" and node.loop_errors == 1
    assert graph.spin_until(lambda: status(graph.diagnostics[-1])[0] != DiagnosticStatus.ERROR)


def test_destroy_node_stops_the_command_loop(make_graph):
    graph = make_graph()
    thread = graph.ik._loop_thread
    assert thread.is_alive()
    graph.close()
    assert not thread.is_alive()


def test_commands_stay_within_the_guard_of_the_position_the_robot_reports(make_graph):
    """A robot that reports it still holds its start position (its applied commands lag): every
    command stays within one period's guard step (``v_max * command_period_s``) of it; when the
    reports stop (and age out), the node goes on to the target."""
    graph = make_graph()
    model, period_s = graph.ik.config.model, graph.ik.config.command_period_s
    graph.reported_reference = Q_HOME.copy()
    target = home_pose(model, (0.05, 0.0, 0.0))
    graph.after_joint_state = lambda _: graph.send(target)  # streamed at 100 Hz
    assert graph.spin_until(lambda: len(graph.commands) > 50)
    graph.spin_for(0.2)
    reach = model.v_max * period_s
    held = np.array([q for _, q in graph.commands])
    assert np.all(np.abs(held - Q_HOME) <= reach + 1e-12)
    assert np.max(np.abs(held - Q_HOME) / reach) > 0.9  # it went to the edge of the guard
    graph.reported_reference = None
    # on its way again (as fast as the node answers the stream: a loaded machine answers less)
    assert graph.spin_until(
        lambda: np.max(np.abs(graph.commands[-1][1] - Q_HOME) / reach) > 10, timeout_s=20.0
    )
    graph.after_joint_state = None


class LbrGraph(Graph):
    """The graph in lbr_fri_ros2_stack's namespace."""

    namespace = "/lbr"


make_lbr_graph = graph_fixture(LbrGraph)
LBR_JOINT_NAMES = [f"lbr_A{i + 1}" for i in range(7)]


def test_in_the_lbr_namespace_with_its_joint_names_the_node_serves_the_stacks_topics(
    make_lbr_graph,
):
    """``-r __ns:=/lbr -p joint_names:=[lbr_A1, ...] -p frame_id:=lbr_link_0``: joint states on
    /lbr/joint_states are read by those names, targets come on /lbr/teleop/ee_target, commands go
    to /lbr/iiwa/joint_command and /lbr/forward_position_controller/commands in that order, and
    put lbr_link_ee on the target (read through the URDF)."""
    graph = make_lbr_graph(
        joint_names=LBR_JOINT_NAMES,
        frame_id="lbr_link_0",
        publish_forward_commands=True,
        **RELIABLE,
    )
    node = graph.ik
    topics = {name for name, _ in node.get_topic_names_and_types()}
    assert {
        "/lbr/joint_states",
        "/lbr/teleop/ee_target",
        "/lbr/iiwa/joint_command",
        "/lbr/forward_position_controller/commands",
    } <= topics
    assert graph.spin_until(
        lambda: graph.robot.count_publishers(ik_node.FORWARD_COMMAND_TOPIC) >= 1
    )
    graph.spin_for(0.2)  # let the reliable forward subscription match
    model = node.config.model
    target = home_pose(model, (0.0, 0.03, 0.0))
    graph.after_joint_state = lambda _: graph.send(target, frame_id="lbr_link_0")
    assert graph.spin_until(lambda: len(graph.forward) >= 30)
    graph.after_joint_state = None
    assert node.core.counters["inputs_rejected"] == 0  # no joint state or target refused
    # the commands (read by the fake robot by the lbr names) go toward the target from home
    assert (
        pose_error(forward_kinematics(graph.commands[-1][1], model), target)[0]
        < pose_error(forward_kinematics(Q_HOME, model), target)[0]
    )
    # the forward commands are the same positions, in the order of joint_names (the joint command
    # of the newest one may still be on its way: the two topics are taken in either order)
    newest = graph.forward[-1].tobytes()
    assert graph.spin_until(lambda: newest in {q.tobytes() for q in graph.commands_kuka})
    # streamed on, the commands put the flange on the target: the URDF's iiwa_link_ee is the
    # stack's lbr_link_ee (the same iiwa 14 with another prefix)

    def flange_error() -> float:
        return pose_error(URDF.link_poses(graph.forward[-1])["iiwa_link_ee"], target)[0]

    graph.after_joint_state = lambda _: graph.send(target, frame_id="lbr_link_0")
    assert graph.spin_until(lambda: flange_error() < 1e-5, timeout_s=10.0), flange_error()
    graph.after_joint_state = None


@pytest.mark.parametrize(
    "joint_names",
    [LBR_JOINT_NAMES[:6], [*LBR_JOINT_NAMES[:6], "lbr_A1"], [*LBR_JOINT_NAMES[:6], ""]],
)
def test_joint_names_must_be_seven_distinct_names(joint_names):
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(ValueError, match="joint_names"):
            IKNode(context=ctx, parameter_overrides=[Parameter("joint_names", value=joint_names)])
    finally:
        ctx.try_shutdown()
