"""The ``perturbation`` node: nominal pose + band-limited stochastic offset, at the FRI rate, for one trial.

Publishes ``/teleop/ee_target`` (geometry_msgs/PoseStamped: nominal pose + offset, nominal
orientation) and ``/perturbation/offset`` (geometry_msgs/Vector3Stamped: the offset alone [m], base
frame) with the same stamp (the sample's scheduled time on the node clock), both reliable keep-last ``qos_depth``; and
``/perturbation/diagnostics`` (diagnostic_msgs/DiagnosticArray: phase, elapsed and remaining time,
samples published and skipped) at ``diagnostics_rate_hz``. With ``nominal_source='measured'`` it
first takes the nominal pose from the first ``/iiwa/ee_pose`` (geometry_msgs/PoseStamped).

Timeline (:class:`~stiffness_node.perturbation.PerturbationSchedule`): ``start_delay_s`` of the
nominal pose, the ``duration_s`` perturbation, ``hold_s`` of the nominal pose; then, with
``end_action='exit'``, it stops publishing, :attr:`PerturbationNode.finished` is set and
:func:`main` returns 0 (``'hold'``: it keeps publishing the nominal pose until shut down). Both topics
are published on every tick of every phase (offset zero outside the perturbation).

Threads: a cyclic loop thread, paced on the monotonic clock at ``sample_rate_hz``, publishes; it
never waits on the executor. Tick k is stamped with its scheduled time, start + k / sample_rate_hz,
so the offsets are exactly uniform in time; a loop that wakes late publishes the ticks it owes back
to back, and only beyond ``MAX_CATCH_UP_TICKS`` it skips ahead (the skipped samples are counted).
The executor serves only parameters and the diagnostics timer.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from iiwa_common import ros_io
from iiwa_common.parameters import declare_config, parameters_yaml
from iiwa_common.realtime import prepare_loop_thread, prepare_process

from .perturbation import (
    ClockSource,
    EndAction,
    NominalSource,
    PerturbationNodeConfig,
    PerturbationSchedule,
    Phase,
)

NODE_NAME = "perturbation"
TARGET_TOPIC = "/teleop/ee_target"
OFFSET_TOPIC = "/perturbation/offset"
MEASURED_POSE_TOPIC = "/iiwa/ee_pose"
DIAGNOSTICS_TOPIC = "/perturbation/diagnostics"
WARN_THROTTLE_S = 1.0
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
    """The target and offset messages of a trial, serialized once (``ros_io.CdrTemplate``): each tick
    writes the position, the offset and the stamp into the bytes and publishes them, which skips
    rclpy's conversion of two Python messages per tick (the larger part of a publish's CPU).
    """

    def __init__(self, T_nominal: np.ndarray, frame_id: str) -> None:
        self.nominal_position = T_nominal[:3, 3].copy()
        self.target = ros_io.CdrTemplate(ros_io.pose_stamped(T_nominal, frame_id, 0))
        self.offset = ros_io.CdrTemplate(vector3_stamped(np.zeros(3), frame_id, 0))
        self._position = self.target.view("pose")[:3]  # x, y, z of (x, y, z, qx, qy, qz, qw)
        self._vector = self.offset.view("vector")

    def fill(self, offset: np.ndarray, stamp_ns: int) -> tuple[bytes, bytes]:
        """Serialized target (nominal pose + ``offset``) and offset, both stamped ``stamp_ns``."""
        self._position[:] = self.nominal_position + offset
        self._vector[:] = offset
        self.target.set_stamp(stamp_ns)
        self.offset.set_stamp(stamp_ns)
        return self.target.to_bytes(), self.offset.to_bytes()


class PerturbationNode(Node):
    """One perturbation trial; the signal and the timeline are in :mod:`stiffness_node.perturbation`.

    Parameters
    ----------
    node_name : str
    **kwargs : forwarded to :class:`rclpy.node.Node` (``context=``, ``parameter_overrides=``, ...).

    Raises
    ------
    ValueError
        If the parameters are invalid; the message names the parameter.

    Attributes
    ----------
    finished : threading.Event, set when the loop has ended (after the hold with ``end_action='exit'``,
        or on a failure); :attr:`exit_code` is then 0 or 1.
    perturbation_done : threading.Event, set when the whole perturbation has been published.
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        config = declare_config(self, PerturbationNodeConfig)
        self._config = config
        self._schedule = config.schedule()
        qos = ros_io.realtime_qos("reliable", config.qos_depth)
        self._target_pub = self.create_publisher(PoseStamped, TARGET_TOPIC, qos)
        self._offset_pub = self.create_publisher(Vector3Stamped, OFFSET_TOPIC, qos)
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS_TOPIC, ros_io.DIAGNOSTICS_QOS
        )
        self._measured_sub = None
        self._follows_robot = config.clock_source == ClockSource.ROBOT.value
        if config.nominal_source == NominalSource.MEASURED.value or self._follows_robot:
            self._measured_sub = self.create_subscription(
                PoseStamped,
                MEASURED_POSE_TOPIC,
                _unused,
                ros_io.REALTIME_QOS,
                callback_group=ros_io.DirectTakeCallbackGroup(),
            )  # taken by the loop thread
        self.create_timer(1.0 / config.diagnostics_rate_hz, self._publish_diagnostics)

        self.finished = threading.Event()
        self.perturbation_done = threading.Event()
        self.exit_code: int | None = None
        self.T_nominal: np.ndarray | None = None  # the nominal pose in force, once known
        self._messages: TargetMessages | None = None  # made with the nominal pose
        self.phase = Phase.PRE_ROLL
        self.samples_published = 0  # perturbation samples (not pre-roll / hold ticks)
        self.samples_skipped = 0  # perturbation samples whose tick the loop missed
        self.max_lateness_s = 0.0
        self._elapsed_ns = 0
        self._stop = threading.Event()
        self._loop_thread = threading.Thread(
            target=self._run, name=f"{node_name}_loop", daemon=True
        )
        self._loop_thread.start()

    @property
    def config(self) -> PerturbationNodeConfig:
        """The configuration in force."""
        return self._config

    @property
    def schedule(self) -> PerturbationSchedule:
        """The trial's schedule (the signal included)."""
        return self._schedule

    def destroy_node(self) -> None:
        """Stop the loop (it publishes through this node), then destroy the node."""
        self._stop.set()
        if self._loop_thread.is_alive() and self._loop_thread is not threading.current_thread():
            self._loop_thread.join(timeout=2.0)
        super().destroy_node()

    # ------------------------------------------------------------------ loop (own thread)
    def _run(self) -> None:
        prepare_loop_thread(self._config.realtime_priority, self.get_logger())
        try:
            deadline = time.monotonic() + self._config.start_timeout_s
            if not self._wait_for_subscribers(deadline):
                self._finish(1)
                return
            self.T_nominal = self._nominal_pose(deadline)
            if self.T_nominal is None:
                self._finish(1)
                return
            self._messages = TargetMessages(self.T_nominal, self._config.frame_id)
            if self._follows_robot:
                self._finish(0 if self._follow_robot_loop() else 1)
            else:
                self._publish_loop()
                self._finish(0)
        except Exception as err:  # noqa: BLE001 - report and end the trial, whatever happened
            if self._stop.is_set() or not self.context.ok():
                self._finish(0 if self.perturbation_done.is_set() else 1)
                return
            self.get_logger().error(f"perturbation loop: {type(err).__name__}: {err}")
            self._finish(1)

    def _finish(self, exit_code: int) -> None:
        self.exit_code = exit_code
        self.finished.set()

    def _wait_for_subscribers(self, deadline: float) -> bool:
        """Wait (until ``deadline``, monotonic) for ``wait_for_subscribers`` on both topics; False on timeout."""
        wanted = self._config.wait_for_subscribers
        while (
            min(pub.get_subscription_count() for pub in (self._target_pub, self._offset_pub))
            < wanted
        ):
            if self._stop.wait(0.01) or time.monotonic() > deadline:
                if not self._stop.is_set():
                    self.get_logger().error(
                        f"fewer than wait_for_subscribers={wanted} subscriptions on "
                        f"{TARGET_TOPIC} / {OFFSET_TOPIC} within start_timeout_s: not starting"
                    )
                return False
        return True

    def _nominal_pose(self, deadline: float) -> np.ndarray | None:
        """The nominal 4x4 pose: from the parameters, or the first measured pose in ``frame_id``."""
        config = self._config
        if config.nominal_source == NominalSource.PARAMETER.value:
            return config.T_nominal
        waiter = ros_io.SubscriptionWaiter(self._measured_sub, self.context)
        while not self._stop.is_set() and time.monotonic() < deadline:
            taken = ros_io.take_newest(self._measured_sub)
            if taken is None:
                waiter.wait(min(0.1, max(0.0, deadline - time.monotonic())))
                continue
            msg = taken[0]
            if msg.header.frame_id != config.frame_id:
                self.get_logger().warning(
                    f"{MEASURED_POSE_TOPIC} in frame {msg.header.frame_id!r}, expected "
                    f"{config.frame_id!r}: ignored",
                    throttle_duration_sec=WARN_THROTTLE_S,
                )
                continue
            try:
                T = ros_io.pose_to_matrix(msg.pose)
            except ValueError as err:
                self.get_logger().warning(
                    f"{MEASURED_POSE_TOPIC}: {err}", throttle_duration_sec=WARN_THROTTLE_S
                )
                continue
            if not self._follows_robot:
                self.destroy_subscription(
                    self._measured_sub
                )  # not needed any more; spare DDS the 500 Hz
                self._measured_sub = None
            self.get_logger().info(
                f"nominal position from {MEASURED_POSE_TOPIC}: {np.round(T[:3, 3], 4).tolist()}"
            )
            return T
        if not self._stop.is_set():
            self.get_logger().error(
                f"no pose on {MEASURED_POSE_TOPIC} within start_timeout_s="
                f"{config.start_timeout_s} s: not starting"
            )
        return None

    def _publish_loop(self) -> None:
        """Publish tick k at ``start + k * period`` with that time as its stamp (node clock).

        The stamps are the samples' scheduled times, so the recorded offset is exactly uniform
        whatever the scheduler does. A loop that wakes late publishes the ticks it owes back to back
        (the IK node solves only the newest); more than ``MAX_CATCH_UP_TICKS`` late, it skips to the
        tick due now and counts the skipped perturbation samples.
        """
        config, schedule = self._config, self._schedule
        frame_id = config.frame_id
        hold_forever = config.end_action == EndAction.HOLD.value
        period_ns = schedule.tick_ns(0)
        start_ns = time.monotonic_ns()
        start_stamp_ns = self.get_clock().now().nanoseconds
        tick = 0
        while not self._stop.is_set():
            behind_ticks = (time.monotonic_ns() - start_ns) // period_ns - tick
            if behind_ticks > MAX_CATCH_UP_TICKS:
                tick += behind_ticks
                self.samples_skipped += self._perturbation_samples_between(
                    tick - behind_ticks, tick
                )
            due_ns = tick * period_ns
            self.max_lateness_s = max(
                self.max_lateness_s, (time.monotonic_ns() - start_ns - due_ns) * 1e-9
            )
            if not self._publish_tick(due_ns, start_stamp_ns + due_ns, hold_forever):
                return
            tick += 1
            self._stop.wait(max(0.0, (start_ns + tick * period_ns - time.monotonic_ns()) * 1e-9))

    def _follow_robot_loop(self) -> bool:
        """One target per measured robot sample, for the sample ``robot_lead_periods`` later.

        The robot's stamps are its sample times, so the perturbation is locked to the robot's period.
        The target answering sample k is the one for sample k + lead, stamped with that sample's time:
        it reaches the IK node before sample k + lead does, so an IK node answering robot samples
        (command_trigger joint_state) finds the target of the very sample it answers. Sample time =
        stamp minus the first one's. A missed robot sample (only the newest is taken) skips the
        perturbation samples of its time (counted). False if the robot went silent for
        ``robot_timeout_s``.
        """
        config = self._config
        hold_forever = config.end_action == EndAction.HOLD.value
        sub = self._measured_sub
        waiter = ros_io.SubscriptionWaiter(sub, self.context)
        period_ns = self._schedule.tick_ns(0)
        lead_ns = config.robot_lead_periods * period_ns
        start_stamp_ns = None
        last_elapsed_ns = -1
        last_sample_at = time.monotonic()
        while not self._stop.is_set():
            taken = ros_io.take_newest(sub)
            if taken is None:
                # the first sample may take as long as the start; after that the robot must keep its period
                timeout_s = (
                    config.robot_timeout_s
                    if start_stamp_ns is not None
                    else config.start_timeout_s
                )
                if time.monotonic() - last_sample_at > timeout_s:
                    self.get_logger().error(
                        f"no {MEASURED_POSE_TOPIC} for {timeout_s} s (robot_timeout_s, or "
                        "start_timeout_s before the first): ending the trial"
                    )
                    return False
                waiter.wait(config.robot_timeout_s / 10)
                continue
            last_sample_at = time.monotonic()
            stamp_ns = ros_io.stamp_to_ns(taken[0].header.stamp) + lead_ns
            if start_stamp_ns is None:
                start_stamp_ns = stamp_ns
            elapsed_ns = stamp_ns - start_stamp_ns
            if elapsed_ns <= last_elapsed_ns:
                continue  # a repeated or older robot sample: it was answered already
            if last_elapsed_ns >= 0:
                self.samples_skipped += self._perturbation_samples_between(
                    last_elapsed_ns // period_ns + 1, elapsed_ns // period_ns
                )
            last_elapsed_ns = elapsed_ns
            if not self._publish_tick(elapsed_ns, stamp_ns, hold_forever):
                return True
        return True

    def _publish_tick(self, elapsed_ns: int, stamp_ns: int, hold_forever: bool) -> bool:
        """Publish the target and offset due ``elapsed_ns`` into the trial; False once it is over."""
        self._elapsed_ns = elapsed_ns
        phase, index = self._schedule.at(elapsed_ns)
        if index >= 0:
            self.samples_published += 1
        elif phase in (Phase.HOLDING, Phase.DONE):
            self.perturbation_done.set()
        if phase is Phase.DONE and not hold_forever:
            self.phase = phase
            return False
        self.phase = Phase.HOLDING if phase is Phase.DONE else phase
        target, offset = self._messages.fill(self._schedule.offset(index), stamp_ns)
        self._target_pub.publish(target)
        self._offset_pub.publish(offset)
        return True

    def _perturbation_samples_between(self, first_tick: int, end_tick: int) -> int:
        """How many perturbation samples (not pre-roll / hold ticks) the ticks [first, end) hold."""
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
        self._diagnostics_pub.publish(
            ros_io.diagnostic_array(
                self.get_clock().now().nanoseconds,
                f"{self.get_name()}: perturbation",
                "",
                level,
                message,
                values,
            )
        )


