"""``stiffness_experiment``: a simulated stiffness trial through the ROS graph, and its analysis.

Brings up four node processes (``graph.ProcessGraph``), in this order:

1. ``recorder``: records every experiment topic into ``<trial>/`` (rosbag2, MCAP storage);
2. ``sim_bridge``: the simulated iiwa behind an FRI-like session, with a human arm of known
   impedance;
3. ``iiwa_ik``: desired poses to joint commands;
4. ``perturbation``: starts from the measured hand pose and imposes the band-limited path.

It waits until the recorder records, the robot is ready to be commanded and the IK node reports,
then starts the perturbation, prints progress every second (elapsed / remaining time, samples
recorded, IK solve times, FRI state and safety stops), stops the nodes when the perturbation has
ended (SIGINT: the recorder finalises the bag), and runs the stiffness analysis on the bag
(:func:`stiffness_node.analysis.analyse`).

Why processes and not one process: each node's loop runs at the FRI rate; in one interpreter they
would share one GIL (``benchmarks/README.md`` has the measurement).

Layout of a trial directory ``<trial>/``: ``metadata.yaml`` + ``<trial>_0.mcap`` (the bag),
``parameters.yaml`` (every node's parameters), ``logs/`` (each node's output), ``analysis/``
(plots and report).
"""

from __future__ import annotations

import argparse
import datetime
import math
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import yaml

from iiwa_common.kinematics import BASE_FRAME, JOINT_NAMES

from .graph import NodeSpec, ProcessGraph, graph_environment
from .perturbation import DEFAULT_CUTOFF_HZ

__all__ = ["RobotProfile", "ROBOTS", "TrialOptions", "trial_node_specs", "run_trial", "main"]

# Relative: in the namespace of the robot profile (in the root namespace, the names of the notes).
RECORDER_STATUS_TOPIC = "recorder/status"
FRI_STATE_TOPIC = "iiwa/fri_state"
IK_DIAGNOSTICS_TOPIC = "iiwa_ik/diagnostics"
PERTURBATION_DIAGNOSTICS_TOPIC = "perturbation/diagnostics"
PERTURBATION_TOPICS = ("teleop/ee_target", "perturbation/offset")
STATUS_TOPICS = (
    RECORDER_STATUS_TOPIC,
    FRI_STATE_TOPIC,
    IK_DIAGNOSTICS_TOPIC,
    PERTURBATION_DIAGNOSTICS_TOPIC,
)


@dataclass(frozen=True)
class RobotProfile:
    """The robot a trial runs against: its names and topics, and whether the runner starts it.

    Topic names are relative to ``namespace`` (every node of the trial runs in it).
    ``simulator``: the ``sim_bridge`` parameters of the robot, or None for a real robot that
    runs already (the runner starts no simulator).
    """

    namespace: str
    joint_names: tuple[str, ...]
    base_frame: str
    joint_state_topic: str
    force_topic: str
    command_topic: str
    simulator: Mapping[str, Any] | None
    #: the robot reports its FRI session (``iiwa/fri_state``, only our simulator does)
    reports_fri_state: bool
    #: the robot publishes its end-effector pose (``iiwa/ee_pose``; the stack does not)
    publishes_pose: bool

    def resolve(self, topic: str) -> str:
        """Return the full name of a relative topic of the profile."""
        return f"{self.namespace}/{topic}"


LBR_JOINT_NAMES = tuple(f"lbr_A{i + 1}" for i in range(7))
_LBR_NAMES = {"joint_names": LBR_JOINT_NAMES, "base_frame": "lbr_link_0"}
#: ``sim``: our simulator with its FRI-like interface; ``lbr``: a real iiwa driven by
#: lbr_fri_ros2_stack (its ros2_control forward position controller, estimated wrench), started
#: by the lab; ``lbr_sim``: our simulator emulating the stack (the same interface as ``lbr``).
ROBOTS: Mapping[str, RobotProfile] = {
    "sim": RobotProfile(
        namespace="",
        joint_names=JOINT_NAMES,
        base_frame=BASE_FRAME,
        joint_state_topic="joint_states",
        force_topic="iiwa/ee_wrench",
        command_topic="iiwa/joint_command",
        simulator={},
        reports_fri_state=True,
        publishes_pose=True,
    ),
    "lbr": RobotProfile(
        "/lbr",
        **_LBR_NAMES,
        joint_state_topic="joint_states",
        force_topic="force_torque_broadcaster/wrench",
        command_topic="forward_position_controller/commands",
        simulator=None,
        reports_fri_state=False,
        publishes_pose=False,
    ),
    "lbr_sim": RobotProfile(
        "/lbr",
        **_LBR_NAMES,
        joint_state_topic="joint_states",
        force_topic="force_torque_broadcaster/wrench",
        command_topic="forward_position_controller/commands",
        simulator={
            "interface_profile": "lbr_stack",
            "joint_names": list(LBR_JOINT_NAMES),
            "base_frame": "lbr_link_0",
            "flange_frame": "lbr_link_ee",
        },
        reports_fri_state=True,
        publishes_pose=False,
    ),
}
READY_STATES = ("COMMANDING_WAIT", "COMMANDING_ACTIVE")
#: the pre-trial's perturbation beside the stack [s] (the band's 1 Hz needs 1 s segments)
PRE_TRIAL_S = 6.0
#: the queues of the runner's pre-trial subscriptions: all of a pre-trial at 1 kHz
PRE_TRIAL_QUEUE = 20_000
#: the pre-trial's own topics (its offsets and diagnostics stay out of the trial's)
PRE_TRIAL_TOPICS = {
    "perturbation/offset": "pre_trial/offset",
    "perturbation/diagnostics": "pre_trial/diagnostics",
}
#: lock-step: the longest the simulated robot waits each period for the IK node's answer [s]
LOCK_STEP_TIMEOUT_S = 0.5
#: below this duration [s], 2 s Welch segments give fewer than the 11 averages the analysis needs
SHORT_TRIAL_S = 24.0


