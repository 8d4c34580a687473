"""Launch-free tests of the perturbation node: real rclpy, private Context, SingleThreadedExecutor.

A listener in the same context takes /teleop/ee_target and /perturbation/offset directly (reliable,
deep queues: every message counts); a fake robot publishes /iiwa/ee_pose (or /joint_states) for
the measured mode.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from rclpy.context import Context
from rclpy.parameter import Parameter
from ros_graph import InProcessGraph, graph_fixture
from sensor_msgs.msg import JointState
from urdf_oracle import URDF  # the URDF oracle (tests/data/iiwa14.urdf)

from iiwa_common import direct_take, ros_io
from stiffness_node import perturbation_node
from stiffness_node.perturbation import Phase
from stiffness_node.perturbation_node import PerturbationNode

RATE_HZ = 500.0
# 1 s of perturbation between 0.2 s of pre-roll and hold: ~700 ticks
SHORT = {
    "duration_s": 1.0,
    "fade_s": 0.2,
    "start_delay_s": 0.2,
    "hold_s": 0.2,
    "wait_for_subscribers": 1,
}
NOMINAL = {
    "clock_source": "monotonic",
    "nominal_source": "parameter",
    "nominal_position": [0.45, -0.1, 0.55],
    "nominal_orientation": [0.0, 1.0, 0.0, 0.0],
}
T_MEASURED = np.array(
    [[0.0, -1.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.2], [0.0, 0.0, 1.0, 0.7], [0.0, 0.0, 0.0, 1.0]]
)


class Graph(InProcessGraph):
    """The perturbation node, a listener of its two topics, a fake robot on /iiwa/ee_pose."""

    spin_step_s = 0.01
    spin_timeout_s = 10.0

    def build(
        self,
        measured_pose: bool = False,
        robot_rate_hz: float = 100.0,
        measured_joints: tuple[list[str], np.ndarray] | None = None,
        namespace: str | None = None,
        **overrides,
    ):
        """``measured_joints``: the fake robot publishes joint states (names, KUKA positions)."""
        self.targets: list[PoseStamped] = []
        self.offsets: list[Vector3Stamped] = []
        self.peer = self.add(rclpy.create_node("listener", context=self.ctx, namespace=namespace))
        qos = ros_io.realtime_qos("reliable", 5000)
        direct = direct_take.DirectTakeCallbackGroup()
        self.target_sub = self.peer.create_subscription(
            PoseStamped, perturbation_node.TARGET_TOPIC, print, qos, callback_group=direct
        )
        self.offset_sub = self.peer.create_subscription(
            Vector3Stamped, perturbation_node.OFFSET_TOPIC, print, qos, callback_group=direct
        )
        # the fake robot's samples: exactly periodic stamps, as sim_bridge's
        self.robot_stamps: list[int] = []
        if measured_pose or measured_joints is not None:
            if measured_joints is None:
                pub = self.peer.create_publisher(
                    PoseStamped, perturbation_node.MEASURED_POSE_TOPIC, 10
                )

                def sample(stamp_ns: int) -> PoseStamped:
                    return ros_io.pose_stamped(T_MEASURED, "iiwa_link_0", stamp_ns)
            else:
                pub = self.peer.create_publisher(
                    JointState, perturbation_node.JOINT_STATE_TOPIC, 10
                )
                names, q_kuka = measured_joints

                def sample(stamp_ns: int) -> JointState:
                    return ros_io.joint_state(names, q_kuka, stamp_ns)

            period_ns, t0_ns = int(1e9 / robot_rate_hz), self.peer.get_clock().now().nanoseconds

            def publish_robot_sample():
                self.robot_stamps.append(t0_ns + len(self.robot_stamps) * period_ns)
                pub.publish(sample(self.robot_stamps[-1]))

            self.robot_timer = self.peer.create_timer(1.0 / robot_rate_hz, publish_robot_sample)
        self.node = self.add(
            PerturbationNode(
                context=self.ctx,
                namespace=namespace,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
            )
        )

    def spin_once(self) -> None:
        super().spin_once()
        self.take()

    def settle(self, quiet_s: float = 0.3, timeout_s: float = 5.0) -> None:
        """Spin and take until no message came for ``quiet_s``."""
        deadline, count, quiet_since = time.monotonic() + timeout_s, -1, time.monotonic()
        while time.monotonic() < deadline and time.monotonic() - quiet_since < quiet_s:
            self.spin_once()
            if len(self.targets) + len(self.offsets) != count:
                count, quiet_since = len(self.targets) + len(self.offsets), time.monotonic()

    def take(self) -> None:
        self.targets += [m for m, _ in direct_take.take_all(self.target_sub)]
        self.offsets += [m for m, _ in direct_take.take_all(self.offset_sub)]


graph_factory = graph_fixture(Graph)


def positions(msgs: list[PoseStamped]) -> np.ndarray:
    return np.array([ros_io.pose_to_arrays(m.pose)[0] for m in msgs])


def vectors(msgs: list[Vector3Stamped]) -> np.ndarray:
    return np.array([[m.vector.x, m.vector.y, m.vector.z] for m in msgs])


def stamps(msgs) -> np.ndarray:
    return np.array([ros_io.stamp_to_ns(m.header.stamp) for m in msgs])


def test_publishes_nominal_plus_offset_at_its_rate_then_ends(graph_factory, capfd):
    g = graph_factory(**SHORT, **NOMINAL)
    assert g.spin_until(g.node.finished.is_set)
    g.settle()  # what is still in flight under load
    assert g.node.exit_code == 0 and g.node.perturbation_done.is_set()
    # it says what it does: the start line, what it waits for, each phase once, in order
    lines = [
        line.split("[perturbation]: ", 1)[1]
        for line in capfd.readouterr().err.splitlines()
        if "[perturbation]: " in line
    ]
    assert lines[0].startswith(
        "perturbation started: clock_source=monotonic, sample_rate_hz=500.0, "
        "nominal_source=parameter, measured_source=ee_pose, rms_m="
    )
    assert ", axes=xyz, scheduling=normal, publishes " in lines[0]
    assert lines[1:] == [
        "waiting for 1 subscription(s) on /teleop/ee_target and /perturbation/offset",
        "phase: pre-roll: holding the nominal pose",
        "phase: perturbing",
        "phase: holding the nominal pose after the perturbation",
        f"phase: done: {g.node.samples_published} perturbation samples published, "
        f"{g.node.samples_skipped} skipped, loop errors 0",
    ]
    schedule = g.node.schedule
    # every tick publishes both topics with one stamp
    assert len(g.targets) == len(g.offsets)
    np.testing.assert_array_equal(stamps(g.targets), stamps(g.offsets))
    assert {m.header.frame_id for m in g.targets + g.offsets} == {"iiwa_link_0"}
    # the rate: 1.4 s of ticks at 500 Hz, stamped with their scheduled times (late ticks caught up)
    # (the first ticks may go before the listener has matched the publisher: volatile, so lost)
    ticks = schedule.total_s * RATE_HZ
    received_span = (stamps(g.targets)[-1] - stamps(g.targets)[0]) / (1e9 / RATE_HZ) + 1
    assert 0.8 * ticks <= received_span <= ticks + 1
    assert len(g.targets) >= 0.99 * received_span  # nothing lost once matched
    # on the grid; a gap only where the loop skipped ahead after a stall (counted by the node)
    periods = np.diff(stamps(g.targets))
    period_ns = round(1e9 / RATE_HZ)
    assert np.all(periods % period_ns == 0)
    assert np.sum(periods // period_ns - 1) <= g.node.pacer.skipped_ticks
    # target = nominal + offset, nominal orientation
    nominal = np.array(NOMINAL["nominal_position"])
    np.testing.assert_allclose(positions(g.targets) - nominal, vectors(g.offsets), atol=1e-12)
    quaternions = np.array([ros_io.pose_to_arrays(m.pose)[1] for m in g.targets])
    np.testing.assert_allclose(
        np.abs(quaternions @ np.array(NOMINAL["nominal_orientation"])), 1.0, atol=1e-12
    )
    # the offsets are the signal's samples, in order; zeros before and after it
    published = vectors(g.offsets)
    row = {tuple(r): k for k, r in enumerate(schedule.offset_m) if np.any(r)}
    indices = np.array([row[tuple(r)] for r in published if np.any(r)])
    assert np.all(np.diff(indices) > 0)
    assert len(indices) >= len(schedule) - 2 - g.node.samples_skipped
    assert (
        len(indices) <= g.node.samples_published <= len(indices) + 2
    )  # the fade's end samples are 0
    assert g.node.samples_published + g.node.samples_skipped == len(schedule)
    first, last = np.flatnonzero(np.any(published, axis=1))[[0, -1]]
    assert first >= 0.9 * SHORT["start_delay_s"] * RATE_HZ
    assert len(published) - 1 - last >= 0.9 * SHORT["hold_s"] * RATE_HZ


def test_a_failing_tick_is_counted_reported_and_the_trial_goes_on_to_exit_code_1(graph_factory):
    g = graph_factory(**SHORT, **NOMINAL, diagnostics_rate_hz=10.0)
    reports = []
    g.peer.create_subscription(
        DiagnosticArray,
        perturbation_node.DIAGNOSTICS_TOPIC,
        lambda msg: reports.append(msg.status[0]),
        ros_io.DIAGNOSTICS_QOS,
    )
    node, publish_tick, failed = g.node, g.node._publish_tick, []

    def publish_tick_failing_once(elapsed_ns, stamp_ns):
        if not failed and elapsed_ns >= 0.5e9:
            failed.append(stamp_ns)
            raise RuntimeError("the publisher broke")
        publish_tick(elapsed_ns, stamp_ns)

    node._publish_tick = publish_tick_failing_once
    assert g.spin_until(node.finished.is_set)
    g.settle()
    assert node.loop_errors == 1 and node.exit_code == 1
    # the loop went on: the ticks after the failed one were published, the failed one is missing
    # (the next one is the tick after it, unless a stall of the loop made it skip ticks there)
    target_stamps = stamps(g.targets)
    assert failed[0] not in target_stamps and target_stamps[-1] > failed[0] + 0.5e9
    following = target_stamps[target_stamps > failed[0]][0]
    period_ns = round(1e9 / RATE_HZ)
    assert following - failed[0] == period_ns or node.pacer.skipped_ticks > 0, (
        following - failed[0],
        node.pacer.skipped_ticks,
    )
    assert g.spin_until(lambda: reports and reports[-1].level == DiagnosticStatus.ERROR)
    messages = [r.message for r in reports if r.level == DiagnosticStatus.ERROR]
    assert (
        "perturbation loop: cycles failed since the last report: 1; "
        "last: RuntimeError: the publisher broke"
    ) in messages


def test_measured_nominal_is_the_first_ee_pose(graph_factory):
    g = graph_factory(measured_pose=True, **SHORT)
    assert g.spin_until(g.node.finished.is_set)
    g.settle()
    assert g.node.exit_code == 0
    np.testing.assert_allclose(g.node.T_nominal, T_MEASURED, atol=1e-12)
    np.testing.assert_allclose(
        positions(g.targets) - vectors(g.offsets),
        np.tile(T_MEASURED[:3, 3], (len(g.targets), 1)),
        atol=1e-12,
    )
    T_first = ros_io.pose_to_matrix(g.targets[0].pose)
    np.testing.assert_allclose(T_first[:3, :3], T_MEASURED[:3, :3], atol=1e-12)


def test_from_the_lbr_stacks_joint_states_the_nominal_is_the_flange_and_the_robot_the_clock(
    graph_factory,
):
    """measured_source joint_states in /lbr: the nominal pose is KUKA's flange at the joint states
    (read by name, in any order; checked through the URDF), and each joint state is answered by
    one target on /lbr/teleop/ee_target, stamped a period after it."""
    names = [f"lbr_A{i}" for i in (3, 1, 7, 2, 5, 4, 6)]
    q_kuka = np.array([0.3, 0.7, -0.2, -1.1, 0.4, 1.0, -0.5])  # in the order of lbr_A1..A7
    order = [int(name[-1]) - 1 for name in names]
    g = graph_factory(
        measured_joints=(names, q_kuka[order]),
        robot_rate_hz=100.0,
        namespace="/lbr",
        **SHORT,
        sample_rate_hz=100.0,
        measured_source="joint_states",
        joint_names=[f"lbr_A{i}" for i in range(1, 8)],
        frame_id="lbr_link_0",
    )
    assert g.node.resolve_topic_name(perturbation_node.TARGET_TOPIC) == "/lbr/teleop/ee_target"
    assert g.spin_until(lambda: g.node.phase is Phase.HOLDING, timeout_s=15.0)
    g.take()
    np.testing.assert_allclose(
        g.node.T_nominal, URDF.link_poses(q_kuka)["iiwa_link_ee"], atol=1e-12
    )
    assert g.targets and all(m.header.frame_id == "lbr_link_0" for m in g.targets)
    target_stamps = stamps(g.targets)
    assert np.all(np.isin(target_stamps - round(1e9 / 100.0), g.robot_stamps))
    assert len(np.unique(target_stamps)) == len(target_stamps)


def test_joint_states_without_the_named_joints_are_no_nominal(graph_factory):
    g = graph_factory(
        measured_joints=([f"iiwa_joint_{i}" for i in range(1, 8)], np.zeros(7)),
        **SHORT,
        measured_source="joint_states",
        joint_names=[f"lbr_A{i}" for i in range(1, 8)],
        start_timeout_s=0.5,
    )
    assert g.spin_until(g.node.finished.is_set, timeout_s=5.0)
    assert g.node.exit_code == 1 and g.node.T_nominal is None


def test_no_measured_pose_ends_with_exit_code_1_and_publishes_nothing(graph_factory):
    g = graph_factory(**SHORT, start_timeout_s=0.3)
    assert g.spin_until(g.node.finished.is_set, timeout_s=5.0)
    assert g.node.exit_code == 1
    g.spin_until(lambda: False, timeout_s=0.1)
    assert g.targets == [] and g.offsets == []


def test_end_action_hold_keeps_publishing_the_nominal(graph_factory):
    g = graph_factory(**SHORT, **NOMINAL, end_action="hold")
    assert g.spin_until(g.node.perturbation_done.is_set)
    done_at = len(g.targets)
    assert g.spin_until(
        lambda: len(g.targets) > done_at + 0.4 * RATE_HZ, timeout_s=3.0
    )  # past the 0.2 s hold
    assert not g.node.finished.is_set()
    g.settle()
    # the newest 0.3 s of offsets: all published well after the perturbation ended (the flag is
    # set as its last sample is published, which may still be on its way when the test reads it)
    held = g.offsets[-int(0.3 * RATE_HZ) :]
    assert len(g.offsets) - len(held) >= done_at - 1
    np.testing.assert_array_equal(vectors(held), 0.0)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"cutoff_hz": 300.0}, "cutoff_hz"),
        ({"nominal_source": "guess"}, "nominal_source"),
        ({"cutoff_hz": "fast"}, "cutoff_hz"),
        ({"cutof_hz": 5.0}, "unknown parameters"),
    ],
)
def test_invalid_parameters_are_refused(overrides, match):
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(ValueError, match=match):
            PerturbationNode(
                context=ctx,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
            )
    finally:
        ctx.try_shutdown()


@pytest.mark.parametrize(
    "arguments, returncode, stderr",
    [
        (
            [
                "-p",
                "clock_source:=monotonic",
                "-p",
                "nominal_source:=parameter",
                "-p",
                "duration_s:=1",
                "-p",
                "fade_s:=0.2",
                "-p",
                "start_delay_s:=0",
                "-p",
                "hold_s:=0",
            ],
            0,
            "",
        ),
        (
            ["-p", "cutoff_hz:=300.0"],
            1,
            "invalid parameters: cutoff_hz=300.0 must be below the Nyquist",
        ),
    ],
)
def test_console_script_exits_after_the_trial_or_on_invalid_parameters(
    arguments, returncode, stderr
):
    executable = Path(sys.executable).parent / "perturbation"
    started = time.monotonic()
    completed = subprocess.run(
        [str(executable), "--ros-args", *arguments],
        env=dict(os.environ),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert completed.returncode == returncode, completed.stdout + completed.stderr
    assert stderr in completed.stderr
    if returncode == 0:
        assert time.monotonic() - started >= 1.0  # it ran the whole trial


def test_robot_clock_answers_each_robot_sample_with_its_stamp(graph_factory):
    """clock_source robot: one target per /iiwa/ee_pose sample, stamped with it, the signal indexed
    by the robot's sample times; the robot falling silent ends the trial with exit code 1."""
    g = graph_factory(measured_pose=True, robot_rate_hz=RATE_HZ, **SHORT, robot_timeout_s=0.3)
    assert g.spin_until(lambda: g.node.phase is Phase.HOLDING, timeout_s=15.0)
    g.take()
    # a sample's target and offset go out one after the other: the newest offset (or target) may
    # still be on its way
    n = min(len(g.targets), len(g.offsets))
    assert max(len(g.targets), len(g.offsets)) - n <= 1
    del g.targets[n:], g.offsets[n:]
    target_stamps = stamps(g.targets)
    np.testing.assert_array_equal(target_stamps, stamps(g.offsets))
    # each target is for the robot sample a period after the one it answers (robot_lead_periods 1)
    assert np.all(np.isin(target_stamps - round(1e9 / RATE_HZ), g.robot_stamps)) and np.all(
        np.diff(target_stamps) > 0
    )
    assert len(np.unique(target_stamps)) == len(target_stamps)  # each robot sample answered once
    # the offset of a target is the signal's sample at that robot time since the first answered one
    schedule = g.node.schedule
    elapsed = target_stamps - target_stamps[0]
    expected = np.array([schedule.offset(schedule.at(int(e))[1]) for e in elapsed])
    np.testing.assert_allclose(vectors(g.offsets), expected, atol=1e-15)
    assert g.node.samples_published + g.node.samples_skipped <= len(schedule)
    g.peer.destroy_timer(g.robot_timer)  # the robot stops: the trial ends, as a failure
    assert g.spin_until(g.node.finished.is_set, timeout_s=5.0)
    assert g.node.exit_code == 1