def _unused(msg) -> None:
    """Callback of the directly taken subscription; never called (its group never executes)."""


def config_yaml() -> str:
    """config/perturbation.yaml as generated from :class:`PerturbationNodeConfig`."""
    return parameters_yaml(
        PerturbationNodeConfig,
        NODE_NAME,
        [
            "Parameters of the perturbation node (stiffness_node/perturbation_node.py); the defaults of",
            "PerturbationNodeConfig (perturbation.py). Generated: .venv/bin/python -m stiffness_node.parameters",
            "Lengths in m, times in s, rates in Hz. All read-only (fixed for the trial).",
            "Run: perturbation --ros-args --params-file stiffness_node/config/perturbation.yaml",
        ],
    )


def main(args=None) -> int:
    """Run one trial; return 0 after its end (or on Ctrl-C), 1 on invalid parameters or no nominal pose."""
    rclpy.init(args=args)
    try:
        node = PerturbationNode()
    except ValueError as err:  # invalid parameters: say why and exit non-zero
        print(f"{NODE_NAME}: invalid parameters: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    prepare_process(
        node.config.realtime_priority, node.get_logger()
    )  # DDS's threads too, not only the loop
    exit_code = 0
    try:
        executor = SingleThreadedExecutor(context=node.context)
        executor.add_node(node)
        while node.context.ok() and not node.finished.is_set():
            executor.spin_once(timeout_sec=0.1)
        exit_code = node.exit_code or 0
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return exit_code


if __name__ == "__main__":
    sys.exit(main())
