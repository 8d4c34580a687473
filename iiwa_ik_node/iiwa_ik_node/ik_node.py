"""The ``iiwa_ik`` node: desired end-effector poses in, safe joint commands out, in real time.

Subscribes ``/teleop/ee_target`` (geometry_msgs/PoseStamped), ``/teleop/elbow_target``
(geometry_msgs/PointStamped, optional), ``/joint_states`` (sensor_msgs/JointState, measured) and
``/iiwa/commanded_joint_states`` (JointState, the position the robot has applied, optional: with
it each command is also bounded against what the robot holds, ``ik_core``'s module notes);
publishes ``/iiwa/joint_command`` (sensor_msgs/JointState, stamped with the target's stamp),
optionally ``/forward_position_controller/commands`` (std_msgs/Float64MultiArray) and
``/iiwa_ik/diagnostics`` (diagnostic_msgs/DiagnosticArray).

Topic names are relative (those above in the root namespace): ``-r __ns:=/lbr`` with
``joint_names`` (lbr_A1 .. lbr_A7) and ``frame_id`` (lbr_link_0) puts the node beside
lbr_fri_ros2_stack. Joint states are read by name; commands carry the names in that order.

Threads: the command loop runs in its own thread (:class:`~iiwa_common.cyclic_node.CyclicNode`).
It waits on the target subscription (an rcl wait set, no executor) for at most one command
period, takes every queued target directly (each is validated; the newest valid one counts), runs
:meth:`IKCore.step` and publishes, then takes the newest elbow target and joint state. With
``command_trigger: joint_state`` it waits on joint states and targets: it answers each joint
state with one command and solves a target that arrives between two states right away
(:meth:`IKCore.solve_ahead`). A cycle that raises is counted (``loop_errors``), shows as ERROR in
the diagnostics, and the loop goes on after a command period. The executor (spun in :func:`main`)
serves only parameters and the diagnostics timer. Joint topics use KUKA's joint convention; the
core works in the DH convention: :func:`kuka_from_dh` / :func:`dh_from_kuka` convert here.

Logs: from the loop, through its throttled log (at most one line per second and kind), one line
per change of the core's state (waiting for a target or for joint states, tracking, holding a
stale target, diverged, measured outside limits) and per re-seed.
"""

from __future__ import annotations

import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from iiwa_common import cdr, direct_take, ros_io
from iiwa_common.cyclic_node import CyclicNode, run_node
from iiwa_common.kinematics import dh_from_kuka, kuka_from_dh
from iiwa_common.parameters import declare_config

from . import solvers
from .ik_core import Command, IKConfig, IKCore, PreparedTarget, Rejection, Status

# Relative: in the node's namespace (``-r __ns:=/lbr`` puts them all under /lbr); in the root
# namespace they are the absolute names below with a leading slash.
TARGET_TOPIC = "teleop/ee_target"
ELBOW_TARGET_TOPIC = "teleop/elbow_target"
JOINT_STATE_TOPIC = "joint_states"
#: the joint position the robot has applied (the simulator's FRI commanded position), optional
COMMANDED_TOPIC = "iiwa/commanded_joint_states"
COMMAND_TOPIC = "iiwa/joint_command"
FORWARD_COMMAND_TOPIC = "forward_position_controller/commands"
DIAGNOSTICS_TOPIC = "iiwa_ik/diagnostics"
#: Most targets validated in one cycle (a flood cannot hold the loop off the command for long).
MAX_TARGETS_PER_CYCLE = 32
#: command_trigger joint_state: a target stamped up to this far after the answered joint state is
#: kept for a later state's answer (further ahead, it goes to validation at once, which may reject
#: it).
EARLY_TARGET_HOLD_NS = 50_000_000
#: states of a working node, logged as information; the others are warnings (or errors)
_ROUTINE_STATES = frozenset(
    {
        Status.WAITING_FOR_TARGET,
        Status.WAITING_FOR_JOINT_STATE,
        Status.TRACKING,
        Status.HOLDING_STALE,
    }
)