class TrialError(RuntimeError):
    """The trial could not be run (a node did not start or died, the robot stopped, ...).

    The message says why.
    """


@dataclass(frozen=True)
class TrialOptions:
    """What one trial does. The node parameters derive from these (``trial_node_specs``)."""

    trial_dir: Path
    duration_s: float = 45.0
    rate_hz: float = 500.0
    seed: int = 0
    cutoff_hz: float | None = None  # None: the perturbation's default band
    rms_m: float = 1.5e-3
    compression: str = "zstd"  # of the bag's chunks: "zstd" or "none"
    start_timeout_s: float = 60.0
    analysis: bool = True
    domain_id: int | None = None
    realtime_priority: int = (
        0  # real-time mode of the robot, IK and perturbation processes; 0: normal scheduling
    )
    lock_step: bool = False  # the simulated robot steps when the IK node has answered
    node_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    robot: str = "sim"  # a key of ROBOTS
    #: the short perturbation before the trial that measures how far the robot follows [s];
    #: None: PRE_TRIAL_S beside the stack, 0 (none) with the FRI-like simulator
    pre_trial_s: float | None = None

    def __post_init__(self) -> None:
        if self.robot not in ROBOTS:
            raise ValueError(f"robot={self.robot!r} must be one of {sorted(ROBOTS)}")
        if self.pre_trial_s is not None and not 0 <= self.pre_trial_s <= 60:
            raise ValueError(f"pre_trial_s={self.pre_trial_s} must be within 0..60 s")
        if self.lock_step and self.robot != "sim":
            raise ValueError(f"lock_step needs the FRI-like simulator, not robot={self.robot!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s={self.duration_s} must be > 0")
        if self.rate_hz not in (100.0, 200.0, 500.0, 1000.0):
            raise ValueError(
                f"rate_hz={self.rate_hz} must be an FRI rate: 1000, 500, 200 or 100 Hz"
            )
        if not 0 <= self.realtime_priority <= 99:
            raise ValueError(f"realtime_priority={self.realtime_priority} must be within 0..99")
        if not (math.isfinite(self.rms_m) and 0 < self.rms_m <= 0.01):
            raise ValueError(f"rms_m={self.rms_m} must be within (0, 0.01] m")
        if self.cutoff_hz is not None and not 0 < self.cutoff_hz < self.rate_hz / 2:
            raise ValueError(f"cutoff_hz={self.cutoff_hz} must be within (0, rate_hz / 2)")

    @property
    def period_s(self) -> float:
        """The FRI period 1 / rate_hz [s]."""
        return 1.0 / self.rate_hz

    @property
    def pre_trial_duration_s(self) -> float:
        """The pre-trial's perturbation [s] (0: none)."""
        if self.pre_trial_s is not None:
            return self.pre_trial_s
        return 0.0 if self.robot == "sim" else PRE_TRIAL_S

    @property
    def profile(self) -> RobotProfile:
        """The robot's names and topics (:data:`ROBOTS`)."""
        return ROBOTS[self.robot]


