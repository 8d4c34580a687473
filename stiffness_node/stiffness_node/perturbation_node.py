"""The ``perturbation`` node: nominal pose + band-limited random offset at the FRI rate, one trial.

Publishes ``/teleop/ee_target`` (geometry_msgs/PoseStamped: nominal pose + offset, nominal
orientation) and ``/perturbation/offset`` (geometry_msgs/Vector3Stamped: the offset alone [m],
base frame) with the same stamp (the sample's scheduled time on the node clock), both reliable
keep-last ``qos_depth``; and ``/perturbation/diagnostics`` (diagnostic_msgs/DiagnosticArray:
phase, elapsed and remaining time, samples published and skipped) at ``diagnostics_rate_hz``.
With ``nominal_source='measured'`` it first takes the nominal pose from the first measured robot
sample: ``/iiwa/ee_pose`` (geometry_msgs/PoseStamped), or with ``measured_source='joint_states'``
``/joint_states`` (sensor_msgs/JointState, KUKA convention, by ``joint_names``) through forward
kinematics of KUKA's flange plus ``tool_length_m``, as a robot driven by lbr_fri_ros2_stack
publishes no pose.

Timeline (:class:`~stiffness_node.perturbation.PerturbationSchedule`): ``start_delay_s`` of the
nominal pose, the ``duration_s`` perturbation, ``hold_s`` of the nominal pose; then, with
``end_action='exit'``, it stops publishing, :attr:`PerturbationNode.finished` is set and
:func:`main` returns 0, or 1 if a cycle of the loop failed (``'hold'``: it keeps publishing the
nominal pose until shut down). Both topics are published on every tick of every phase (offset zero
outside the perturbation).

Threads: a cyclic loop thread (:class:`~iiwa_common.cyclic_node.CyclicNode`) publishes; it never
waits on the executor. With ``clock_source='monotonic'`` it is paced on the monotonic clock at
``sample_rate_hz`` (:class:`~iiwa_common.pacer.Pacer`): tick k is stamped with its scheduled time,
start + k / sample_rate_hz, so the offsets are exactly uniform in time; a loop that wakes late
publishes the ticks it owes back to back, and only beyond ``MAX_CATCH_UP_TICKS`` it skips ahead
(the skipped samples are counted). With ``clock_source='robot'`` it answers each measured robot
sample. A cycle that raises is counted and shows as ERROR in the diagnostics; the loop goes on.
The executor serves only parameters and the diagnostics timer.

Logs the start line (:meth:`~iiwa_common.cyclic_node.CyclicNode.log_start`), what it waits for
(subscribers, the robot's first pose) and each phase change (pre-roll, perturbing, holding, done)
as one INFO line each.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from sensor_msgs.msg import JointState

from iiwa_common import cdr, direct_take, ros_io
from iiwa_common.cyclic_node import CyclicNode, run_node
from iiwa_common.kinematics import dh_from_kuka, forward_kinematics
from iiwa_common.pacer import Pacer
from iiwa_common.parameters import declare_config

from .perturbation import (
    ClockSource,
    EndAction,
    MeasuredSource,
    NominalSource,
    PerturbationNodeConfig,
    PerturbationSchedule,
    Phase,
)

NODE_NAME = "perturbation"
# Relative: in the node's namespace (in the root namespace, the absolute names of the notes).
TARGET_TOPIC = "teleop/ee_target"
OFFSET_TOPIC = "perturbation/offset"
MEASURED_POSE_TOPIC = "iiwa/ee_pose"
JOINT_STATE_TOPIC = "joint_states"
DIAGNOSTICS_TOPIC = "perturbation/diagnostics"
#: a loop more ticks late than this (0.1 s at 500 Hz) skips ahead instead of catching up
MAX_CATCH_UP_TICKS = 50


def vector3_stamped(vector: np.ndarray, frame_id: str, stamp_ns: int) -> Vector3Stamped:
    """Vector3Stamped of a (3,) array in ``frame_id``."""
    msg = Vector3Stamped()
    msg.header.frame_id = frame_id
    msg.header.stamp = ros_io.ns_to_stamp(stamp_ns)
    msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in vector)
    return msg


class TargetMessages:
    """The target and offset messages of a trial, serialized once (``cdr.CdrTemplate``).

    Each tick writes the position, the offset and the stamp into the bytes and publishes them,
    which skips rclpy's conversion of two Python messages per tick.
    """

    def __init__(self, T_nominal: np.ndarray, frame_id: str) -> None:
        self.nominal_position = T_nominal[:3, 3].copy()
        self.target = cdr.CdrTemplate(ros_io.pose_stamped(T_nominal, frame_id, 0))
        self.offset = cdr.CdrTemplate(vector3_stamped(np.zeros(3), frame_id, 0))
        self._position = self.target.view("pose")[:3]  # x, y, z of (x, y, z, qx, qy, qz, qw)
        self._vector = self.offset.view("vector")

    def fill(self, offset: np.ndarray, stamp_ns: int) -> tuple[bytes, bytes]:
        """Serialize the target (nominal pose + ``offset``) and the offset, at ``stamp_ns``."""
        self._position[:] = self.nominal_position + offset
        self._vector[:] = offset
        self.target.set_stamp(stamp_ns)
        self.offset.set_stamp(stamp_ns)
        return self.target.to_bytes(), self.offset.to_bytes()


class PerturbationNode(CyclicNode):
    """One perturbation trial; :mod:`stiffness_node.perturbation` has the signal and the timeline.

    Constructed as a :class:`~iiwa_common.cyclic_node.CyclicNode`; invalid parameters raise
    ``ValueError`` (the message names the parameter).

    Attributes
    ----------
    finished : threading.Event
        Set when the loop has ended: after the hold with ``end_action='exit'`` (:attr:`exit_code`
        0, or 1 if a cycle failed), on a failure (1: no subscribers or no measured pose within
        ``start_timeout_s``, a silent robot, a dead loop), or when the node is destroyed.
    perturbation_done : threading.Event
        Set when the whole perturbation has been published.
    pacer : Pacer
        The ticks of ``clock_source='monotonic'`` (their lateness and skips).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        config = declare_config(self, PerturbationNodeConfig)
        self._config = config
        self._schedule = config.schedule()
        qos = ros_io.realtime_qos("reliable", config.qos_depth)
        self._from_joints = config.measured_source == MeasuredSource.JOINT_STATES.value
        measured_type, measured_topic = (
            (JointState, JOINT_STATE_TOPIC)
            if self._from_joints
            else (PoseStamped, MEASURED_POSE_TOPIC)
        )
        self._model = config.model
        # the resolved names, for the log
        self._target_topic, self._offset_topic, self._pose_topic = (
            self.resolve_topic_name(name) for name in (TARGET_TOPIC, OFFSET_TOPIC, measured_topic)
        )
        self._target_pub = self.create_publisher(PoseStamped, TARGET_TOPIC, qos)
        self._offset_pub = self.create_publisher(Vector3Stamped, OFFSET_TOPIC, qos)
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS_TOPIC, ros_io.DIAGNOSTICS_QOS
        )
        self._measured_sub = None
        self._follows_robot = config.clock_source == ClockSource.ROBOT.value
        if config.nominal_source == NominalSource.MEASURED.value or self._follows_robot:
            self._measured_sub = self.create_direct_subscription(
                measured_type, measured_topic, ros_io.REALTIME_QOS
            )  # taken by the loop thread
        self.create_timer(1.0 / config.diagnostics_rate_hz, self._publish_diagnostics)

        self.perturbation_done = threading.Event()
        self.T_nominal: np.ndarray | None = None  # the nominal pose in force, once known
        self._messages: TargetMessages | None = None  # made with the nominal pose
        self.phase = Phase.PRE_ROLL
        self.samples_published = 0  # perturbation samples (not pre-roll / hold ticks)
        self.samples_skipped = 0  # perturbation samples whose tick the loop missed
        self._elapsed_ns = 0
        self._hold_forever = config.end_action == EndAction.HOLD.value
        self.pacer = Pacer(
            self._schedule.tick_ns(0), max_catch_up=MAX_CATCH_UP_TICKS, sleep=self.wait_or_stop
        )
        self._start_stamp_ns = 0  # clock_source monotonic: the node clock at tick 0
        # clock_source robot: the robot's samples answered so far
        self._robot_waiter: direct_take.SubscriptionWaiter | None = None
        self._first_robot_stamp_ns: int | None = None
        self._last_elapsed_ns = -1
        self._last_sample_at = 0.0
        self.log_start(
            "clock_source",
            "sample_rate_hz",
            "nominal_source",
            "measured_source",
            "rms_m",
            "start_delay_s",
            "duration_s",
            "hold_s",
            "end_action",
            axes="".join(config.axes),
        )
        self.start_loop(
            self._follow_robot_cycle if self._follows_robot else self._publish_cycle,
            name="perturbation loop",
            realtime_priority=config.realtime_priority,
        )

    @property
    def max_lateness_s(self) -> float:
        """The latest a tick was published after its time (``clock_source='monotonic'``) [s]."""
        return self.pacer.max_lateness_ns * 1e-9

    @property
    def schedule(self) -> PerturbationSchedule:
        """The trial's schedule (the signal included)."""
        return self._schedule

    # ------------------------------------------------------------------ loop (own thread)
    def loop_begin(self) -> None:
        """Wait for the subscribers and the nominal pose (``start_timeout_s``); start the clock."""
        deadline = time.monotonic() + self._config.start_timeout_s
        if not self._wait_for_subscribers(deadline):
            if not self.stopping:
                self.finish(1)
            return
        self.T_nominal = self._nominal_pose(deadline)
        if self.T_nominal is None:
            if not self.stopping:
                self.finish(1)
            return
        self._messages = TargetMessages(self.T_nominal, self._config.frame_id)
        self._log_phase(self.phase)
        if self._follows_robot:
            self._robot_waiter = direct_take.SubscriptionWaiter(self._measured_sub, self.context)
            self._last_sample_at = time.monotonic()
        else:
            self.pacer.start()
            self._start_stamp_ns = self.get_clock().now().nanoseconds

    def _wait_for_subscribers(self, deadline: float) -> bool:
        """Wait for ``wait_for_subscribers`` on both topics until ``deadline`` (monotonic).

        False on timeout (logged) or when the loop is asked to end.
        """
        wanted = self._config.wait_for_subscribers
        if wanted:
            self.get_logger().info(
                f"waiting for {wanted} subscription(s) on {self._target_topic} and "
                f"{self._offset_topic}"
            )
        while (
            min(pub.get_subscription_count() for pub in (self._target_pub, self._offset_pub))
            < wanted
        ):
            if self.wait_or_stop(0.01) or time.monotonic() > deadline:
                if not self.stopping:
                    self.get_logger().error(
                        f"fewer than wait_for_subscribers={wanted} subscriptions on "
                        f"{self._target_topic} / {self._offset_topic} within start_timeout_s: "
                        "not starting"
                    )
                return False
        return True

    def _nominal_pose(self, deadline: float) -> np.ndarray | None:
        """Find the nominal 4x4 pose: the parameters' or the first measured one in ``frame_id``."""
        config = self._config
        if config.nominal_source == NominalSource.PARAMETER.value:
            return config.T_nominal
        self.get_logger().info(f"waiting for the robot: the first pose on {self._pose_topic}")
        waiter = direct_take.SubscriptionWaiter(self._measured_sub, self.context)
        while not self.stopping and time.monotonic() < deadline:
            taken = direct_take.take_newest(self._measured_sub)
            if taken is None:
                waiter.wait(min(0.1, max(0.0, deadline - time.monotonic())))
                continue
            try:
                T = self._measured_pose(taken[0])
            except ValueError as err:
                self.loop_log.warning("pose", f"{self._pose_topic}: {err}: ignored")
                continue
            if not self._follows_robot:
                # not needed any more; spare DDS the 500 Hz
                self.destroy_subscription(self._measured_sub)
                self._measured_sub = None
            self.get_logger().info(
                f"nominal position from {self._pose_topic}: {np.round(T[:3, 3], 4).tolist()}"
            )
            return T
        if not self.stopping:
            self.get_logger().error(
                f"no pose on {self._pose_topic} within start_timeout_s="
                f"{config.start_timeout_s} s: not starting"
            )
        return None

    def _measured_pose(self, msg: PoseStamped | JointState) -> np.ndarray:
        """Return the 4x4 end-effector pose in ``frame_id`` of a measured robot sample.

        Raises
        ------
        ValueError
            A pose in another frame or not a pose; joints missing from ``joint_names``.
        """
        if isinstance(msg, JointState):  # the base frame of the kinematics is frame_id
            q = dh_from_kuka(ros_io.joint_positions(msg, self._config.joint_names))
            return forward_kinematics(q, self._model)
        if msg.header.frame_id != self._config.frame_id:
            raise ValueError(
                f"in frame {msg.header.frame_id!r}, expected {self._config.frame_id!r}"
            )
        return ros_io.pose_to_matrix(msg.pose)

    def _publish_cycle(self) -> None:
        """Publish tick k at ``start + k * period`` with that time as its stamp (node clock).

        The stamps are the samples' scheduled times, so the recorded offset is exactly uniform
        whatever the scheduler does. A loop that wakes late publishes the ticks it owes back to
        back (the IK node solves only the newest); more than ``MAX_CATCH_UP_TICKS`` late, it skips
        to the tick due now and counts the skipped perturbation samples.
        """
        pacer = self.pacer
        if not pacer.wait():
            return  # asked to end
        if pacer.skipped_now:
            self.samples_skipped += self._perturbation_samples_between(
                pacer.tick - pacer.skipped_now, pacer.tick
            )
        elapsed_ns = pacer.deadline_ns - pacer.start_ns
        self._publish_tick(elapsed_ns, self._start_stamp_ns + elapsed_ns)

    def _follow_robot_cycle(self) -> None:
        """Answer the newest measured robot sample with the target of ``robot_lead_periods`` later.

        The robot's stamps are its sample times, so the perturbation is locked to the robot's
        period. The target answering sample k is the one for sample k + lead, stamped with that
        sample's time: it reaches the IK node before sample k + lead does, so an IK node answering
        robot samples (command_trigger joint_state) finds the target of the very sample it
        answers. Sample time = stamp minus the first one's. A missed robot sample (only the newest
        is taken) skips the perturbation samples of its time (counted). The trial ends with exit
        code 1 if the robot goes silent for ``robot_timeout_s``.
        """
        config = self._config
        taken = direct_take.take_newest(self._measured_sub)
        if taken is None:
            # the first sample may take as long as the start; then the robot must keep its period
            timeout_s = (
                config.robot_timeout_s
                if self._first_robot_stamp_ns is not None
                else config.start_timeout_s
            )
            if time.monotonic() - self._last_sample_at > timeout_s:
                self.get_logger().error(
                    f"no {self._pose_topic} for {timeout_s} s (robot_timeout_s, or "
                    "start_timeout_s before the first): ending the trial"
                )
                self.finish(1)
                return
            self._robot_waiter.wait(config.robot_timeout_s / 10)
            return
        self._last_sample_at = time.monotonic()
        period_ns = self.pacer.period_ns
        stamp_ns = (
            ros_io.stamp_to_ns(taken[0].header.stamp) + config.robot_lead_periods * period_ns
        )
        if self._first_robot_stamp_ns is None:
            self._first_robot_stamp_ns = stamp_ns
        elapsed_ns = stamp_ns - self._first_robot_stamp_ns
        if elapsed_ns <= self._last_elapsed_ns:
            return  # a repeated or older robot sample: it was answered already
        if self._last_elapsed_ns >= 0:
            self.samples_skipped += self._perturbation_samples_between(
                self._last_elapsed_ns // period_ns + 1, elapsed_ns // period_ns
            )
        self._last_elapsed_ns = elapsed_ns
        self._publish_tick(elapsed_ns, stamp_ns)

    def _publish_tick(self, elapsed_ns: int, stamp_ns: int) -> None:
        """Publish the target and offset due ``elapsed_ns`` into the trial, or end the trial."""
        self._elapsed_ns = elapsed_ns
        phase, index = self._schedule.at(elapsed_ns)
        if index >= 0:
            self.samples_published += 1
        elif phase in (Phase.HOLDING, Phase.DONE):
            self.perturbation_done.set()
        if phase is Phase.DONE and not self._hold_forever:
            self._log_phase(phase)
            self.phase = phase
            self.finish(1 if self.loop_errors else 0)  # a failed cycle lost a tick of the trial
            return
        if phase is Phase.DONE:
            phase = Phase.HOLDING
        if phase is not self.phase:
            self._log_phase(phase)
        self.phase = phase
        target, offset = self._messages.fill(self._schedule.offset(index), stamp_ns)
        self._target_pub.publish(target)
        self._offset_pub.publish(offset)

    def _log_phase(self, phase: Phase) -> None:
        """Log the phase the trial enters (the counts at its end)."""
        if phase is Phase.DONE:
            self.get_logger().info(
                f"phase: done: {self.samples_published} perturbation samples published, "
                f"{self.samples_skipped} skipped, loop errors {self.loop_errors}"
            )
        else:
            self.get_logger().info(f"phase: {phase.value}")

    def _perturbation_samples_between(self, first_tick: int, end_tick: int) -> int:
        """Count the perturbation samples (not pre-roll / hold ticks) of the ticks [first, end)."""
        period_ns = self._schedule.tick_ns(0)
        return sum(self._schedule.at(k * period_ns)[1] >= 0 for k in range(first_tick, end_tick))

    # ------------------------------------------------------------------ diagnostics (executor)
    def _publish_diagnostics(self) -> None:
        phase = self.phase if self.T_nominal is not None or self.finished.is_set() else None
        elapsed_s = self._elapsed_ns * 1e-9
        values = {
            "phase": phase.name.lower() if phase else "starting",
            "elapsed_s": elapsed_s,
            "remaining_s": max(0.0, self._schedule.total_s - elapsed_s),
            "samples_published": self.samples_published,
            "samples_total": len(self._schedule),
            "samples_skipped": self.samples_skipped,
            "max_lateness_s": self.max_lateness_s,
        }
        level = "ERROR" if self.exit_code == 1 else "WARN" if self.samples_skipped else "OK"
        message = (
            phase.value if phase else "starting: waiting for subscribers or the measured pose"
        )
        self.publish_status(self._diagnostics_pub, "perturbation", "", level, message, values)


def main(args=None) -> int:
    """Run one trial; return its exit code (:attr:`PerturbationNode.finished`; 0 on Ctrl-C).

    1 on invalid parameters too.
    """
    return run_node(PerturbationNode, NODE_NAME, args)


if __name__ == "__main__":
    sys.exit(main())
