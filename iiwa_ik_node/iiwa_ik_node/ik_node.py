"""The ``iiwa_ik`` node: desired end-effector poses in, safe joint commands out, in real time.

Subscribes ``/teleop/ee_target`` (geometry_msgs/PoseStamped), ``/teleop/elbow_target``
(geometry_msgs/PointStamped, optional) and ``/joint_states`` (sensor_msgs/JointState, measured);
publishes ``/iiwa/joint_command`` (sensor_msgs/JointState, stamped with the target's stamp),
optionally ``/forward_position_controller/commands`` (std_msgs/Float64MultiArray) and
``/iiwa_ik/diagnostics`` (diagnostic_msgs/DiagnosticArray).

Threads: the command loop runs in its own thread. It waits on the target subscription (an rcl wait
set, no executor) for at most one command period, takes the newest target directly, runs
:meth:`IKCore.step` and publishes, then takes the newest elbow target and joint state. The executor (spun in :func:`main`)
serves only parameters and the diagnostics timer. Joint topics use KUKA's joint convention; the
core works in the DH convention: :func:`kuka_from_dh` / :func:`dh_from_kuka` convert here.
"""
from __future__ import annotations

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

from . import ros_io, solvers
from .ik_core import IKConfig, IKCore, coerce_parameter_values, config_from_parameters
from .kinematics import JOINT_NAMES, dh_from_kuka, kuka_from_dh