def trial_node_specs(options: TrialOptions) -> list[NodeSpec]:
    """Return the nodes of a trial, in start order, with their parameters.

    Four with a simulated robot; without ``sim_bridge`` for a real one. Every node runs in the
    robot's namespace, with its joint names and base frame.
    """
    profile = options.profile
    names = {"joint_names": list(profile.joint_names)}
    perturbation = {
        "sample_rate_hz": options.rate_hz,
        "duration_s": options.duration_s,
        "rms_m": options.rms_m,
        "seed": options.seed,
        "nominal_source": "measured",
        # Discovery across processes takes seconds and volatile samples sent before a match are
        # lost: wait for the recorder's subscription and start with a pre-roll at the nominal pose.
        "wait_for_subscribers": 1,
        "start_delay_s": 2.0,
    }
    if options.cutoff_hz is not None:
        perturbation["cutoff_hz"] = options.cutoff_hz
    if not profile.publishes_pose:  # the nominal pose and the robot clock from the joints
        perturbation.update(names, measured_source="joint_states", frame_id=profile.base_frame)
    parameters: dict[str, dict[str, Any]] = {
        "recorder": {"output_path": str(options.trial_dir), "compression": options.compression},
        "sim_bridge": {
            "period_s": options.period_s,
            "seed": options.seed,
            "lock_step_timeout_s": LOCK_STEP_TIMEOUT_S if options.lock_step else 0.0,
            **(profile.simulator or {}),
        },
        # The IK node answers each robot sample once (FRI style): at most one step per robot
        # period. Its default velocity_limit_scale (0.5) leaves the robot's guard (v_max over the
        # period) a factor 2 for two commands that a loaded machine delivers within one period;
        # the few perturbation samples that need more are smoothed by that rate limit (the
        # analysis uses the measured motion).
        # Its target queue holds 20 ms of a 5 kHz stream: a stream of invalid targets on the topic
        # cannot push a valid one out before the loop has seen it, even while the loop is late.
        "iiwa_ik": {
            "command_period_s": options.period_s,
            "qos_reliability": "reliable",
            "qos_depth": 100,
            "command_trigger": "joint_state",
        },
        "perturbation": perturbation,
    }
    if profile.simulator is None:
        del parameters["sim_bridge"]
    elif profile.simulator.get("interface_profile") == "lbr_stack":
        # the trial's rate is the controller manager's, and the FRI send period must match it
        parameters["sim_bridge"]["controller_update_rate_hz"] = int(options.rate_hz)
    if profile.namespace:  # beside the stack: its names, its ros2_control command topic
        parameters["iiwa_ik"].update(
            names, frame_id=profile.base_frame, publish_forward_commands=True
        )
    if options.realtime_priority:
        for name in ("sim_bridge", "iiwa_ik", "perturbation"):
            if name in parameters:
                parameters[name]["realtime_priority"] = options.realtime_priority
    for name, values in options.node_overrides.items():
        if name not in parameters:
            raise ValueError(f"override for unknown node {name!r}; nodes: {sorted(parameters)}")
        parameters[name].update(values)
    remappings = {"__ns": profile.namespace} if profile.namespace else {}
    specs = [
        NodeSpec(executable=name, node_name=name, parameters=values, remappings=remappings)
        for name, values in parameters.items()
    ]
    if options.pre_trial_duration_s > 0:  # the same perturbation, short, another seed
        pre_trial = dict(parameters["perturbation"])
        pre_trial.update(
            duration_s=options.pre_trial_duration_s,
            seed=options.seed + 1,
            start_delay_s=0.5,
            hold_s=0.5,
            fade_s=0.5,
        )
        specs.append(
            NodeSpec("perturbation", "pre_trial", pre_trial, {**remappings, **PRE_TRIAL_TOPICS})
        )
    return specs


