"""The ``sim_bridge`` node: a simulated iiwa behind an FRI-like session, with a hand on its handle.

Subscribes ``/iiwa/joint_command`` (sensor_msgs/JointState, KUKA convention, best effort keep-last
1, taken directly by the loop); publishes every period ``/joint_states`` (position, velocity,
effort = external joint torque ``J^T F``, KUKA convention), ``/iiwa/ee_pose`` (PoseStamped, FK of
the measured joints) and ``/iiwa/ee_wrench`` (WrenchStamped: measured force of the hand on the
robot, base frame, torque zero), all three with the same stamp, the sample time
``t_0 + k * period_s`` (``t_0`` = node clock when the loop starts); ``/iiwa/fri_state``
(DiagnosticArray, on every change and at 10 Hz), ``/sim_bridge/ground_truth`` (std_msgs/String,
JSON, transient local: at start and when the rest position is set) and ``/sim_bridge/diagnostics``
(loop timing, 1 Hz). Service ``/iiwa/start_commanding`` (std_srvs/Trigger) restarts commanding.

Threads: the cyclic loop runs in its own thread, paced on the monotonic clock like FRI itself
(publish the state of this sample, receive the newest command, step to the next sample); sleeping until ``spin_wait_s`` before each deadline
and busy-waiting the rest. The loop thread sets its Linux timer slack to 1 ns (the default 50 us
lets every sleep end up to that late) and, if ``realtime_priority`` > 0, runs SCHED_FIFO. A late
loop runs the missed periods back to back, so every
stamp of the grid is published; more than ``MAX_CATCH_UP_PERIODS`` behind, it skips ahead (a gap,
counted). The loop also sends the 10 Hz / 1 Hz reports (an executor timer's wake-up would hold
the GIL for about 0.5 ms: jitter of the loop). The executor serves only the service: a 1 kHz
executor timer alone would cost 43 % of a core here (FEASIBILITY.md, section 8). ``main`` sets
the GIL switch interval to 0.2 ms (``realtime.prepare_process``) so that a service call delays the
loop by at most that.

Commands are taken as bytes and their positions read in place (``ros_io.JointStateCdrReader``).
Publishing: the three per-period messages are serialized once (``ros_io.CdrTemplate``); each
period writes the numbers and the stamp into those bytes (one compiled call,
``sim_core.write_topic_values``) and publishes the bytes, which skips rclpy's conversion of a
Python message to C (the larger part of a publish's CPU here).

No lock-step / simulated-time (``/clock``) mode: the simulator runs in real time only.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from iiwa_common import ros_io
from iiwa_common.kinematics import BASE_FRAME, JOINT_NAMES, dh_from_kuka
from iiwa_common.parameters import declare_config
from iiwa_common.realtime import prepare_loop_thread, prepare_process

from .sim_core import SimConfig, SimCore, SimSample, compile_kernels, write_topic_values

COMMAND_TOPIC = "/iiwa/joint_command"
JOINT_STATE_TOPIC = "/joint_states"
EE_POSE_TOPIC = "/iiwa/ee_pose"
EE_WRENCH_TOPIC = "/iiwa/ee_wrench"
FRI_STATE_TOPIC = "/iiwa/fri_state"
GROUND_TRUTH_TOPIC = "/sim_bridge/ground_truth"
DIAGNOSTICS_TOPIC = "/sim_bridge/diagnostics"
START_SERVICE = "/iiwa/start_commanding"
FRI_STATE_RATE_HZ = 10.0
DIAGNOSTICS_RATE_HZ = 1.0
MAX_CATCH_UP_PERIODS = 20
WARN_THROTTLE_S = 1.0
#: Ground truth: reliable, transient local, depth 1, so that a late recorder still gets it.
GROUND_TRUTH_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: Loop jitter budget [ns]: the diagnostics count the periods whose interval misses the period by more.
PERIOD_ERROR_BUDGET_NS = 200_000
_TIMING_WINDOW = 1 << 14  # samples of loop timing kept for the diagnostics (16 s at 1 kHz)


class LoopTiming:
    """Ring buffers of the loop's wake-up times and cycle times [ns], and the loop thread's CPU.

    Used by the loop thread only (the CPU clock is that of the calling thread).
    """

    def __init__(self) -> None:
        self.wake_ns = np.zeros(_TIMING_WINDOW, dtype=np.int64)
        self.deadline_ns = np.zeros(_TIMING_WINDOW, dtype=np.int64)
        self.cycle_ns = np.zeros(_TIMING_WINDOW, dtype=np.int64)
        self.count = 0
        self.late_periods = 0
        self.skipped_periods = 0
        self._reported = 0
        self._cpu_mark = (0, 0)
        self.mark_cpu()

    def mark_cpu(self) -> None:
        """Start the CPU window of the next summary (call it where the loop starts)."""
        self._cpu_mark = (time.thread_time_ns(), time.monotonic_ns())

    def add(self, deadline_ns: int, wake_ns: int, cycle_ns: int) -> None:
        index = self.count % _TIMING_WINDOW
        self.deadline_ns[index] = deadline_ns
        self.wake_ns[index] = wake_ns
        self.cycle_ns[index] = cycle_ns
        self.count += 1

    def summary_and_reset(self, period_ns: int) -> dict[str, float | int]:
        """Period error (|interval between wake-ups - period|), wake latency and cycle time [s]
        (p50 / p99 / max), the number of intervals and of those over ``PERIOD_ERROR_BUDGET_NS``, and
        the loop thread's CPU (share of one core, busy-wait included) since the previous call, and
        cumulative late / skipped periods.
        """
        count = self.count
        n = min(count - self._reported, _TIMING_WINDOW - 1)
        self._reported = count
        (cpu_ns, wall_ns), previous = (time.thread_time_ns(), time.monotonic_ns()), self._cpu_mark
        self._cpu_mark = (cpu_ns, wall_ns)
        values: dict[str, float | int] = {
            "periods": count,
            "late_periods": self.late_periods,
            "skipped_periods": self.skipped_periods,
            "loop_cpu_share": (cpu_ns - previous[0]) / max(1, wall_ns - previous[1]),
        }
        if n < 2:
            return values
        index = np.arange(count - n, count) % _TIMING_WINDOW
        wake, deadline, cycle = self.wake_ns[index], self.deadline_ns[index], self.cycle_ns[index]
        # consecutive periods only: the interval across a skip is no period
        intervals = np.diff(wake)[np.diff(deadline) == period_ns]
        # counts, so that a reader can pool windows: the share of periods over the budget is exact
        values["intervals"] = int(intervals.size)
        values["period_error_over_budget"] = int(
            np.count_nonzero(np.abs(intervals - period_ns) > PERIOD_ERROR_BUDGET_NS)
        )
        for name, samples in (
            ("period_error", np.abs(intervals - period_ns)),
            ("wake_latency", wake - deadline),
            ("cycle_time", cycle),
        ):
            if samples.size:
                p50, p99 = np.percentile(samples, [50, 99])
                values.update(
                    {
                        f"{name}_p50_s": p50 * 1e-9,
                        f"{name}_p99_s": p99 * 1e-9,
                        f"{name}_max_s": float(samples.max()) * 1e-9,
                    }
                )
        return values


class SimBridgeNode(Node):
    """Simulated iiwa with FRI session and hand; the logic is in :class:`SimCore`, this class moves messages.

    Parameters
    ----------
    node_name : str
    **kwargs : forwarded to :class:`rclpy.node.Node` (``context=``, ``parameter_overrides=``, ...).

    Raises
    ------
    ValueError
        If a parameter is invalid or unknown; the message names it.
    """

    def __init__(self, node_name: str = "sim_bridge", **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        config = declare_config(self, SimConfig)  # read-only parameters; unknown names refused
        compile_kernels(config)  # here, not in the first periods of the loop
        self._core = SimCore(config)
        self._period_ns = int(round(config.period_s * 1e9))
        self.timing = LoopTiming()

        qos = ros_io.realtime_qos("reliable", config.qos_depth)
        # taken as bytes, positions read in place: a third of the CPU of taking a JointState message
        self._command_sub = self.create_subscription(
            JointState,
            COMMAND_TOPIC,
            _unused,
            ros_io.REALTIME_QOS,
            callback_group=ros_io.DirectTakeCallbackGroup(),
            raw=True,
        )
        self._command_reader = ros_io.JointStateCdrReader(JOINT_NAMES)
        self._joint_state_pub = self.create_publisher(JointState, JOINT_STATE_TOPIC, qos)
        self._pose_pub = self.create_publisher(PoseStamped, EE_POSE_TOPIC, qos)
        self._wrench_pub = self.create_publisher(WrenchStamped, EE_WRENCH_TOPIC, qos)
        self._fri_pub = self.create_publisher(DiagnosticArray, FRI_STATE_TOPIC, qos)
        self._truth_pub = self.create_publisher(String, GROUND_TRUTH_TOPIC, GROUND_TRUTH_QOS)
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS_TOPIC, ros_io.DIAGNOSTICS_QOS
        )
        self._service = self.create_service(Trigger, START_SERVICE, self._on_start_commanding)
        # the 10 Hz and 1 Hz reports are sent by the loop, not by executor timers: an executor
        # wake-up holds the GIL for about 0.5 ms, which the loop would see as jitter
        self._fri_state_every = max(1, round(1.0 / (FRI_STATE_RATE_HZ * config.period_s)))
        self._diagnostics_every = max(1, round(1.0 / (DIAGNOSTICS_RATE_HZ * config.period_s)))

        # the per-period messages, serialized once; each period rewrites their numbers and stamps
        pose, wrench = PoseStamped(), WrenchStamped()
        pose.header.frame_id = wrench.header.frame_id = BASE_FRAME
        joint_state_cdr = ros_io.joint_state_template(JOINT_NAMES)
        pose_cdr, wrench_cdr = ros_io.CdrTemplate(pose), ros_io.CdrTemplate(wrench)
        self._sample_streams = (
            (joint_state_cdr, self._joint_state_pub),
            (pose_cdr, self._pose_pub),
            (wrench_cdr, self._wrench_pub),
        )
        self._sample_views = (
            joint_state_cdr.view("position"),
            joint_state_cdr.view("velocity"),
            joint_state_cdr.view("effort"),
            pose_cdr.view("pose"),
            wrench_cdr.view("wrench.force"),
        )
        self._published_fri_version = -1
        self._fri_state_cdr: ros_io.CdrTemplate | None = None
        self._published_truth_version = -1
        self._publish_ground_truth()

        #: how the loop thread runs (set by it; in the diagnostics)
        self.loop_scheduling = "SCHED_OTHER"
        self.loop_timer_slack = "default"
        self._stop = threading.Event()
        self._loop_thread = threading.Thread(
            target=self._run_loop, name=f"{node_name}_fri_loop", daemon=True
        )
        self._loop_thread.start()

    @property
    def core(self) -> SimCore:
        return self._core

    @property
    def config(self) -> SimConfig:
        return self._core.config

    def destroy_node(self) -> None:
        """Stop the loop (it uses the publishers and the subscription), then destroy the node."""
        self._stop.set()
        if self._loop_thread.is_alive() and self._loop_thread is not threading.current_thread():
            self._loop_thread.join(timeout=2.0)
        super().destroy_node()

    # ------------------------------------------------------------------ cyclic loop (own thread)
    def _run_loop(self) -> None:
        # per thread: set in the loop thread itself
        self.loop_scheduling, self.loop_timer_slack = prepare_loop_thread(
            self.config.realtime_priority, self.get_logger()
        )
        try:
            self._loop()
        except Exception as err:  # noqa: BLE001 - report why the robot stopped, unless shutting down
            if not self._stop.is_set() and self.context.ok():
                self.get_logger().error(f"FRI loop stopped: {type(err).__name__}: {err}")

    def _loop(self) -> None:
        period_ns = self._period_ns
        spin_ns = int(self.config.spin_wait_s * 1e9)
        timing = self.timing
        timing.mark_cpu()
        t0_mono_ns = time.monotonic_ns()
        t0_stamp_ns = self.get_clock().now().nanoseconds
        last_applied_ns = t0_mono_ns
        applied = 0
        # The state of sample k is computed in period k - 1 and published first thing at its time:
        # the client's answer then starts at the deadline instead of after a step. A command taken
        # in period k drives the servos from t_k on (FRI: a command acts from the cycle it arrives in).
        self._write_sample(self._core.step(None, True, 0.0))
        k = 0
        while not self._stop.is_set():
            k += 1
            deadline_ns = t0_mono_ns + k * period_ns
            now_ns = time.monotonic_ns()
            if deadline_ns - now_ns > spin_ns:
                time.sleep((deadline_ns - now_ns - spin_ns) * 1e-9)
            while time.monotonic_ns() < deadline_ns:
                pass  # busy-wait the last spin_wait_s: sleep wakes up 50-100 us late
            wake_ns = time.monotonic_ns()
            behind = (wake_ns - deadline_ns) // period_ns
            if (
                behind > MAX_CATCH_UP_PERIODS
            ):  # far behind (a stall): skip ahead instead of a burst
                k += behind
                deadline_ns += behind * period_ns
                timing.skipped_periods += behind
            stamp_ns = t0_stamp_ns + k * period_ns
            self._publish_sample(stamp_ns)
            on_time = wake_ns - deadline_ns < period_ns
            if not on_time:
                timing.late_periods += 1
            command = self._take_command()
            # the guard's time between applied commands runs from take to take: a stall between the
            # wake-up and the take (in the publish, say) lets the client move on meanwhile
            taken_ns = time.monotonic_ns()
            sample = self._core.step(command, on_time, (taken_ns - last_applied_ns) * 1e-9)
            if self._core.fri.counters["commands_applied"] != applied:
                applied = self._core.fri.counters["commands_applied"]
                last_applied_ns = taken_ns
            self._write_sample(sample)
            timing.add(deadline_ns, wake_ns, time.monotonic_ns() - wake_ns)
            # reports after the timing record: they cost a cycle once in a while, not every period
            if (
                self._core.fri.version != self._published_fri_version
                or k % self._fri_state_every == 0
            ):
                self._publish_fri_state(stamp_ns)
            if self._core.ground_truth_version != self._published_truth_version:
                self._publish_ground_truth()
            if k % self._diagnostics_every == 0:
                self._publish_diagnostics()

    def _take_command(self) -> np.ndarray | None:
        """The newest command in DH (NaN if malformed: the guard stops on it), or None."""
        taken = ros_io.take_newest(self._command_sub)
        if taken is None:
            return None
        try:
            return dh_from_kuka(self._command_reader.positions(taken[0]))
        except ValueError as err:
            self.get_logger().warning(
                f"malformed joint command: {err}", throttle_duration_sec=WARN_THROTTLE_S
            )
            return np.full(len(JOINT_NAMES), np.nan)

    def _write_sample(self, sample: SimSample) -> None:
        """Write ``sample`` into the serialized /joint_states, /iiwa/ee_pose and /iiwa/ee_wrench."""
        write_topic_values(sample, *self._sample_views)

    def _publish_sample(self, stamp_ns: int) -> None:
        """Publish the written sample on the three topics, all stamped ``stamp_ns``."""
        for template, publisher in self._sample_streams:
            template.set_stamp(stamp_ns)
            publisher.publish(template.to_bytes())

    # ------------------------------------------------------------------ reports (loop thread, 10 Hz / 1 Hz / on change)
    def _publish_fri_state(self, stamp_ns: int) -> None:
        """The FRI state: serialized again when it changed, else the same bytes with a new stamp (a
        DiagnosticArray built in Python costs about 0.5 ms of the loop, which at 10 Hz is 1 % of
        the periods at 1 kHz: the p99 of the period error).
        """
        if self._core.fri.version != self._published_fri_version or self._fri_state_cdr is None:
            version, state, values = self._core.fri_status()
            self._published_fri_version = version
            stopped = values["last_stop_reason"] and values["commanding"] == "false"
            self._fri_state_cdr = ros_io.CdrTemplate(
                ros_io.diagnostic_array(
                    stamp_ns, "fri", "iiwa14_sim", "WARN" if stopped else "OK", state, values
                )
            )
        self._fri_state_cdr.set_stamp(stamp_ns)
        self._fri_pub.publish(self._fri_state_cdr.to_bytes())

    def _publish_ground_truth(self) -> None:
        self._published_truth_version = self._core.ground_truth_version
        self._truth_pub.publish(String(data=json.dumps(self._core.ground_truth())))

    def _publish_diagnostics(self) -> None:
        values = self.timing.summary_and_reset(self._period_ns)
        values.update(
            self._core.fri.counters,
            loop_scheduling=self.loop_scheduling,
            loop_timer_slack=self.loop_timer_slack,
        )
        self._diagnostics_pub.publish(
            ros_io.diagnostic_array(
                self.get_clock().now().nanoseconds,
                f"{self.get_name()}: FRI loop",
                "iiwa14_sim",
                "OK",
                "running",
                values,
            )
        )

    # ------------------------------------------------------------------ executor side
    def _on_start_commanding(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        response.success, response.message = self._core.request_commanding()
        return response


def _unused(msg) -> None:
    """Callback of the directly taken subscription; never called (its group never executes)."""


def main(args=None) -> int:
    """Run the node on a SingleThreadedExecutor until Ctrl-C or an external shutdown."""
    rclpy.init(args=args)
    try:
        node = SimBridgeNode()
    except ValueError as err:  # invalid parameters: say why and exit non-zero
        print(f"sim_bridge: invalid parameters: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    except KeyboardInterrupt:
        rclpy.try_shutdown()
        return 0
    prepare_process(
        node.config.realtime_priority, node.get_logger()
    )  # DDS's threads too, not only the loop
    try:
        if node.context.ok():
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