TARGET_TOPIC = "/teleop/ee_target"
ELBOW_TARGET_TOPIC = "/teleop/elbow_target"
JOINT_STATE_TOPIC = "/joint_states"
COMMAND_TOPIC = "/iiwa/joint_command"
FORWARD_COMMAND_TOPIC = "/forward_position_controller/commands"
DIAGNOSTICS_TOPIC = "/iiwa_ik/diagnostics"
WARN_THROTTLE_S = 1.0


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
            descriptor = ParameterDescriptor(description=f.metadata["description"], read_only=f.metadata["read_only"],
                                             dynamic_typing=isinstance(f.default, float))
            try:
                self.declare_parameter(f.name, f.default, descriptor)
            except InvalidParameterTypeException as err:
                raise ValueError(f"{f.name}: {err}") from err
        config = config_from_parameters(
            {f.name: self.get_parameter(f.name).value for f in IKConfig.parameter_fields()})
        self._core = IKCore(config)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        qos = ros_io.realtime_qos(config.qos_reliability, config.qos_depth)
        direct = ros_io.DirectTakeCallbackGroup()  # taken by the command loop, never by the executor
        self._target_sub = self.create_subscription(PoseStamped, TARGET_TOPIC, _unused, qos,
                                                    callback_group=direct)
        self._elbow_sub = self.create_subscription(PointStamped, ELBOW_TARGET_TOPIC, _unused, qos,
                                                   callback_group=direct)
        self._joint_state_sub = self.create_subscription(JointState, JOINT_STATE_TOPIC, _unused, qos,
                                                         callback_group=direct)
        self._command_pub = self.create_publisher(JointState, COMMAND_TOPIC, qos)
        # ros2_control's forward command controller subscribes reliably: a best-effort publisher would not match.
        self._forward_pub = (self.create_publisher(Float64MultiArray, FORWARD_COMMAND_TOPIC,
                                                   ros_io.RELIABLE_REALTIME_QOS)
                             if config.publish_forward_commands else None)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, ros_io.DIAGNOSTICS_QOS)
        self._diagnostics_timer = self.create_timer(1.0 / config.diagnostics_rate_hz, self._publish_diagnostics)

        solvers.warm_up(config.model)  # compile the kernels before the first target, not at it
        self._stop = threading.Event()
        self._loop_thread = threading.Thread(target=self._command_loop, name=f"{node_name}_command_loop",
                                             daemon=True)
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
        waiter = None  # owned by this thread
        while not self._stop.is_set():
            try:
                if waiter is None:
                    waiter = ros_io.SubscriptionWaiter(self._target_sub, self.context)
                self._cycle(self._wait_for_target(waiter, self._core.config.command_period_s))
            except Exception as err:  # noqa: BLE001 - the loop must keep serving whatever happens
                if self._stop.is_set() or not self.context.ok():
                    return  # the node is being destroyed or the context shut down
                self._core.counters["loop_errors"] += 1
                self.get_logger().error(f"command loop: {type(err).__name__}: {err}",
                                        throttle_duration_sec=WARN_THROTTLE_S)
                self._stop.wait(self._core.config.command_period_s)  # no hot loop on a persistent error

    def _wait_for_target(self, waiter: ros_io.SubscriptionWaiter, timeout_s: float):
        """The newest target ``(msg, info)`` as soon as one is queued, or None after ``timeout_s``.

        Blocks in an rcl wait set (GIL released), which wakes when DDS delivers: measured here,
        about 8 % of a core idle and 30 % at 500 Hz, against 23 % and 40 % for polling direct takes
        every 100 us, with less latency too (benchmarks/README.md).
        """
        taken = ros_io.take_newest(self._target_sub)
        if taken is not None:
            return taken
        waiter.wait(timeout_s)
        return ros_io.take_newest(self._target_sub)

    def _cycle(self, target) -> None:
        """Step the core on the newest target (if any) and publish; then take the other inputs.

        The target goes first so that the joint state and elbow takes stay off the latency path;
        they are used from the next step on (one period old at most).
        """
        core = self._core
        # arrival times, staleness and the rate limit run on the monotonic clock (a jump of the node
        # clock, or a paused sim time, must not change them); stamps are checked against the node clock
        now_ns = time.monotonic_ns()
        clock_ns = self.get_clock().now().nanoseconds
        if target is not None:
            msg = target[0]
            position, quaternion = ros_io.pose_to_arrays(msg.pose)
            rejection = core.on_target(position, quaternion, msg.header.frame_id,
                                       ros_io.stamp_to_ns(msg.header.stamp), now_ns, clock_ns)
            if rejection is not None:
                self.get_logger().warning(f"rejected a target: {rejection.value}",
                                          throttle_duration_sec=WARN_THROTTLE_S)
        command = core.step(now_ns, clock=time.monotonic_ns)
        if command is not None:
            q_kuka = kuka_from_dh(command.q)
            self._command_pub.publish(ros_io.joint_state(JOINT_NAMES, q_kuka, command.stamp_ns))
            if self._forward_pub is not None:
                self._forward_pub.publish(ros_io.float64_multi_array(q_kuka))
            if not command.reachable and command.solved:
                self.get_logger().warning(f"target not reached, moving to the best pose: {core.last_error}",
                                          throttle_duration_sec=WARN_THROTTLE_S)
        taken = ros_io.take_newest(self._joint_state_sub)
        if taken is not None:
            try:
                q_measured = dh_from_kuka(ros_io.joint_positions(taken[0], JOINT_NAMES))
            except ValueError:
                q_measured = None
            if core.on_measurement(q_measured, time.monotonic_ns()) is not None:
                self.get_logger().warning("rejected a joint state (missing joints or non-finite)",
                                          throttle_duration_sec=WARN_THROTTLE_S)
        taken = ros_io.take_newest(self._elbow_sub)
        if taken is not None:
            msg = taken[0]
            rejection = core.on_elbow_target(ros_io.point_to_array(msg.point), msg.header.frame_id,
                                             ros_io.stamp_to_ns(msg.header.stamp), time.monotonic_ns(), clock_ns)
            if rejection is not None:
                self.get_logger().warning(f"rejected an elbow target: {rejection.value}",
                                          throttle_duration_sec=WARN_THROTTLE_S)

    # ------------------------------------------------------------------ diagnostics (executor)
    def _publish_diagnostics(self) -> None:
        level, message, values = self._core.diagnostics()
        if not self._loop_thread.is_alive() and not self._stop.is_set():
            level, message = "ERROR", "command loop thread stopped: not commanding"
        self._diagnostics_pub.publish(ros_io.diagnostic_array(
            self.get_clock().now().nanoseconds, f"{self.get_name()}: command loop", "iiwa14", level, message,
            values))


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
    try:
        if node.context.ok():  # Ctrl-C during start-up (the kernels compile) shuts the context down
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