# ----------------------------------------------------------------------------------------- monitor
class TrialMonitor:
    """What the nodes report at 1-10 Hz (FRI state, IK diagnostics, recorder counts), heard here.

    Subscribes on a private rclpy context and spins it in a thread; low-rate topics only, so an
    executor is cheap in the runner's process.
    """

    def __init__(
        self,
        domain_id: int | None,
        namespace: str = "",
        joint_state_topic: str | None = None,
        pre_trial: bool = False,
    ) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState

        from iiwa_common import direct_take, ros_io

        self._rclpy = rclpy
        self.context = Context()
        init_args = {} if domain_id is None else {"domain_id": domain_id}
        rclpy.init(
            context=self.context, args=["--ros-args", "--disable-external-lib-logs"], **init_args
        )
        self.node = rclpy.create_node("stiffness_experiment", context=self.context)
        self.latest: dict[str, dict[str, str]] = {}
        self.received: dict[str, int] = {}  # reports per status topic
        self.fri_states_seen: set[str] = set()
        # Safety stops of the trial. Once the perturbation's targets end, the IK node goes quiet
        # and the robot drops out on its command timeout: that is the end of the trial, not a
        # fault, so a timeout counts only while the perturbation is perturbing.
        self.safety_stops_in_trial = 0
        self._fri_stops_seen = 0
        self.lock = threading.Lock()
        self.namespace = namespace
        for topic in STATUS_TOPICS:  # kept by their relative names
            self.node.create_subscription(
                DiagnosticArray,
                f"{namespace}/{topic}",
                lambda msg, topic=topic: self._on_status(topic, msg),
                ros_io.DIAGNOSTICS_QOS,
            )
        # the robot's joint states are taken, never spun (they come at its rate): the newest
        # waits in DDS; made here, as an entity must not be made while the executor spins
        # (the pre-trial's offsets likewise, and then every joint state of it: a deep queue)
        self._joint_states = self._pre_trial_offsets = None
        direct = direct_take.DirectTakeCallbackGroup()
        if joint_state_topic is not None:
            self._joint_states = self.node.create_subscription(
                JointState,
                joint_state_topic,
                lambda msg: None,
                ros_io.realtime_qos("reliable", PRE_TRIAL_QUEUE)
                if pre_trial
                else ros_io.REALTIME_QOS,
                callback_group=direct,
            )
        if pre_trial:
            self._pre_trial_offsets = self.node.create_subscription(
                Vector3Stamped,
                f"{namespace}/{PRE_TRIAL_TOPICS['perturbation/offset']}",
                lambda msg: None,
                ros_io.realtime_qos("reliable", PRE_TRIAL_QUEUE),
                callback_group=direct,
            )
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="trial-monitor", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.1)
        except Exception:  # noqa: BLE001 - the context shut down under the spin
            pass

    def _on_status(self, topic: str, msg: Any) -> None:
        if not msg.status:
            return
        status = msg.status[0]
        values = {kv.key: kv.value for kv in status.values}
        values["_message"] = status.message
        values["_level"] = str(
            int.from_bytes(status.level, "little")
            if isinstance(status.level, bytes)
            else status.level
        )
        with self.lock:
            self.latest[topic] = values
            self.received[topic] = self.received.get(topic, 0) + 1
            if topic == FRI_STATE_TOPIC:
                self.fri_states_seen.add(values.get("session_state", status.message))
                stops = int(values.get("safety_stops", "0"))
                if stops > self._fri_stops_seen:
                    phase = self.latest.get(PERTURBATION_DIAGNOSTICS_TOPIC, {}).get("phase")
                    if (
                        values.get("last_stop_reason") != "command_timeout"
                        or phase == "perturbing"
                    ):
                        self.safety_stops_in_trial += stops - self._fri_stops_seen
                    self._fri_stops_seen = stops

    def get(self, topic: str) -> dict[str, str]:
        with self.lock:
            return dict(self.latest.get(topic, {}))

    def subscriber_nodes(self, topic: str) -> list[str]:
        """Return the names of the nodes that subscribe ``topic`` (a full name)."""
        return [info.node_name for info in self.node.get_subscriptions_info_by_topic(topic)]

    def latest_joint_state(self, timeout_s: float) -> Any | None:
        """Wait up to ``timeout_s`` for a joint state; the newest, or None."""
        from iiwa_common import direct_take

        if self._joint_states is None:
            raise ValueError("this monitor was made without a joint_state_topic")
        deadline = time.monotonic() + timeout_s
        while True:
            taken = direct_take.take_newest(self._joint_states)
            if taken is not None:
                return taken[0]
            if time.monotonic() > deadline:
                return None
            time.sleep(0.02)

    def take_pre_trial(self) -> tuple[list[Any], list[Any]]:
        """Take the joint states and the pre-trial's offsets queued since the last take."""
        from iiwa_common import direct_take

        if self._joint_states is None or self._pre_trial_offsets is None:
            raise ValueError("this monitor was made without the pre-trial's subscriptions")
        return (
            [msg for msg, _ in direct_take.take_all(self._joint_states)],
            [msg for msg, _ in direct_take.take_all(self._pre_trial_offsets)],
        )

    def wait_for(
        self, condition: Callable[[], bool], timeout_s: float, check: Callable[[], None]
    ) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                return True
            check()
            time.sleep(0.05)
        return condition()

    def close(self) -> None:
        self.context.try_shutdown()
        self._thread.join(timeout=2.0)
        try:
            self.node.destroy_node()
        except Exception:  # noqa: BLE001 - already gone with the context
            pass


#: a robot stream may come this much slower than the trial's rate (of the joint states: the rate)
RATE_TOLERANCE = 0.1
#: the time over which the pre-trial checks measure the robot's rates [s]
RATE_WINDOW_S = 2.0


def ik_parameters(specs: list[NodeSpec]) -> dict[str, Any]:
    """Return the IK node's parameters of a trial: its installed defaults, the trial's values."""
    from iiwa_common.package_files import config_file

    defaults = yaml.safe_load(config_file("iiwa_ik_node", "iiwa_ik.yaml").read_text())
    values = dict(defaults["iiwa_ik"]["ros__parameters"])
    values.update(next(spec.parameters for spec in specs if spec.node_name == "iiwa_ik"))
    return values


