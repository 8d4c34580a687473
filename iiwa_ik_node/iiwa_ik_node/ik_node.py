"""The ``iiwa_ik`` node: desired end-effector poses in, safe joint commands out, in real time.

Subscribes ``/teleop/ee_target`` (geometry_msgs/PoseStamped), ``/teleop/elbow_target``
(geometry_msgs/PointStamped, optional) and ``/joint_states`` (sensor_msgs/JointState, measured);
publishes ``/iiwa/joint_command`` (sensor_msgs/JointState, stamped with the target's stamp),
optionally ``/forward_position_controller/commands`` (std_msgs/Float64MultiArray) and
``/iiwa_ik/diagnostics`` (diagnostic_msgs/DiagnosticArray).

Threads: the command loop runs in its own thread. It waits on the target subscription (an rcl wait
set, no executor) for at most one command period, takes every queued target directly (each is
validated; the newest valid one counts), runs :meth:`IKCore.step` and publishes, then takes the
newest elbow target and joint state. With ``command_trigger: joint_state`` it waits on joint states
and targets: it answers each joint state with one command and solves a target that arrives
between two states right away (:meth:`IKCore.solve_ahead`). The executor (spun in :func:`main`)
serves only parameters and the diagnostics timer. Joint topics use KUKA's joint convention; the
core works in the DH convention: :func:`kuka_from_dh` / :func:`dh_from_kuka` convert here.
"""

from __future__ import annotations

import math
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from iiwa_common import ros_io
from iiwa_common.kinematics import JOINT_NAMES, dh_from_kuka, kuka_from_dh
from iiwa_common.realtime import prepare_loop_thread, prepare_process

from . import solvers
from .ik_core import (
    IKConfig,
    IKCore,
    PreparedTarget,
    Rejection,
    coerce_parameter_values,
    config_from_parameters,
)

TARGET_TOPIC = "/teleop/ee_target"
ELBOW_TARGET_TOPIC = "/teleop/elbow_target"
JOINT_STATE_TOPIC = "/joint_states"
COMMAND_TOPIC = "/iiwa/joint_command"
FORWARD_COMMAND_TOPIC = "/forward_position_controller/commands"
DIAGNOSTICS_TOPIC = "/iiwa_ik/diagnostics"
WARN_THROTTLE_S = 1.0
#: Most targets validated in one cycle (a flood cannot hold the loop off the command for long).
MAX_TARGETS_PER_CYCLE = 32
#: command_trigger joint_state: a target stamped up to this far after the answered joint state is kept
#: for a later state's answer (further ahead, it goes to validation at once, which may reject it).
EARLY_TARGET_HOLD_NS = 50_000_000


class ThrottledWarnings:
    """Warnings of the command loop, at most one per ``period_s`` per kind, with the count suppressed.

    rclpy's ``throttle_duration_sec`` costs about 0.2 ms per call even when it suppresses the
    message (it inspects the caller first): a 5 kHz stream of invalid targets, one warning call
    each, took more than a core and starved the valid targets (tests/test_system_faults.py). Here a
    suppressed warning costs a dict lookup. Used from the command loop thread only.
    """

    def __init__(self, logger, period_s: float = WARN_THROTTLE_S) -> None:
        self._logger = logger
        self._period_ns = int(period_s * 1e9)
        self._last: dict[
            str, list[int]
        ] = {}  # kind -> [monotonic ns of the last warning, suppressed since]

    def warning(self, kind: str, text: str) -> None:
        now_ns = time.monotonic_ns()
        entry = self._last.get(kind)
        if entry is not None and now_ns - entry[0] < self._period_ns:
            entry[1] += 1
            return
        if entry is not None and entry[1]:
            text += f" (and {entry[1]} more in the last {(now_ns - entry[0]) * 1e-9:.1f} s)"
        self._last[kind] = [now_ns, 0]
        self._logger.warning(text)


