"""The ``sim_bridge`` node: a simulated iiwa behind an FRI-like session, with a hand on its handle.

Two interface profiles (``interface_profile``): ``fri`` (below) and ``lbr_stack``, after
lbr_fri_ros2_stack's ros2_control interface (:mod:`.lbr_stack`): it subscribes
``forward_position_controller/commands`` (std_msgs/Float64MultiArray, 7 positions in the order
of ``joint_names``, KUKA convention; reliable keep-last 10 as ros2_controllers' forward command
controller; taken directly by the loop at controller updates, the newest with 7 values) and
publishes at every controller update (``controller_update_rate_hz``) ``joint_states``
(measured positions, their finite difference, the low-passed external torque) and
``force_torque_broadcaster/wrench`` (WrenchStamped, the stack's estimate in ``flange_frame``),
stamped with the sample time; ``iiwa/fri_state``, the ground truth and the diagnostics as in the
fri profile; service ``~/restart`` (std_srvs/Trigger: after a stop of the stack's command guard,
what restarting the robot app on the smartPAD does). No ``iiwa/ee_pose``, ``iiwa/ee_wrench``,
``iiwa/commanded_joint_states`` nor ``iiwa/joint_command`` there; no lock-step.

fri profile: subscribes ``/iiwa/joint_command`` (sensor_msgs/JointState, KUKA convention, best
effort keep-last 1, taken directly by the loop); publishes every period ``/joint_states``
(position, velocity, effort = external joint torque ``J^T F``, KUKA convention), ``/iiwa/ee_pose``
(PoseStamped, FK of the measured joints) and ``/iiwa/ee_wrench`` (WrenchStamped: measured force of
the hand on the robot, base frame, torque zero) and ``/iiwa/commanded_joint_states`` (JointState,
position only: the joint position the servos are commanded to at the sample, i.e. the FRI session's
reference, FRI's commanded joint position, published first), all four with the same stamp, the
sample time ``t_0 + k * period_s`` (``t_0`` = node clock when the loop starts); ``/iiwa/fri_state``
(DiagnosticArray, on every change and at 10 Hz), ``/sim_bridge/ground_truth`` (std_msgs/String,
JSON, transient local: at start and when the rest position is set) and ``/sim_bridge/diagnostics``
(loop timing, 1 Hz). Service ``/iiwa/start_commanding`` (std_srvs/Trigger) restarts commanding.

Threads: the cyclic loop (:class:`~iiwa_common.cyclic_node.CyclicNode`) runs in its own thread,
paced on the monotonic clock like FRI itself (:class:`~iiwa_common.pacer.Pacer`: it sleeps until
``spin_wait_s`` before each deadline and busy-waits the rest): publish the state of this sample,
take the newest command, step to the next sample. The loop thread runs with a timer slack of 1 ns
and, if ``realtime_priority`` > 0, SCHED_FIFO. A late loop runs the missed periods back to back,
so every stamp of the grid is published; more than ``MAX_CATCH_UP_PERIODS`` behind, it skips
ahead (a gap, counted in ``skipped_periods``), and the robot and the hand run the skipped periods
on the reference in force (``SimCore.advance``): each published state belongs to its stamp. The
loop also sends the 10 Hz / 1 Hz reports, so that no executor wake-up adds jitter to it; the
executor serves only the service. ``main`` sets the GIL switch interval to 0.2 ms
(``realtime.prepare_process``) so that a service call holds the loop off for at most that. A
cycle that raises is counted and shows as ERROR in the diagnostics; the loop goes on.

Logs: the start line (:meth:`~iiwa_common.cyclic_node.CyclicNode.log_start`), every change of
the session state (INFO) and every safety stop with its reason, period and detail (ERROR, the
loop's throttled log), all from the loop when it publishes a changed FRI state.

Commands are taken as bytes and their positions read in place (``cdr.JointStateCdrReader``).
Publishing: the three per-period messages are serialized once (``cdr.CdrTemplate``); each
period writes the numbers and the stamp into those bytes (one compiled call,
``sim_core.write_topic_values``) and publishes the bytes, which skips rclpy's conversion of a
Python message.

Lock-step (``lock_step_timeout_s`` > 0): while commanding, each period waits for the client's
answer to the sample just published (up to that long) before the robot steps; the loop never skips
ahead (late periods run back to back, as fast as the client answers) and the guard counts time in
periods, so what the robot does depends on what the client sent, not on how the machine scheduled
the processes. The stamps stay on the grid ``t_0 + k * period_s`` and fall behind the node clock
while the loop is late. There is no ``/clock``.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from iiwa_common import cdr, direct_take, ros_io
from iiwa_common.cyclic_node import CyclicNode, run_node
from iiwa_common.kinematics import N_JOINTS, dh_from_kuka, kuka_from_dh
from iiwa_common.pacer import LoopTiming, Pacer
from iiwa_common.parameters import declare_config

from .lbr_stack import write_readout_values
from .sim_core import SimConfig, SimCore, SimSample, compile_kernels, write_topic_values

# Relative: in the node's namespace (in the root namespace, the absolute names of the notes).
COMMAND_TOPIC = "iiwa/joint_command"
JOINT_STATE_TOPIC = "joint_states"
EE_POSE_TOPIC = "iiwa/ee_pose"
COMMANDED_TOPIC = "iiwa/commanded_joint_states"
EE_WRENCH_TOPIC = "iiwa/ee_wrench"
FRI_STATE_TOPIC = "iiwa/fri_state"
GROUND_TRUTH_TOPIC = "sim_bridge/ground_truth"
DIAGNOSTICS_TOPIC = "sim_bridge/diagnostics"
START_SERVICE = "iiwa/start_commanding"
# lbr_stack profile
FORWARD_COMMAND_TOPIC = "forward_position_controller/commands"
STACK_WRENCH_TOPIC = "force_torque_broadcaster/wrench"
RESTART_SERVICE = "~/restart"
#: ros2_controllers' forward command controller subscribes with SystemDefaultsQoS: reliable,
#: keep-last 10, volatile (a best-effort publisher does not connect)
FORWARD_COMMAND_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
FRI_STATE_RATE_HZ = 10.0
DIAGNOSTICS_RATE_HZ = 1.0
MAX_CATCH_UP_PERIODS = 20
NEVER_SKIP = 1 << 62
#: how often a lock-step wait for the client's answer looks whether the node is asked to stop [s]
STOP_CHECK_S = 0.05
#: Ground truth: reliable, transient local, depth 1, so that a late recorder still gets it.
GROUND_TRUTH_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: Loop jitter budget [ns]: the diagnostics count the intervals that miss the period by more.
PERIOD_ERROR_BUDGET_NS = 200_000
_TIMING_WINDOW = 1 << 14  # samples of loop timing kept for the diagnostics (16 s at 1 kHz)


class SimBridgeNode(CyclicNode):
    """Simulated iiwa with FRI session and hand; :class:`SimCore` has the logic, this the messages.

    Constructed as a :class:`~iiwa_common.cyclic_node.CyclicNode` (``node_name``
    'sim_bridge'); ``ValueError`` names a parameter that is invalid or unknown.
    """

    def __init__(self, node_name: str = "sim_bridge", **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        config = declare_config(self, SimConfig)  # read-only parameters; unknown names refused
        compile_kernels(config)  # here, not in the first periods of the loop
        self._config = config
        self._core = SimCore(config)
        self._period_ns = int(round(config.period_s * 1e9))
        #: the loop's deadlines; sample k is due k periods after the loop's start
        self._lock_step = config.lock_step_timeout_s > 0.0
        self.pacer = Pacer(
            self._period_ns,
            # lock-step: every period runs, however late (the client sets the pace)
            max_catch_up=NEVER_SKIP if self._lock_step else MAX_CATCH_UP_PERIODS,
            spin_ns=int(config.spin_wait_s * 1e9),
        )
        self.timing = LoopTiming(
            self.pacer, window=_TIMING_WINDOW, period_error_budget_ns=PERIOD_ERROR_BUDGET_NS
        )

        qos = ros_io.realtime_qos("reliable", config.qos_depth)
        self._stack = config.stack is not None
        self._joint_state_pub = self.create_publisher(JointState, JOINT_STATE_TOPIC, qos)
        joint_state_cdr = cdr.joint_state_template(config.joint_names)
        joint_state_views = tuple(
            joint_state_cdr.view(name) for name in ("position", "velocity", "effort")
        )
        if self._stack:
            self._build_stack_interface(qos, joint_state_cdr, joint_state_views)
        else:
            self._build_fri_interface(qos, joint_state_cdr, joint_state_views)
        self._fri_pub = self.create_publisher(DiagnosticArray, FRI_STATE_TOPIC, qos)
        self._truth_pub = self.create_publisher(String, GROUND_TRUTH_TOPIC, GROUND_TRUTH_QOS)
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS_TOPIC, ros_io.DIAGNOSTICS_QOS
        )
        service, on_request = (
            (RESTART_SERVICE, self._on_restart)
            if self._stack
            else (START_SERVICE, self._on_start_commanding)
        )
        self._service = self.create_service(Trigger, service, on_request)
        self._start_service_name = self.resolve_service_name(service)
        # the 10 Hz and 1 Hz reports are sent by the loop: an executor timer's wake-up would hold
        # the GIL, jitter of the loop
        self._fri_state_every = max(1, round(1.0 / (FRI_STATE_RATE_HZ * config.period_s)))
        self._diagnostics_every = max(1, round(1.0 / (DIAGNOSTICS_RATE_HZ * config.period_s)))

        self._published_fri_version = -1
        self._fri_state_cdr: cdr.CdrTemplate | None = None
        self._published_truth_version = -1
        self._publish_ground_truth()

        self._t0_stamp_ns = 0  # node clock at the loop's start: the stamp of sample 0
        self._last_applied_ns = 0  # when the last command the FRI session applied was taken
        self._commands_applied = 0
        self._logged_transitions = 0
        profile_fields = (
            ("controller_update_rate_hz", "joint_position_tau_s", "ft_update_rate_hz")
            if self._stack
            else ("command_timeout_periods",)
        )
        self.log_start(
            "interface_profile",
            "period_s",
            "auto_start_commanding",
            *profile_fields,
            "joint_stiffness_nm_per_rad",
            "qos_depth",
            mode="lock-step" if self._lock_step else "real time",
        )
        self.start_loop(self._cycle, name="FRI loop", realtime_priority=config.realtime_priority)

    def _build_fri_interface(
        self, qos: QoSProfile, joint_state_cdr: cdr.CdrTemplate, joint_state_views: tuple
    ) -> None:
        """Make the fri profile's command subscription, per-period publishers and messages."""
        config = self._config
        # taken by the loop as bytes, the positions read in place
        self._command_sub = self.create_direct_subscription(
            JointState, COMMAND_TOPIC, ros_io.REALTIME_QOS, raw=True
        )
        self._command_reader = cdr.JointStateCdrReader(config.joint_names)
        self._commanded_pub = self.create_publisher(JointState, COMMANDED_TOPIC, qos)
        self._pose_pub = self.create_publisher(PoseStamped, EE_POSE_TOPIC, qos)
        self._wrench_pub = self.create_publisher(WrenchStamped, EE_WRENCH_TOPIC, qos)
        # the per-period messages, serialized once; each period rewrites their numbers and stamps
        pose, wrench = PoseStamped(), WrenchStamped()
        pose.header.frame_id = wrench.header.frame_id = config.base_frame
        pose_cdr, wrench_cdr = cdr.CdrTemplate(pose), cdr.CdrTemplate(wrench)
        commanded_cdr = cdr.joint_state_template(config.joint_names, ("position",))
        self._commanded_positions = commanded_cdr.view("position")
        # the reference first: a client that answers /joint_states then has it
        self._sample_streams = (
            (commanded_cdr, self._commanded_pub),
            (joint_state_cdr, self._joint_state_pub),
            (pose_cdr, self._pose_pub),
            (wrench_cdr, self._wrench_pub),
        )
        self._sample_views = (
            *joint_state_views,
            pose_cdr.view("pose"),
            wrench_cdr.view("wrench.force"),
        )

    def _build_stack_interface(
        self, qos: QoSProfile, joint_state_cdr: cdr.CdrTemplate, joint_state_views: tuple
    ) -> None:
        """Make the lbr_stack profile's forward command subscription, broadcasters, messages."""
        # taken by the loop at controller updates (deserialized: 100 Hz)
        self._command_sub = self.create_direct_subscription(
            Float64MultiArray, FORWARD_COMMAND_TOPIC, FORWARD_COMMAND_QOS
        )
        self._wrench_pub = self.create_publisher(WrenchStamped, STACK_WRENCH_TOPIC, qos)
        wrench = WrenchStamped()
        wrench.header.frame_id = self._config.wrench_frame
        wrench_cdr = cdr.CdrTemplate(wrench)
        self._sample_streams = (
            (joint_state_cdr, self._joint_state_pub),
            (wrench_cdr, self._wrench_pub),
        )
        self._sample_views = (*joint_state_views, wrench_cdr.view("wrench"))

    @property
    def core(self) -> SimCore:
        """The simulation core (robot, FRI session, hand)."""
        return self._core

    # ------------------------------------------------------------------ cyclic loop (own thread)
    def loop_begin(self) -> None:
        """Start the grid now; sample 0 is the state now, the loop publishes from sample 1 on."""
        self.timing.mark_cpu()
        # a wait set belongs to the thread that waits on it
        self._command_waiter = direct_take.SubscriptionWaiter(self._command_sub, self.context)
        self._last_applied_ns = self.pacer.start(first_tick=1)
        self._t0_stamp_ns = self.get_clock().now().nanoseconds
        # The state of sample k is computed in period k - 1 and published first thing at its time:
        # the client's answer then starts at the deadline instead of after a step. A command taken
        # in period k drives the servos from t_k on (FRI: a command acts from the cycle it arrives
        # in).
        self._write_sample(self._core.step(None, True, 0.0))

    def _cycle(self) -> None:
        """Run period k: wait for its time, publish sample k, take the command, step to k + 1."""
        pacer, core = self.pacer, self._core
        pacer.wait()
        k = pacer.tick
        if pacer.skipped_now:
            # skipped ahead: the robot and the hand went on meanwhile (simulated time is the
            # stamps' time), on the reference in force
            self._write_sample(core.advance(pacer.skipped_now))
        stamp_ns = self._t0_stamp_ns + k * self._period_ns
        # fri: every period; lbr_stack: the controller updates publish, and take the command
        due = core.controller_update_due()
        if due:
            self._publish_sample(stamp_ns)
        if self._lock_step and core.fri.commanding:
            # the robot steps when the client has answered: time is counted in periods
            command = self._take_command(self._config.lock_step_timeout_s)
            taken_ns = time.monotonic_ns()
            sample = core.step(command, True, None)
        else:
            command = self._take_command() if due else None
            # the guard's time between applied commands runs from take to take: a stall between
            # the wake-up and the take (in the publish, say) lets the client move on meanwhile
            taken_ns = time.monotonic_ns()
            sample = core.step(command, pacer.on_time, (taken_ns - self._last_applied_ns) * 1e-9)
        applied = core.fri.counters["commands_applied"]
        if applied != self._commands_applied:
            self._commands_applied = applied
            self._last_applied_ns = taken_ns
        self._write_sample(sample)
        self.timing.add(pacer.deadline_ns, pacer.wake_ns, time.monotonic_ns() - pacer.wake_ns)
        # reports after the timing record: they cost a cycle once in a while, not every period
        if core.fri.version != self._published_fri_version or k % self._fri_state_every == 0:
            self._publish_fri_state(stamp_ns)
        if core.ground_truth_version != self._published_truth_version:
            self._publish_ground_truth()
        if k % self._diagnostics_every == 0:
            self._publish_diagnostics()

    def _take_command(self, wait_s: float = 0.0) -> np.ndarray | None:
        """Take the newest command, in DH (NaN if malformed: the guard stops on it), or None.

        With ``wait_s`` > 0, wait up to that long for one to arrive. lbr_stack: the newest forward
        command of 7 values (the forward controller refuses the others: warned, throttled).
        """
        if self._stack:
            return self._take_forward_command()
        taken = direct_take.take_newest(self._command_sub)
        deadline_ns = time.monotonic_ns() + int(wait_s * 1e9)
        while (
            taken is None
            and not self.stopping
            and (remaining_ns := deadline_ns - time.monotonic_ns()) > 0
        ):
            # in slices: a node asked to stop does not wait out the whole timeout
            self._command_waiter.wait(min(remaining_ns * 1e-9, STOP_CHECK_S))
            taken = direct_take.take_newest(self._command_sub)
        if taken is None:
            return None
        try:
            return dh_from_kuka(self._command_reader.positions(taken[0]))
        except ValueError as err:
            self.loop_log.warning("command", f"malformed joint command: {err}")
            return np.full(len(self._config.joint_names), np.nan)

    def _take_forward_command(self) -> np.ndarray | None:
        """Take the newest valid forward command, in DH, or None (lbr_stack)."""
        newest = None
        for msg, _ in direct_take.take_all(self._command_sub):
            values = np.asarray(msg.data, dtype=np.float64)
            if values.shape == (N_JOINTS,):
                newest = values
            else:
                self.loop_log.warning(
                    "command",
                    f"forward command of {values.size} values ignored: {N_JOINTS} expected",
                )
        return None if newest is None else dh_from_kuka(newest)

    def _write_sample(self, sample: SimSample) -> None:
        """Write ``sample`` and the session's reference into the serialized per-period messages.

        lbr_stack: at controller updates, what the stack's broadcasters publish.
        """
        core = self._core
        if core.stack is not None:
            if core.controller_update_due():
                write_readout_values(core.stack.readout, *self._sample_views)
            return
        write_topic_values(sample, *self._sample_views)
        # the reference the session holds from now to the next sample's take
        self._commanded_positions[:] = kuka_from_dh(core.fri.reference)

    def _publish_sample(self, stamp_ns: int) -> None:
        """Publish the written per-period messages, all stamped ``stamp_ns``."""
        for template, publisher in self._sample_streams:
            template.set_stamp(stamp_ns)
            publisher.publish(template.to_bytes())

    # ------------------------------------------------------------------ reports (loop thread)
    def _publish_fri_state(self, stamp_ns: int) -> None:
        """Publish the FRI state (10 Hz and on every change).

        Serialized again when it changed, else the same bytes with a new stamp (a DiagnosticArray
        built in Python makes a slow period of the loop).
        """
        if self._core.fri.version != self._published_fri_version or self._fri_state_cdr is None:
            version, state, values = self._core.fri_status()
            self._published_fri_version = version
            self._log_session()
            stopped = values["last_stop_reason"] and values["commanding"] == "false"
            self._fri_state_cdr = cdr.CdrTemplate(
                ros_io.diagnostic_array(
                    stamp_ns, "fri", "iiwa14_sim", "WARN" if stopped else "OK", state, values
                )
            )
        self._fri_state_cdr.set_stamp(stamp_ns)
        self._fri_pub.publish(self._fri_state_cdr.to_bytes())

    def _log_session(self) -> None:
        """Log each change of the session state (INFO) and each safety stop (ERROR, throttled)."""
        self._logged_transitions, transitions, detail = self._core.transitions_since(
            self._logged_transitions
        )
        for period, before, after, reason in transitions:
            if not reason:
                self.get_logger().info(f"FRI session: {before.name} -> {after.name}")
                continue
            self.loop_log.error(
                "safety_stop",
                f"FRI safety stop: {reason} at period {period}"
                f"{': ' + detail if detail else ''}; {before.name} -> {after.name}, holding the "
                f"measured position until {self._start_service_name} restarts commanding",
            )

    def _publish_ground_truth(self) -> None:
        self._published_truth_version = self._core.ground_truth_version
        self._truth_pub.publish(String(data=json.dumps(self._core.ground_truth())))

    def _publish_diagnostics(self) -> None:
        values = self.timing.summary_and_reset()
        values.update(
            self._core.fri.counters,
            **(self._core.stack.counters if self._core.stack is not None else {}),
            loop_scheduling=self.loop_scheduling,
            loop_timer_slack=self.loop_timer_slack,
        )
        self.publish_status(
            self._diagnostics_pub, "FRI loop", "iiwa14_sim", "OK", "running", values
        )

    # ------------------------------------------------------------------ executor side
    def _on_start_commanding(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        response.success, response.message = self._core.request_commanding()
        return response

    def _on_restart(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        response.success, response.message = self._core.restart()
        return response


def main(args=None) -> int:
    """Run the node until Ctrl-C or an external shutdown (``cyclic_node.run_node``)."""
    return run_node(SimBridgeNode, "sim_bridge", args)


if __name__ == "__main__":
    sys.exit(main())