def pre_trial_checks(
    options: TrialOptions,
    specs: list[NodeSpec],
    monitor: TrialMonitor,
    check_alive: Callable[[], None],
) -> list[str]:
    """Check the robot before it is perturbed; return what was found, a line each.

    A real robot's joint states and force must come at the trial's rate (``RATE_TOLERANCE``;
    measured from the recorder's counts over ``RATE_WINDOW_S``; a simulated robot's rate is the
    runner's own, in lock-step not even wall-clock), the measured joints must lie within the
    IK node's limits (less its margin), and the perturbation must ask at that posture for no more
    than the robot's velocity limit (:func:`perturbation.joint_velocity_demand`; more than the IK
    node's ``velocity_limit_scale`` is a warning: its rate limit then smooths the path).

    Raises
    ------
    TrialError
        A check failed; the message has the numbers.
    """
    from iiwa_common import ros_io
    from iiwa_common.kinematics import dh_from_kuka, iiwa14_flange_model

    from .perturbation import (
        PerturbationNodeConfig,
        joint_velocity_demand,
        perturbation_signal,
    )

    profile = options.profile
    lines = []
    if profile.simulator is None:
        lines.append(_check_robot_rates(options, monitor, check_alive))
    joint_state_topic = profile.resolve(profile.joint_state_topic)

    msg = monitor.latest_joint_state(5.0)
    if msg is None:
        raise TrialError(f"no joint state on {joint_state_topic}")
    try:
        q_kuka = ros_io.joint_positions(msg, profile.joint_names)
    except ValueError as err:
        raise TrialError(f"{joint_state_topic}: {err}") from err
    ik = ik_parameters(specs)
    model = iiwa14_flange_model(ik["tool_length_m"], ik["joint_limit_margin_rad"])
    q_dh = dh_from_kuka(q_kuka)
    if not model.within_limits(q_dh):
        raise TrialError(
            f"the robot stands outside the joint limits less {ik['joint_limit_margin_rad']} rad: "
            f"{np.round(q_kuka, 3).tolist()} rad (KUKA convention)"
        )
    perturbation = next(s.parameters for s in specs if s.node_name == "perturbation")
    spec = PerturbationNodeConfig(**perturbation).spec
    _, offset_m = perturbation_signal(spec)
    demand = joint_velocity_demand(offset_m, spec.sample_rate_hz, q_dh, model)
    worst = int(np.argmax(demand))
    lines.append(
        f"posture {np.round(q_kuka, 3).tolist()} rad: the perturbation asks joint {worst + 1} for "
        f"{demand[worst]:.2f} x its velocity limit"
    )
    if demand[worst] > 1.0:
        raise TrialError(
            f"at this posture the perturbation asks joint {worst + 1} for {demand[worst]:.2f} "
            "times its velocity limit: lower --rms-mm or --cutoff, or move the robot"
        )
    if demand[worst] > ik["velocity_limit_scale"]:
        lines.append(
            f"warning: more than the IK node's velocity_limit_scale "
            f"{ik['velocity_limit_scale']}: its rate limit will smooth the perturbation"
        )
    return lines


def run_pre_trial(
    options: TrialOptions,
    specs: list[NodeSpec],
    graph: ProcessGraph,
    monitor: TrialMonitor,
    check_alive: Callable[[], None],
) -> list[str]:
    """Run the pre-trial: a short perturbation whose offsets the runner compares with the motion.

    The ``pre_trial`` node perturbs as the trial will (another seed, ``pre_trial_duration_s``);
    its offsets go to ``pre_trial/offset`` (not recorded), the robot's joint states give the
    flange's motion (forward kinematics), and :func:`perturbation.following_bandwidth` says up to
    which frequency the robot follows. A bandwidth below the perturbation's cutoff is a warning:
    the analysis uses the measured motion, whose power there is smaller. Returns the lines.

    Raises
    ------
    TrialError
        The pre-trial did not run to its end, or gave too few samples.
    """
    from iiwa_common import ros_io
    from iiwa_common.kinematics import dh_from_kuka, forward_kinematics_many, iiwa14_flange_model

    from .perturbation import following_bandwidth

    profile = options.profile
    spec = next(s for s in specs if s.node_name == "pre_trial")
    monitor.take_pre_trial()  # from now on
    process = graph.start("pre_trial")
    deadline = time.monotonic() + options.pre_trial_duration_s + options.start_timeout_s
    while process.returncode() is None:
        check_alive(("pre_trial",))
        if time.monotonic() > deadline:
            raise TrialError("the pre-trial did not end in time:\n" + process.log_tail())
        time.sleep(0.05)
    if process.returncode() != 0:
        raise TrialError(
            f"the pre-trial exited with {process.returncode()}:\n{process.log_tail()}"
        )
    joint_states, offsets = monitor.take_pre_trial()
    if len(offsets) < 2 * options.rate_hz or len(joint_states) < 2 * options.rate_hz:
        raise TrialError(
            f"the pre-trial gave {len(offsets)} offsets and {len(joint_states)} joint states"
        )
    offset_ns = np.array([ros_io.stamp_to_ns(m.header.stamp) for m in offsets])
    commanded = np.array([[m.vector.x, m.vector.y, m.vector.z] for m in offsets])
    joint_ns = np.array([ros_io.stamp_to_ns(m.header.stamp) for m in joint_states])
    q_kuka = np.array([ros_io.joint_positions(m, profile.joint_names) for m in joint_states])
    ik = ik_parameters(specs)
    _, position = forward_kinematics_many(
        dh_from_kuka(q_kuka), iiwa14_flange_model(ik["tool_length_m"])
    )
    order = np.argsort(joint_ns)
    measured = np.stack(
        [np.interp(offset_ns, joint_ns[order], position[order, axis]) for axis in range(3)],
        axis=1,
    )
    cutoff_hz = float(spec.parameters.get("cutoff_hz", DEFAULT_CUTOFF_HZ))
    bandwidth_hz, _, gain = following_bandwidth(
        commanded, measured - measured.mean(axis=0), options.rate_hz, cutoff_hz
    )
    lines = [
        f"pre-trial ({options.pre_trial_duration_s:g} s): the robot follows the commanded offset "
        f"to {bandwidth_hz:.0f} Hz (gain {gain[-1]:.2f} at the perturbation's {cutoff_hz:g} Hz)"
    ]
    if bandwidth_hz < cutoff_hz:
        lines.append(
            "warning: the robot follows less than the perturbation's band (joint_position_tau, "
            "update_rate); the analysis uses the measured motion, smaller above that"
        )
    return lines