class IKNode(CyclicNode):
    """Real-time IK node; all logic is in :class:`IKCore`, this class moves messages.

    Constructed as a :class:`~iiwa_common.cyclic_node.CyclicNode` (``node_name`` 'iiwa_ik'). An
    invalid parameter (an override, say) raises ``ValueError`` naming it.
    """

    def __init__(self, node_name: str = "iiwa_ik", **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        config = declare_config(self, IKConfig, on_change=self._use_config)
        self._core = IKCore(config)

        qos = ros_io.realtime_qos(config.qos_reliability, config.qos_depth)
        # all three taken by the command loop; targets as bytes, read in place
        # (cdr.pose_stamped_of_cdr)
        self._target_sub = self.create_direct_subscription(
            PoseStamped, TARGET_TOPIC, qos, raw=True
        )
        self._elbow_sub = self.create_direct_subscription(PointStamped, ELBOW_TARGET_TOPIC, qos)
        # joint states taken raw and commands published from a CDR template: the per-cycle message
        # conversions are the largest Python cost of the loop after the solve
        self._joint_state_sub = self.create_direct_subscription(
            JointState, JOINT_STATE_TOPIC, qos, raw=True
        )
        self._commanded_sub = self.create_direct_subscription(
            JointState, COMMANDED_TOPIC, qos, raw=True
        )
        self._joint_state_reader = cdr.JointStateCdrReader(config.joint_names)
        self._command_pub = self.create_publisher(JointState, COMMAND_TOPIC, qos)
        self._command_cdr = cdr.joint_state_template(config.joint_names, ("position",))
        self._command_positions = self._command_cdr.view("position")
        # ros2_control's forward command controller subscribes reliably: a best-effort publisher
        # would not match.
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
        # command_trigger joint_state: the targets not yet answered; whether the loop last woke
        # for targets (not for a robot state); its waiters
        self._pending_targets: list[PreparedTarget] = []
        self._woken_by_targets = False
        self._waiters: tuple[direct_take.SubscriptionWaiter, ...] = ()  # made by the loop thread
        self._logged_status: Status | None = None  # the core's state the log last spoke of
        self._logged_reseeds = 0
        answers_joint_states = config.command_trigger == "joint_state"  # read-only parameter
        self.start_loop(
            self._answer_cycle if answers_joint_states else self._command_cycle,
            name="command loop",
            realtime_priority=config.realtime_priority,
            error_pause_s=config.command_period_s,
        )
        self.log_start("method", "command_trigger", "command_period_s", "qos_reliability")

    @property
    def core(self) -> IKCore:
        """The command core (counters, status, last command)."""
        return self._core

    @property
    def config(self) -> IKConfig:
        """The configuration in force."""
        return self._core.config

    # ------------------------------------------------------------------ parameters
    def _use_config(self, config: IKConfig) -> None:
        """Swap in a changed config, validated as a whole (declare_config's on_change)."""
        self._core.config = config  # one reference assignment: the loop reads it once per step

    # ------------------------------------------------------------------ command loop (own thread)
    def loop_begin(self) -> None:
        """Make the waiters of the loop thread (a wait set is used by one thread only)."""
        self._waiters = (
            direct_take.SubscriptionWaiter(self._target_sub, self.context),
            direct_take.SubscriptionWaiter(self._joint_state_sub, self.context, self._target_sub),
            direct_take.SubscriptionWaiter(self._joint_state_sub, self.context),
        )

    def _command_cycle(self) -> None:
        """command_trigger target: wait for targets (one command period at most), then command."""
        for prepared in self._prepare_targets(
            self._wait_for_targets(self._waiters[0], self._core.config.command_period_s)
        ):
            self._core.use_target(prepared)  # the newest valid one counts
        self._command()

    def _answer_cycle(self) -> None:
        """command_trigger joint_state: answer the next robot state, solving targets meanwhile."""
        # wake for targets once per robot cycle: a flood of targets then costs one batch per robot
        # state, not a wake-up each
        self._answer_joint_state(self._waiters[2] if self._woken_by_targets else self._waiters[1])

    def _wait_for_targets(self, waiter: direct_take.SubscriptionWaiter, timeout_s: float) -> list:
        """Take every queued target as soon as one is queued; ``[]`` after ``timeout_s``.

        Returns ``[(raw, info), ...]``, oldest first, at most ``MAX_TARGETS_PER_CYCLE``. All of
        them, not only the newest: under a stream of invalid targets the newest is mostly invalid,
        and a valid target queued before it would be dropped unseen. Each one is validated (and a
        rejection counted); the core keeps the newest valid one.

        Blocks in an rcl wait set (GIL released), which wakes when DDS delivers: less CPU and
        latency than polling direct takes.
        """
        taken = direct_take.take_all(self._target_sub, MAX_TARGETS_PER_CYCLE)
        if taken:
            return taken
        waiter.wait(timeout_s)
        return direct_take.take_all(self._target_sub, MAX_TARGETS_PER_CYCLE)

    def _prepare_targets(self, taken) -> list[PreparedTarget]:
        """Validate serialized targets (oldest first); return the valid ones.

        Each rejection is counted (by the core) and warned (throttled).
        """
        core = self._core
        # arrival times, staleness and the rate limit run on the monotonic clock (a jump of the
        # node clock, or a paused sim time, must not change them); stamps are checked against the
        # node clock
        now_ns = time.monotonic_ns()
        clock_ns = self.get_clock().now().nanoseconds
        prepared = []
        for raw, _ in taken:
            try:
                stamp_ns, frame_id, position, quaternion = cdr.pose_stamped_of_cdr(raw)
            except ValueError:
                stamp_ns, frame_id, position, quaternion = 0, "", (math.nan,) * 3, (math.nan,) * 4
            result = core.prepare_target(
                position, quaternion, frame_id, stamp_ns, now_ns, clock_ns
            )
            if isinstance(result, Rejection):
                self.loop_log.warning("target", f"rejected a target: {result.value}")
            else:
                prepared.append(result)
        return prepared

    def _answer_joint_state(self, waiter: direct_take.SubscriptionWaiter) -> None:
        """Answer the robot's newest joint state with one command; solve targets as they arrive.

        The command is for the newest valid target not later than the state (FRI style). Only the
        newest joint state is answered: after a stall the node sends one command, not one per
        missed cycle, so the robot never receives a burst of steps within one of its periods. A
        target stamped for a later robot sample (a perturbation that runs a period ahead) is
        validated and solved when it arrives, between two robot cycles, and used in that sample's
        answer: the answer itself costs no solve.
        """
        taken = direct_take.take_newest(self._joint_state_sub)
        if taken is None:
            waiter.wait(self._core.config.stale_timeout_s)
            taken = direct_take.take_newest(self._joint_state_sub)
        pending = self._pending_targets
        pending += self._prepare_targets(
            direct_take.take_all(self._target_sub, MAX_TARGETS_PER_CYCLE)
        )
        self._woken_by_targets = taken is None
        if taken is not None:
            self._on_joint_state(taken[0])
            state_ns = cdr.stamp_ns_of_cdr(taken[0])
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
        """Hand a joint state to the core, and the robot's newest commanded position with it."""
        now_ns = time.monotonic_ns()
        if self._core.on_measurement(self._joint_positions(raw), now_ns) is not None:
            self.loop_log.warning(
                "joint_state", "rejected a joint state (missing joints or non-finite)"
            )
        taken = direct_take.take_newest(self._commanded_sub)
        if taken is not None:
            self._core.on_robot_reference(self._joint_positions(taken[0]), now_ns)

    def _joint_positions(self, raw: bytes):
        """Return the DH joint positions of a serialized JointState, None if it lacks a joint."""
        try:
            return dh_from_kuka(self._joint_state_reader.positions(raw))
        except ValueError:
            return None

    def _command(self, answer_every_cycle: bool = False) -> None:
        """Step the core and publish its command (if any); then take the other inputs.

        The step goes first so that the elbow take (and, answering targets, the joint state take)
        stays off the latency path; they are used from the next step on (one period old at most).
        """
        core = self._core
        command = core.step(time.monotonic_ns(), clock=time.monotonic_ns)
        if core.status is not self._logged_status or (command is not None and command.reseeded):
            self._log_state(command)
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
                self.loop_log.warning(
                    "unreachable",
                    f"target not reached, moving to the best pose: {core.last_error}",
                )
        if not answer_every_cycle:
            taken = direct_take.take_newest(self._joint_state_sub)
            if taken is not None:
                self._on_joint_state(taken[0])
        taken = direct_take.take_newest(self._elbow_sub)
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
                self.loop_log.warning(
                    "elbow_target", f"rejected an elbow target: {rejection.value}"
                )

    def _log_state(self, command: Command | None) -> None:
        """Log a change of the core's state, and a re-seed; throttled per state (loop_log)."""
        core = self._core
        status = self._logged_status = core.status
        reseeds = core.counters["reseeds"]
        if reseeds != self._logged_reseeds:
            self._logged_reseeds = reseeds
            self.loop_log.warning(
                "reseeded",
                f"re-seeded from the measured joints ({reseeds} re-seeds so far): the robot did "
                "not follow the command",
            )
        if status is Status.TRACKING and command is not None and command.reseeded:
            text = "tracking, from the measured joints"
        elif status is Status.HOLDING_STALE:
            text = f"{status.value} (no target for {core.config.stale_timeout_s:g} s)"
        elif status is Status.WAITING_FOR_JOINT_STATE:
            topic = self.resolve_topic_name(JOINT_STATE_TOPIC)
            text = f"waiting for {topic} to seed the first command"
        elif status is Status.WAITING_FOR_TARGET:
            text = f"waiting for a target on {self.resolve_topic_name(TARGET_TOPIC)}"
        else:
            text = status.value
        if status is Status.MEASURED_OUTSIDE_LIMITS:
            log = self.loop_log.error
        elif status in _ROUTINE_STATES:
            log = self.loop_log.info
        else:
            log = self.loop_log.warning
        log(f"state {status.name}", f"state: {text}")

    # ------------------------------------------------------------------ diagnostics (executor)
    def _publish_diagnostics(self) -> None:
        level, message, values = self._core.diagnostics()
        values["loop_scheduling"] = self.loop_scheduling
        self.publish_status(
            self._diagnostics_pub, "command loop", "iiwa14", level, message, values
        )


def main(args=None) -> int:
    """Run the node until Ctrl-C or an external shutdown (``cyclic_node.run_node``)."""
    return run_node(IKNode, "iiwa_ik", args)


if __name__ == "__main__":
    sys.exit(main())