class IKNode(Node):
    """Real-time IK node; all logic is in :class:`IKCore`, this class moves messages.

    Parameters
    ----------
    node_name : str
    **kwargs : forwarded to :class:`rclpy.node.Node` (``context=``, ``parameter_overrides=``, ...).

    Raises
    ------
    ValueError
        If the parameters (e.g. overrides) are invalid; the message names the parameter.
    """

    def __init__(self, node_name: str = "iiwa_ik", **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        # rclpy silently drops overrides of undeclared names: a typo in a parameter file must not
        unknown = sorted(set(self._parameter_overrides) - _PARAMETER_NAMES - {"use_sim_time"})
        if unknown:
            raise ValueError(f"unknown parameters {unknown}; known: {sorted(_PARAMETER_NAMES)}")
        for f in IKConfig.parameter_fields():
            # floats take integers too (velocity_limit_scale:=1); IKConfig validates every value
            descriptor = ParameterDescriptor(
                description=f.metadata["description"],
                read_only=f.metadata["read_only"],
                dynamic_typing=isinstance(f.default, float),
            )
            try:
                self.declare_parameter(f.name, f.default, descriptor)
            except InvalidParameterTypeException as err:
                raise ValueError(f"{f.name}: {err}") from err
        config = config_from_parameters(
            {f.name: self.get_parameter(f.name).value for f in IKConfig.parameter_fields()}
        )
        self._core = IKCore(config)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        qos = ros_io.realtime_qos(config.qos_reliability, config.qos_depth)
        direct = (
            ros_io.DirectTakeCallbackGroup()
        )  # taken by the command loop, never by the executor
        # targets taken as bytes and read in place (ros_io.pose_stamped_of_cdr): a third of the cost
        self._target_sub = self.create_subscription(
            PoseStamped, TARGET_TOPIC, _unused, qos, callback_group=direct, raw=True
        )
        self._elbow_sub = self.create_subscription(
            PointStamped, ELBOW_TARGET_TOPIC, _unused, qos, callback_group=direct
        )
        # joint states taken raw and commands published from a CDR template: the per-cycle message
        # conversions are the largest Python cost of the loop after the solve
        self._joint_state_sub = self.create_subscription(
            JointState, JOINT_STATE_TOPIC, _unused, qos, callback_group=direct, raw=True
        )
        self._joint_state_reader = ros_io.JointStateCdrReader(JOINT_NAMES)
        self._command_pub = self.create_publisher(JointState, COMMAND_TOPIC, qos)
        self._command_cdr = ros_io.joint_state_template(JOINT_NAMES, ("position",))
        self._command_positions = self._command_cdr.view("position")
        # ros2_control's forward command controller subscribes reliably: a best-effort publisher would not match.
        self._forward_pub = (
            self.create_publisher(
                Float64MultiArray, FORWARD_COMMAND_TOPIC, ros_io.RELIABLE_REALTIME_QOS
            )
            if config.publish_forward_commands
            else None
        )
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS_TOPIC, ros_io.DIAGNOSTICS_QOS
        )
        self._diagnostics_timer = self.create_timer(
            1.0 / config.diagnostics_rate_hz, self._publish_diagnostics
        )

        solvers.warm_up(config.model)  # compile the kernels before the first target, not at it
        self._warnings = ThrottledWarnings(self.get_logger())
        self._pending_targets: list[
            PreparedTarget
        ] = []  # command_trigger joint_state: not yet answered
        self._woken_by_targets = False  # command_trigger joint_state: since the last robot state
        self.loop_scheduling = "starting"  # set by the loop thread (diagnostics)
        self._stop = threading.Event()
        self._loop_thread = threading.Thread(
            target=self._command_loop, name=f"{node_name}_command_loop", daemon=True
        )
        self._loop_thread.start()

    @property
    def core(self) -> IKCore:
        """The command core (counters, status, last command)."""
        return self._core

    @property
    def config(self) -> IKConfig:
        """The configuration in force."""
        return self._core.config

    def destroy_node(self) -> None:
        """Stop the command loop (it uses the subscriptions), then destroy the node."""
        self._stop.set()
        if self._loop_thread.is_alive() and self._loop_thread is not threading.current_thread():
            self._loop_thread.join(timeout=2.0)
        super().destroy_node()

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, parameters) -> SetParametersResult:
        """Validate the changed parameters as a whole config and swap it in atomically, or refuse."""
        changes = {p.name: p.value for p in parameters if p.name in _PARAMETER_NAMES}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            config = self._core.config.replace(**coerce_parameter_values(changes))
        except (ValueError, TypeError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        self._core.config = config  # one reference assignment: the loop reads it once per step
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ command loop (own thread)
    def _command_loop(self) -> None:
        self.loop_scheduling = prepare_loop_thread(
            self._core.config.realtime_priority, self.get_logger()
        ).scheduling
        waiter = None  # owned by this thread
        answers_joint_states = (
            self._core.config.command_trigger == "joint_state"
        )  # read-only parameter
        while not self._stop.is_set():
            try:
                if answers_joint_states:
                    if waiter is None:
                        waiter = (
                            ros_io.SubscriptionWaiter(
                                self._joint_state_sub, self.context, self._target_sub
                            ),
                            ros_io.SubscriptionWaiter(self._joint_state_sub, self.context),
                        )
                    # wake for targets once per robot cycle: a flood of targets then costs one batch
                    # per robot state, not a wake-up each
                    self._answer_joint_state(waiter[1] if self._woken_by_targets else waiter[0])
                    continue
                if waiter is None:
                    waiter = ros_io.SubscriptionWaiter(self._target_sub, self.context)
                for prepared in self._prepare_targets(
                    self._wait_for_targets(waiter, self._core.config.command_period_s)
                ):
                    self._core.use_target(prepared)  # the newest valid one counts
                self._command()
            except Exception as err:  # noqa: BLE001 - the loop must keep serving whatever happens
                if self._stop.is_set() or not self.context.ok():
                    return  # the node is being destroyed or the context shut down
                self._core.counters["loop_errors"] += 1
                self.get_logger().error(
                    f"command loop: {type(err).__name__}: {err}",
                    throttle_duration_sec=WARN_THROTTLE_S,
                )
                self._stop.wait(
                    self._core.config.command_period_s
                )  # no hot loop on a persistent error

    def _wait_for_targets(self, waiter: ros_io.SubscriptionWaiter, timeout_s: float) -> list:
        """Every queued target ``[(raw, info), ...]`` (oldest first, at most ``MAX_TARGETS_PER_CYCLE``)
        as soon as one is queued, or ``[]`` after ``timeout_s``.

        All of them, not only the newest: under a stream of invalid targets the newest is mostly
        invalid, and a valid target queued before it would be dropped unseen (measured: 19 % of the
        valid targets served under a 5 kHz garbage flood, tests/test_system_faults.py). Each one is
        validated (and a rejection counted); the core keeps the newest valid one.

        Blocks in an rcl wait set (GIL released), which wakes when DDS delivers: measured here,
        about 8 % of a core idle and 30 % at 500 Hz, against 23 % and 40 % for polling direct takes
        every 100 us, with less latency too (benchmarks/README.md).
        """
        taken = ros_io.take_all(self._target_sub, MAX_TARGETS_PER_CYCLE)
        if taken:
            return taken
        waiter.wait(timeout_s)
        return ros_io.take_all(self._target_sub, MAX_TARGETS_PER_CYCLE)

    def _prepare_targets(self, taken) -> list[PreparedTarget]:
        """Validate serialized targets (oldest first): the valid ones, each rejection counted and warned."""
        core = self._core
        # arrival times, staleness and the rate limit run on the monotonic clock (a jump of the node
        # clock, or a paused sim time, must not change them); stamps are checked against the node clock
        now_ns = time.monotonic_ns()
        clock_ns = self.get_clock().now().nanoseconds
        prepared = []
        for raw, _ in taken:
            try:
                stamp_ns, frame_id, position, quaternion = ros_io.pose_stamped_of_cdr(raw)
            except ValueError:
                stamp_ns, frame_id, position, quaternion = 0, "", (math.nan,) * 3, (math.nan,) * 4
            result = core.prepare_target(
                position, quaternion, frame_id, stamp_ns, now_ns, clock_ns
            )
            if isinstance(result, Rejection):
                self._warnings.warning("target", f"rejected a target: {result.value}")
            else:
                prepared.append(result)
        return prepared

    def _answer_joint_state(self, waiter: ros_io.SubscriptionWaiter) -> None:
        """command_trigger joint_state: answer the robot's newest joint state with one command for the
        newest valid target not later than it (FRI style); solve targets as they arrive.

        Only the newest joint state is answered: after a stall the node sends one command, not one
        per missed cycle, so the robot never receives a burst of steps within one of its periods.
        A target stamped for a later robot sample (a perturbation that runs a period ahead) is
        validated and solved when it arrives, between two robot cycles, and used in that sample's
        answer: the answer itself costs no solve.
        """
        taken = ros_io.take_newest(self._joint_state_sub)
        if taken is None:
            waiter.wait(self._core.config.stale_timeout_s)
            taken = ros_io.take_newest(self._joint_state_sub)
        pending = self._pending_targets
        pending += self._prepare_targets(ros_io.take_all(self._target_sub, MAX_TARGETS_PER_CYCLE))
        self._woken_by_targets = taken is None
        if taken is not None:
            self._on_joint_state(taken[0])
            state_ns = ros_io.stamp_ns_of_cdr(taken[0])
            due, early = [], []
            for prepared in pending:
                (
                    early
                    if 0 < prepared.sample.stamp_ns - state_ns <= EARLY_TARGET_HOLD_NS
                    else due
                ).append(prepared)
            if due:
                self._core.use_target(due[-1])  # the newest due one; older ones are superseded
            pending[:] = early
            self._command(answer_every_cycle=True)
        del pending[:-MAX_TARGETS_PER_CYCLE]  # bounded, whatever arrives
        if pending:
            self._core.solve_ahead(pending[-1], time.monotonic_ns())

    def _on_joint_state(self, raw: bytes) -> None:
        try:
            q_measured = dh_from_kuka(self._joint_state_reader.positions(raw))
        except ValueError:
            q_measured = None
        if self._core.on_measurement(q_measured, time.monotonic_ns()) is not None:
            self._warnings.warning(
                "joint_state", "rejected a joint state (missing joints or non-finite)"
            )

    def _command(self, answer_every_cycle: bool = False) -> None:
        """Step the core and publish its command (if any); then take the other inputs.

        The step goes first so that the elbow take (and, answering targets, the joint state take)
        stays off the latency path; they are used from the next step on (one period old at most).
        """
        core = self._core
        command = core.step(time.monotonic_ns(), clock=time.monotonic_ns)
        if command is None and answer_every_cycle:
            command = (
                core.repeat_last_command()
            )  # nothing new (the target of this cycle is not in yet)
        if command is not None:
            q_kuka = kuka_from_dh(command.q)
            self._command_positions[:] = q_kuka
            self._command_cdr.set_stamp(command.stamp_ns)
            self._command_pub.publish(self._command_cdr.to_bytes())
            if self._forward_pub is not None:
                self._forward_pub.publish(ros_io.float64_multi_array(q_kuka))
            if not command.reachable and command.solved:
                self._warnings.warning(
                    "unreachable",
                    f"target not reached, moving to the best pose: {core.last_error}",
                )
        if not answer_every_cycle:
            taken = ros_io.take_newest(self._joint_state_sub)
            if taken is not None:
                self._on_joint_state(taken[0])
        taken = ros_io.take_newest(self._elbow_sub)
        if taken is not None:
            msg = taken[0]
            rejection = core.on_elbow_target(
                ros_io.point_to_array(msg.point),
                msg.header.frame_id,
                ros_io.stamp_to_ns(msg.header.stamp),
                time.monotonic_ns(),
                self.get_clock().now().nanoseconds,
            )
            if rejection is not None:
                self._warnings.warning(
                    "elbow_target", f"rejected an elbow target: {rejection.value}"
                )

    # ------------------------------------------------------------------ diagnostics (executor)
    def _publish_diagnostics(self) -> None:
        level, message, values = self._core.diagnostics()
        values["loop_scheduling"] = self.loop_scheduling
        if not self._loop_thread.is_alive() and not self._stop.is_set():
            level, message = "ERROR", "command loop thread stopped: not commanding"
        self._diagnostics_pub.publish(
            ros_io.diagnostic_array(
                self.get_clock().now().nanoseconds,
                f"{self.get_name()}: command loop",
                "iiwa14",
                level,
                message,
                values,
            )
        )


_PARAMETER_NAMES = frozenset(f.name for f in IKConfig.parameter_fields())


def _unused(msg) -> None:
    """Callback of the directly taken subscriptions; never called (their group never executes)."""


def main(args=None) -> int:
    """Run the node on a SingleThreadedExecutor until Ctrl-C or an external shutdown."""
    rclpy.init(args=args)
    try:
        node = IKNode()
    except ValueError as err:  # invalid parameters: say why and exit non-zero
        print(f"iiwa_ik: invalid parameters: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    except KeyboardInterrupt:  # Ctrl-C while the node starts (the kernels compile or load)
        rclpy.try_shutdown()
        return 0
    prepare_process(
        node.config.realtime_priority, node.get_logger()
    )  # DDS's threads too, not only the loop
    try:
        if (
            node.context.ok()
        ):  # Ctrl-C during start-up (the kernels compile) shuts the context down
            executor = SingleThreadedExecutor(context=node.context)
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