def _check_robot_rates(
    options: TrialOptions, monitor: TrialMonitor, check_alive: Callable[[], None]
) -> str:
    """Measure the robot's joint-state and force rates (:func:`pre_trial_checks`); a line."""
    profile = options.profile
    streams = [profile.resolve(t) for t in (profile.joint_state_topic, profile.force_topic)]

    def report() -> tuple[float, dict[str, str]]:
        seen = monitor.received.get(RECORDER_STATUS_TOPIC, 0)
        if not monitor.wait_for(
            lambda: monitor.received.get(RECORDER_STATUS_TOPIC, 0) > seen, 5.0, check_alive
        ):
            raise TrialError("the recorder's status stopped")
        return time.monotonic(), monitor.get(RECORDER_STATUS_TOPIC)

    t0, first = report()
    while True:
        t1, last = report()
        if t1 - t0 >= RATE_WINDOW_S:
            break
    rates = {
        topic: (int(last.get(topic, "0")) - int(first.get(topic, "0"))) / (t1 - t0)
        for topic in streams
    }
    slow = {t: r for t, r in rates.items() if r < (1.0 - RATE_TOLERANCE) * options.rate_hz}
    if slow:
        raise TrialError(
            f"the robot publishes slower than the trial's {options.rate_hz:g} Hz: "
            + ", ".join(f"{t} {r:.1f} Hz" for t, r in slow.items())
        )
    return "robot rates: " + ", ".join(f"{topic} {rate:.1f} Hz" for topic, rate in rates.items())


def progress_line(monitor: TrialMonitor, profile: RobotProfile) -> str:
    """Return one line of progress from the nodes' latest reports."""
    recorder, fri, ik, perturbation = (monitor.get(t) for t in STATUS_TOPICS)
    phase = perturbation.get("phase", "starting")
    if "elapsed_s" in perturbation:
        elapsed_s, remaining_s = (float(perturbation[k]) for k in ("elapsed_s", "remaining_s"))
        parts = [f"{phase} {elapsed_s:5.1f} s, remaining {remaining_s:5.1f} s"]
    else:
        parts = [phase]
    parts.append(
        f"recorded {recorder.get('messages', '?')} messages "
        f"({recorder.get(profile.resolve(profile.force_topic), '?')} force samples)"
    )
    if "solve_time_median_s" in ik:
        parts.append(
            f"IK median {float(ik['solve_time_median_s']) * 1e6:.0f} us p99 "
            f"{float(ik['solve_time_p99_s']) * 1e6:.0f} us, "
            f"failures {ik.get('solve_failures', '0')}, rejected {ik.get('inputs_rejected', '0')}"
        )
    if profile.reports_fri_state:
        parts.append(
            f"FRI {fri.get('session_state', '?')}, safety stops {fri.get('safety_stops', '?')}"
        )
    if fri.get("last_stop_reason"):
        parts.append(f"last stop: {fri['last_stop_reason']}")
    return " | ".join(parts)


# ----------------------------------------------------------------------------------------- trial
@dataclass
class TrialResult:
    """What :func:`run_trial` did: node exit codes, safety stops, where the analysis went."""

    trial_dir: Path
    node_exit_codes: dict[str, int]
    safety_stops: int
    analysis_dir: Path | None
    report_path: Path | None


def run_trial(options: TrialOptions, log: Callable[[str], None] = print) -> TrialResult:
    """Run one trial end to end: record it into ``options.trial_dir``, then analyse it.

    Raises
    ------
    TrialError
        The trial could not be run; the message has the failing node's log tail.
    """
    trial_dir = Path(options.trial_dir)
    if trial_dir.exists():
        raise TrialError(
            f"{trial_dir} exists already; choose a new trial name (nothing was overwritten)"
        )
    trial_dir.parent.mkdir(parents=True, exist_ok=True)
    # The recorder creates the bag directory itself; logs and parameters wait beside it until then.
    staging = Path(tempfile.mkdtemp(prefix=f".{trial_dir.name}.", dir=trial_dir.parent))
    env = graph_environment(domain_id=options.domain_id)
    domain_id = int(env["ROS_DOMAIN_ID"]) if "ROS_DOMAIN_ID" in env else None
    specs = trial_node_specs(options)
    graph = ProcessGraph(specs, staging, env)
    profile = options.profile
    monitor = TrialMonitor(
        domain_id,
        profile.namespace,
        profile.resolve(profile.joint_state_topic),
        pre_trial=options.pre_trial_duration_s > 0,
    )
    codes: dict[str, int] = {}
    try:

        def check_alive(allowed: tuple[str, ...] = ("pre_trial",)) -> None:
            for name, code in graph.exited().items():
                if name not in allowed:
                    raise TrialError(
                        f"{name} exited with code {code} during the trial; its log:\n"
                        f"{graph.processes[name].log_tail()}"
                    )

        log(
            f"trial {trial_dir}: {options.duration_s:g} s at {options.rate_hz:g} Hz, "
            f"seed {options.seed}, robot {options.robot}"
            + (f" in {profile.namespace}" if profile.namespace else "")
        )
        if graph.removed_shm_files:
            log(
                f"removed {len(graph.removed_shm_files)} Fast DDS shared-memory files that no "
                "process used (left by killed processes)"
            )
        for spec in specs:
            if spec.executable != "perturbation":
                graph.start(spec.node_name)
        robot_streams = [
            profile.resolve(t) for t in (profile.joint_state_topic, profile.force_topic)
        ]
        command_topic = profile.resolve(profile.command_topic)

        def robot_ready() -> bool:
            if profile.reports_fri_state:
                return monitor.get(FRI_STATE_TOPIC).get("session_state") in READY_STATES
            # a real robot's controller subscribes the commands (the recorder does too)
            return any(node != "recorder" for node in monitor.subscriber_nodes(command_topic))

        ready = {
            f"recorder records the robot ({', '.join(robot_streams)})": lambda: all(
                int(monitor.get(RECORDER_STATUS_TOPIC).get(topic, "0")) > 0
                for topic in robot_streams
            ),
            f"robot ready for commands (a subscriber of {command_topic})": robot_ready,
            "IK node up": lambda: bool(monitor.get(IK_DIAGNOSTICS_TOPIC)),
        }
        for what, condition in ready.items():
            if not monitor.wait_for(condition, options.start_timeout_s, check_alive):
                raise TrialError(
                    f"timed out after {options.start_timeout_s:g} s waiting until: {what}"
                )
        log("graph up: " + ", ".join(f"{p.name} (pid {p.pid})" for p in graph.processes.values()))
        for line in pre_trial_checks(options, specs, monitor, check_alive):
            log(line)
        if options.pre_trial_duration_s > 0:
            for line in run_pre_trial(options, specs, graph, monitor, check_alive):
                log(line)

        perturbation = graph.start("perturbation")

        def recorder_matched() -> bool:
            status = monitor.get(RECORDER_STATUS_TOPIC)
            return all(
                int(status.get(f"{profile.resolve(topic)} publishers", "0")) > 0
                for topic in PERTURBATION_TOPICS
            )

        if not monitor.wait_for(recorder_matched, options.start_timeout_s, check_alive):
            raise TrialError("the recorder did not connect to the perturbation's topics in time")
        if monitor.get(PERTURBATION_DIAGNOSTICS_TOPIC).get("phase") not in (
            None,
            "starting",
            "pre_roll",
        ):
            log(
                "warning: the recorder connected to the perturbation only after the perturbation "
                "had started; the bag misses its first samples"
            )
        started = time.monotonic()
        next_report = started + 1.0
        deadline = started + options.duration_s + options.start_timeout_s
        while perturbation.returncode() is None:
            check_alive()
            if time.monotonic() > deadline:
                raise TrialError(
                    "the perturbation did not end in time; its log:\n" + perturbation.log_tail()
                )
            if time.monotonic() >= next_report:
                log(progress_line(monitor, profile))
                next_report += 1.0
            time.sleep(0.05)
        if perturbation.returncode() != 0:
            raise TrialError(
                f"perturbation exited with code {perturbation.returncode()}:\n"
                f"{perturbation.log_tail()}"
            )
        time.sleep(0.3)  # the last samples reach the recorder
        safety_stops = monitor.safety_stops_in_trial
    finally:
        codes = graph.stop_all()
        monitor.close()
        _move_into_trial(staging, trial_dir)
    if codes.get("recorder") != 0:
        raise TrialError(
            f"the recorder exited with code {codes.get('recorder')}; see {trial_dir / 'logs'}"
        )
    log(f"bag written: {trial_dir} ({_size_mb(trial_dir):.1f} MB); safety stops: {safety_stops}")
    analysis_dir = report_path = None
    if options.analysis:
        analysis_dir = trial_dir / "analysis"
        report_path = run_analysis(trial_dir, analysis_dir, analysis_options(options), log)
    return TrialResult(trial_dir, codes, safety_stops, analysis_dir, report_path)


def analysis_options(options: TrialOptions) -> dict[str, Any]:
    """Return the :func:`analysis.analyse` options for a trial.

    The fit band is the perturbation's band; trials shorter than ``SHORT_TRIAL_S`` use 1 s
    segments.
    """
    cutoff_hz = options.cutoff_hz if options.cutoff_hz is not None else DEFAULT_CUTOFF_HZ
    values: dict[str, Any] = {"band_hz": (1.0, float(cutoff_hz))}
    if options.duration_s < SHORT_TRIAL_S:
        values["nperseg"] = int(options.rate_hz)
    profile = options.profile
    if not profile.publishes_pose:  # the displacement by FK of the recorded joints
        values["topics"] = {
            "displacement": None,
            "joints": profile.resolve(profile.joint_state_topic),
            "force": profile.resolve(profile.force_topic),
            "reference": profile.resolve("perturbation/offset"),
            "ground_truth": profile.resolve("sim_bridge/ground_truth"),  # a simulator's
        }
        values["base_frames"] = (profile.base_frame,)
    return values


def run_analysis(
    bag_dir: Path,
    out_dir: Path,
    options: Mapping[str, Any] | None = None,
    log: Callable[[str], None] = print,
) -> Path:
    """Analyse a recorded trial into ``out_dir`` and return the Markdown report's path.

    ``options`` are keyword arguments of :func:`analysis.analyse`.

    Raises
    ------
    TrialError
        The analysis failed; the message says why.
    """
    from . import analysis, analysis_cli

    try:
        result = analysis.analyse(
            bag_dir,
            out_dir=out_dir,
            progress=analysis_cli.ProgressBar("reading bag"),
            **(options or {}),
        )
    except analysis.AnalysisError as err:
        raise TrialError(f"the stiffness analysis of {bag_dir} failed: {err}") from err
    for line in result.summary_lines():
        log(line)
    return Path(out_dir) / "report.md"


def _move_into_trial(staging: Path, trial_dir: Path) -> None:
    """Move logs and parameters into the trial directory (made here if the recorder did not)."""
    trial_dir.mkdir(parents=True, exist_ok=True)
    for item in staging.iterdir():
        shutil.move(str(item), trial_dir / item.name)
    staging.rmdir()


def _size_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6


# ----------------------------------------------------------------------------------------- CLI
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="stiffness_experiment",
        description="Run an arm-stiffness trial through the ROS graph (sim_bridge or a real "
        "iiwa, iiwa_ik, perturbation, recorder) and analyse the recorded bag.",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=45.0,
        help="perturbation length [s] (default 45, as in the thesis)",
    )
    parser.add_argument(
        "--rate",
        type=float,
        default=500.0,
        choices=(100.0, 200.0, 500.0, 1000.0),
        help="FRI rate of the robot, the IK node and the perturbation [Hz] (default 500)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the perturbation, the arm's noise and drift"
    )
    parser.add_argument(
        "--cutoff", type=float, default=None, help="perturbation cutoff [Hz] (default: the node's)"
    )
    parser.add_argument(
        "--rms-mm", type=float, default=1.5, help="perturbation RMS per axis [mm] (default 1.5)"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="trial directory (default bags/trial_<UTC time>); must not exist",
    )
    parser.add_argument(
        "--compression",
        choices=("zstd", "none"),
        default="zstd",
        help="compression of the bag's chunks (default zstd: a 45 s trial is about 4 MB)",
    )
    parser.add_argument("--no-analysis", action="store_true", help="record only")
    parser.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help="ROS_DOMAIN_ID of the graph (default: inherited)",
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        help="real-time mode of the robot, IK and perturbation processes: SCHED_FIFO at this "
        "priority for all their threads and a CPU wake-up latency request (needs "
        "CAP_SYS_NICE; default 0: normal scheduling)",
    )
    parser.add_argument(
        "--lock-step",
        action="store_true",
        help="the simulated robot steps each period when the IK node has answered (up to "
        f"{LOCK_STEP_TIMEOUT_S:g} s), whatever the machine's load; the trial then takes longer "
        "than its duration on a slow machine",
    )
    parser.add_argument(
        "--robot",
        choices=sorted(ROBOTS),
        default="sim",
        help="sim (default): the simulator, FRI-like; lbr: a real iiwa driven by "
        "lbr_fri_ros2_stack in /lbr, started by you (forward_position_controller active, "
        "--rate its controller update rate); lbr_sim: the simulator emulating the stack",
    )
    parser.add_argument(
        "--pre-trial",
        type=float,
        default=None,
        metavar="SECONDS",
        help=f"a short perturbation before the trial that measures up to which frequency the "
        f"robot follows (default {PRE_TRIAL_S:g} s beside the stack, none with --robot sim; 0: "
        "none)",
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the ``stiffness_experiment`` command; 0 done, 1 trial failed, 2 bad options, 130 ^C."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    trial_dir = args.out or Path("bags") / datetime.datetime.now(datetime.timezone.utc).strftime(
        "trial_%Y%m%d_%H%M%S"
    )
    try:
        options = TrialOptions(
            trial_dir=trial_dir,
            duration_s=args.duration,
            rate_hz=args.rate,
            seed=args.seed,
            cutoff_hz=args.cutoff,
            rms_m=args.rms_mm * 1e-3,
            compression=args.compression,
            analysis=not args.no_analysis,
            domain_id=args.domain_id,
            realtime_priority=args.realtime_priority,
            lock_step=args.lock_step,
            robot=args.robot,
            pre_trial_s=args.pre_trial,
        )
    except ValueError as err:
        print(f"stiffness_experiment: {err}", file=sys.stderr)
        return 2
    try:
        result = run_trial(options, log=lambda line: print(line, flush=True))
    except TrialError as err:
        print(f"stiffness_experiment: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("stiffness_experiment: interrupted; the nodes were stopped", file=sys.stderr)
        return 130
    if result.report_path is not None:
        print(f"plots and report: {result.analysis_dir}  (report: {result.report_path})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
