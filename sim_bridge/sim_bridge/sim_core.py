"""rclpy-free core of the ``sim_bridge`` node: its configuration and one simulated FRI period.

:class:`SimConfig` holds every ROS parameter of the node (:mod:`iiwa_common.parameters`: field
name = parameter name; ``config/sim_bridge.yaml`` is generated from it). :class:`SimCore`
composes the robot (:mod:`.robot`), the FRI session (:mod:`.fri`) and the hand (:mod:`.limb`);
the node calls :meth:`SimCore.step` once per period. In the ``lbr_stack`` interface profile the
client of the FRI session is the emulated lbr_fri_ros2_stack (:mod:`.lbr_stack`): the command
given to :meth:`SimCore.step` is the forward controller's newest message, the stack smooths and
guards it and answers every period.

One period ``k`` (sample time ``t_k = t_0 + k * period_s``)
-------------------------------------------------------
1. the FRI session takes the newest command (or none) and the measured joints of ``t_{k-1}``
   and gives the servo reference (lbr_stack: the stack holds the newest forward command, writes
   it as its target at controller updates, and sends its smoothed, guarded command);
2. the robot steps from ``t_{k-1}`` to ``t_k`` (with the hand acting back on a compliant servo);
3. the hand's force at ``t_k`` from the end-effector position, velocity and acceleration;
4. the encoders measure ``q(t_k)`` (plus noise); the pose is the FK of the measured joints;
   the external joint torque is ``J^T F_measured`` (lbr_stack: low-passed by the stack; at
   controller updates :attr:`SimCore.stack` ``.readout`` holds what its broadcasters publish).

Joint angles in the DH convention (the node converts to KUKA's at the topic boundary, with
:func:`write_topic_values`, straight into the serialized messages). The rest
position of the hand is set each time the session enters COMMANDING_ACTIVE (the hand relaxes where
the experiment starts); :attr:`SimCore.ground_truth_version` counts its changes.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from iiwa_common.kinematics import (
    BASE_FRAME,
    KUKA_JOINT_SIGN,
    N_JOINTS,
    RobotModel,
    dh_from_kuka,
    iiwa14_flange_model,
)
from iiwa_common.parameters import (
    check_joint_names,
    check_parameters,
    joint_names_param,
    param,
    realtime_priority_param,
    tool_length_param,
)

from . import lbr_stack
from .fri import FriConfig, FriSession, SessionState, Transition
from .lbr_stack import LbrStackClient, StackConfig
from .limb import DEFAULT_LIMB, HumanLimb, LimbForces, LimbImpedance, ground_truth
from .robot import SUPPORTED_PERIODS_S, HandCoupling, SimulatedRobot

#: A comfortable pose in front of the robot, KUKA convention: flange 0.62 m out, 0.46 m up,
#: pointing down.
DEFAULT_Q_INITIAL_KUKA = (0.0, 0.6, 0.0, -1.3, 0.0, 1.2, 0.0)
#: The interfaces the simulator speaks (``interface_profile``).
FRI_PROFILE, LBR_STACK_PROFILE = "fri", "lbr_stack"
INTERFACE_PROFILES = (FRI_PROFILE, LBR_STACK_PROFILE)


def _flat(matrix: NDArray[np.float64]) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(matrix).ravel())


@dataclass(frozen=True)
class SimConfig:
    """Validated, immutable configuration of the simulator; field names are its ROS parameters.

    All parameters are read at start (the node does not change them at run time). Lists are
    tuples here and lists on the parameter server; matrices are 9 values, row-major. Derived:
    ``model`` (iiwa 14 with the tool length), ``impedance`` (the limb) and ``q_initial_dh``.
    """

    period_s: float = param(
        0.002, "FRI period [s]: 0.001, 0.002, 0.005 or 0.01.", choices=SUPPORTED_PERIODS_S
    )
    servo_bandwidth_hz: float = param(
        20.0, "Natural frequency of the joint position servos [Hz].", gt=0.0
    )
    servo_damping_ratio: float = param(0.7, "Damping ratio of the joint position servos.", gt=0.0)
    joint_stiffness_nm_per_rad: float = param(
        0.0,
        "Servo stiffness of every joint [Nm/rad]: 0 = infinitely stiff (the hand cannot move the "
        "robot); > 0 lets the hand force act back through J^T F.",
        ge=0.0,
    )
    initial_joint_positions: tuple[float, ...] = param(
        DEFAULT_Q_INITIAL_KUKA, "Joint positions at start [rad], KUKA convention, iiwa_joint_1..7."
    )
    tool_length_m: float = tool_length_param()  # as the IK node's
    limb_inertia_kg: tuple[float, ...] = param(
        _flat(DEFAULT_LIMB.inertia), "Hand inertia I [kg], 3x3 row-major, base frame."
    )
    limb_viscosity_n_s_per_m: tuple[float, ...] = param(
        _flat(DEFAULT_LIMB.viscosity), "Hand viscosity B [N s/m], 3x3 row-major, base frame."
    )
    limb_stiffness_n_per_m: tuple[float, ...] = param(
        _flat(DEFAULT_LIMB.stiffness), "Hand stiffness K [N/m], 3x3 row-major, base frame."
    )
    force_noise_std_n: float = param(
        0.5, "White noise on the measured force, std per axis [N].", ge=0.0
    )
    force_drift_rms_n: float = param(
        0.3, "Slow voluntary force drift of the hand, RMS per axis [N].", ge=0.0
    )
    force_drift_bandwidth_hz: float = param(
        0.5, "Cut-off of the voluntary drift (2nd-order low-pass) [Hz].", gt=0.0
    )
    position_noise_std_rad: float = param(
        0.0, "White noise on the measured joint positions, std [rad].", ge=0.0
    )
    seed: int = param(0, "Seed of every random stream (drift, force noise, position noise).", ge=0)
    command_timeout_periods: int = param(
        100,
        "Periods without a command after which commanding stops (safety stop command_timeout).",
        ge=1,
    )
    start_tolerance_rad: float = param(
        0.05,
        "COMMANDING_WAIT accepts a first command only this close to the measured joints [rad].",
        gt=0.0,
    )
    max_command_deviation_rad: float = param(
        0.2,
        "A command further than this from the measured joints is a jump: safety stop [rad].",
        gt=0.0,
    )
    auto_start_commanding: bool = param(
        True,
        "Go to COMMANDING_WAIT by itself when the session is first MONITORING_READY (no service "
        "call).",
    )
    qos_depth: int = param(
        100,
        "History depth of the published topics (reliable, keep-last; covers the periods a "
        "late loop publishes back to back, so that a reliable recorder loses none).",
        ge=1,
        le=10_000,
    )
    lock_step_timeout_s: float = param(
        0.0,
        "Lock-step (0: real time): while commanding, each period waits up to this long for the "
        "client's answer to the sample just published before the robot steps, and never skips "
        "ahead; the guard counts time in periods [s].",
        ge=0.0,
        le=10.0,
    )
    spin_wait_s: float = param(
        5e-5,
        "Busy-wait this long before each deadline instead of sleeping [s] (less jitter, more "
        "CPU).",
        ge=0.0,
    )
    realtime_priority: int = realtime_priority_param()
    joint_names: tuple[str, ...] = joint_names_param()
    base_frame: str = param(
        BASE_FRAME, "frame_id of the end-effector pose and the wrench (the robot's base frame)."
    )
    interface_profile: str = param(
        FRI_PROFILE,
        "The interface: 'fri' (iiwa/joint_command in; joint_states, iiwa/ee_pose, "
        "iiwa/ee_wrench, iiwa/commanded_joint_states every period) or 'lbr_stack' "
        "(lbr_fri_ros2_stack's ros2_control: forward_position_controller/commands in, "
        "joint_states and force_torque_broadcaster/wrench at the controller rate, command "
        "smoothing, the stack's command guard; the lbr_stack parameters below).",
        choices=INTERFACE_PROFILES,
    )
    controller_update_rate_hz: int = param(
        lbr_stack.DEFAULT_CONTROLLER_UPDATE_RATE_HZ,
        "lbr_stack: controller manager update_rate [Hz]: joint states and the wrench are "
        "published, and the newest forward command becomes the target, at this rate; it divides "
        "the FRI rate 1/period_s.",
        ge=1,
    )
    joint_position_tau_s: float = param(
        lbr_stack.DEFAULT_JOINT_POSITION_TAU_S,
        "lbr_stack: time constant of the stack's command smoothing at every FRI sample [s] "
        "(joint_position_tau; 0: none).",
        ge=0.0,
    )
    drive_velocity_limit_scale: float = param(
        1.5,
        "lbr_stack: the servos saturate at this times the joint velocity limits (fri: at the "
        "limits), so that commands too fast for the robot show in the measured velocity that "
        "the stack's command guard checks.",
        ge=1.0,
    )
    external_torque_cutoff_hz: float = param(
        lbr_stack.DEFAULT_EXTERNAL_TORQUE_CUTOFF_HZ,
        "lbr_stack: cut-off of the stack's low-pass of the external joint torque at every FRI "
        "sample [Hz] (external_torque_cutoff_frequency), below the Nyquist frequency.",
        gt=0.0,
    )
    ft_update_rate_hz: int = param(
        lbr_stack.DEFAULT_FT_UPDATE_RATE_HZ,
        "lbr_stack: update rate of the estimated force-torque sensor [Hz]; it divides "
        "controller_update_rate_hz.",
        ge=1,
    )
    ft_damping: float = param(
        lbr_stack.DEFAULT_FT_DAMPING,
        "lbr_stack: damping of the flange Jacobian's damped pseudo-inverse in the wrench "
        "estimate.",
        gt=0.0,
    )
    ft_thresholds: tuple[float, ...] = param(
        lbr_stack.DEFAULT_FT_THRESHOLDS,
        "lbr_stack: soft deadband of the estimated wrench, per component in the base frame: "
        "force x, y, z [N], torque x, y, z [Nm].",
    )
    flange_frame: str = param(
        "",
        "lbr_stack: frame_id of the estimated wrench, KUKA's flange; '': base_frame's prefix "
        "and link_ee (lbr_link_0 -> lbr_link_ee).",
    )

    model: RobotModel = field(init=False, repr=False, compare=False)
    impedance: LimbImpedance = field(init=False, repr=False, compare=False)
    q_initial_dh: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    #: the servos' limits: ``model``, or its velocity limits scaled (lbr_stack)
    drive_model: RobotModel = field(init=False, repr=False, compare=False)
    #: the lbr_stack profile's configuration (None in the fri profile)
    stack: StackConfig | None = field(init=False, repr=False, compare=False)
    #: frame_id of the estimated wrench (lbr_stack; '' in the fri profile)
    wrench_frame: str = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_parameters(self)
        check_joint_names(self.joint_names)
        if not self.base_frame:
            raise ValueError("base_frame must not be empty")
        nyquist_hz = 0.5 / self.period_s
        for name in ("servo_bandwidth_hz", "force_drift_bandwidth_hz"):
            if getattr(self, name) >= nyquist_hz:
                raise ValueError(
                    f"{name}={getattr(self, name)!r} must be below the Nyquist frequency "
                    f"{nyquist_hz:g} Hz"
                )
        if self.spin_wait_s >= self.period_s:
            raise ValueError(
                f"spin_wait_s={self.spin_wait_s!r} must be below period_s={self.period_s!r}"
            )
        model = iiwa14_flange_model(self.tool_length_m)
        q_initial = np.array(self.initial_joint_positions, dtype=np.float64)
        if q_initial.shape != (N_JOINTS,) or not model.within_limits(dh_from_kuka(q_initial)):
            raise ValueError(
                f"initial_joint_positions={self.initial_joint_positions!r} must be {N_JOINTS} "
                "values within the joint limits"
            )
        try:
            impedance = LimbImpedance(
                *(
                    np.array(values, dtype=np.float64)
                    for values in (
                        self.limb_inertia_kg,
                        self.limb_viscosity_n_s_per_m,
                        self.limb_stiffness_n_per_m,
                    )
                )
            )
        except ValueError as err:
            raise ValueError(f"limb_*: {err}") from err
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "impedance", impedance)
        object.__setattr__(self, "q_initial_dh", dh_from_kuka(q_initial))
        stack, drive_model, wrench_frame = None, model, ""
        if self.interface_profile == LBR_STACK_PROFILE:
            stack, wrench_frame = self._stack_config(model)
            drive_model = replace(model, v_max=model.v_max * self.drive_velocity_limit_scale)
        object.__setattr__(self, "stack", stack)
        object.__setattr__(self, "drive_model", drive_model)
        object.__setattr__(self, "wrench_frame", wrench_frame)

    def _stack_config(self, model: RobotModel) -> tuple[StackConfig, str]:
        """Validate the lbr_stack parameters; ``(StackConfig, frame_id of the wrench)``."""
        if self.lock_step_timeout_s > 0.0:
            raise ValueError(
                f"lock_step_timeout_s={self.lock_step_timeout_s!r}: lock-step is not available "
                "in the lbr_stack profile (it runs in real time only)"
            )
        wrench_frame = self.flange_frame
        if not wrench_frame:
            prefix, found, rest = self.base_frame.rpartition("link_0")
            if not found or rest:
                raise ValueError(
                    f"flange_frame='' takes base_frame's prefix, but base_frame="
                    f"{self.base_frame!r} does not end in link_0: set flange_frame"
                )
            wrench_frame = f"{prefix}link_ee"
        try:
            stack = StackConfig(
                period_s=self.period_s,
                controller_update_rate_hz=self.controller_update_rate_hz,
                ft_update_rate_hz=self.ft_update_rate_hz,
                joint_position_tau_s=self.joint_position_tau_s,
                external_torque_cutoff_hz=self.external_torque_cutoff_hz,
                ft_damping=self.ft_damping,
                ft_thresholds=self.ft_thresholds,
                model=model,
                flange_model=iiwa14_flange_model(),
                joint_names=self.joint_names,
            )
        except ValueError as err:
            raise ValueError(f"interface_profile='lbr_stack': {err}") from err
        return stack, wrench_frame

    def replace(self, **changes: Any) -> SimConfig:
        """Return a validated copy with ``changes`` applied."""
        return replace(self, **changes)

    def fri_config(self) -> FriConfig:
        """Return the FRI session's part of the configuration."""
        return FriConfig(
            period_s=self.period_s,
            command_timeout_periods=self.command_timeout_periods,
            start_tolerance_rad=self.start_tolerance_rad,
            max_command_deviation_rad=self.max_command_deviation_rad,
            model=self.model,
            motion_checks=self.stack is None,  # lbr_stack: the stack's guard
        )


class SimSample(NamedTuple):
    """The simulated state at sample ``period_index`` (``t_0 + period_index * period_s``), DH.

    q, qdot : (7,) true joint positions [rad] and velocities [rad/s].
    q_measured : (7,) joint positions as measured (with noise).
    tau_external : (7,) ``J^T F_measured`` [Nm].
    T_base_ee : 4x4 FK of ``q_measured``.
    ee_position, ee_velocity, ee_acceleration : (3,) true end-effector motion, base frame.
    forces : hand forces (impedance, true, measured) [N], base frame.
    """

    period_index: int
    q: NDArray[np.float64]
    qdot: NDArray[np.float64]
    q_measured: NDArray[np.float64]
    tau_external: NDArray[np.float64]
    T_base_ee: NDArray[np.float64]
    ee_position: NDArray[np.float64]
    ee_velocity: NDArray[np.float64]
    ee_acceleration: NDArray[np.float64]
    forces: LimbForces


@numba.njit(cache=True)
def _topic_values_kernel(
    sign, q_measured, qdot, tau_external, T, force, position, velocity, effort, pose, wrench_force
):
    """Compute :func:`write_topic_values` (the quaternion as kinematics.matrix_to_quaternion)."""
    for i in range(q_measured.shape[0]):
        position[i] = q_measured[i] * sign[i]
        velocity[i] = qdot[i] * sign[i]
        effort[i] = tau_external[i] * sign[i]
    for r in range(3):
        pose[r] = T[r, 3]
        wrench_force[r] = force[r]
    # Shepperd's method, branching on the largest diagonal term (never the root of a small number)
    trace = T[0, 0] + T[1, 1] + T[2, 2]
    if trace > max(T[0, 0], T[1, 1], T[2, 2]):
        s = 2.0 * math.sqrt(1.0 + trace)
        x, y, z, w = (
            (T[2, 1] - T[1, 2]) / s,
            (T[0, 2] - T[2, 0]) / s,
            (T[1, 0] - T[0, 1]) / s,
            0.25 * s,
        )
    elif T[0, 0] >= T[1, 1] and T[0, 0] >= T[2, 2]:
        s = 2.0 * math.sqrt(1.0 + T[0, 0] - T[1, 1] - T[2, 2])
        x, y, z, w = (
            0.25 * s,
            (T[0, 1] + T[1, 0]) / s,
            (T[0, 2] + T[2, 0]) / s,
            (T[2, 1] - T[1, 2]) / s,
        )
    elif T[1, 1] >= T[2, 2]:
        s = 2.0 * math.sqrt(1.0 + T[1, 1] - T[0, 0] - T[2, 2])
        x, y, z, w = (
            (T[0, 1] + T[1, 0]) / s,
            0.25 * s,
            (T[1, 2] + T[2, 1]) / s,
            (T[0, 2] - T[2, 0]) / s,
        )
    else:
        s = 2.0 * math.sqrt(1.0 + T[2, 2] - T[0, 0] - T[1, 1])
        x, y, z, w = (
            (T[0, 2] + T[2, 0]) / s,
            (T[1, 2] + T[2, 1]) / s,
            0.25 * s,
            (T[1, 0] - T[0, 1]) / s,
        )
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        norm = -norm  # the hemisphere w >= 0
    pose[3], pose[4], pose[5], pose[6] = x / norm, y / norm, z / norm, w / norm


def write_topic_values(
    sample: SimSample,
    joint_position: NDArray[np.float64],
    joint_velocity: NDArray[np.float64],
    joint_effort: NDArray[np.float64],
    pose: NDArray[np.float64],
    force: NDArray[np.float64],
) -> None:
    """Write what the node publishes of ``sample`` into the given arrays (views of messages).

    ``joint_position``, ``joint_velocity``, ``joint_effort`` (7,): measured positions, velocities
    and external torques ``J^T F_measured`` in KUKA's joint convention; ``pose`` (7,): position and
    quaternion (x, y, z, w; w >= 0) of ``T_base_ee``; ``force`` (3,): the measured hand force,
    base frame. One compiled call.
    """
    _topic_values_kernel(
        KUKA_JOINT_SIGN,
        sample.q_measured,
        sample.qdot,
        sample.tau_external,
        sample.T_base_ee,
        sample.forces.measured,
        joint_position,
        joint_velocity,
        joint_effort,
        pose,
        force,
    )


class SimCore:
    """Robot + FRI session + hand, one :meth:`step` per period.

    ``stack`` is the emulated lbr_fri_ros2_stack (:class:`~.lbr_stack.LbrStackClient`) in the
    lbr_stack profile, else None.

    Thread safety: :meth:`step` (the cyclic loop) and :meth:`request_commanding` /
    :meth:`restart` / :meth:`fri_status` / :meth:`ground_truth` (executor: service, diagnostics)
    take one lock.
    """

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        seeds = np.random.SeedSequence(config.seed).spawn(2)
        self.robot = SimulatedRobot(
            config.q_initial_dh,
            config.period_s,
            config.servo_bandwidth_hz,
            config.servo_damping_ratio,
            config.joint_stiffness_nm_per_rad,
            config.position_noise_std_rad,
            seeds[0],
            config.drive_model,
        )
        self.limb = HumanLimb(
            config.impedance,
            config.period_s,
            config.force_noise_std_n,
            config.force_drift_rms_n,
            config.force_drift_bandwidth_hz,
            seeds[1],
        )
        self.fri = FriSession(config.fri_config())
        self.index = 0
        self.ground_truth_version = 0
        self._auto_start_pending = config.auto_start_commanding
        self._hand: HandCoupling | None = None
        self._q_measured = self.robot.measured_positions()
        self._lock = threading.Lock()
        self.stack = (
            None if config.stack is None else LbrStackClient(config.stack, self._q_measured)
        )
        self.fri.open(self._q_measured)

    def controller_update_due(self) -> bool:
        """Tell whether the newest sample is a controller update (fri profile: every sample).

        lbr_stack: the node publishes the joint states and the wrench of such a sample and then
        takes the newest forward command.
        """
        return self.stack is None or self.stack.is_controller_update(self.index)

    def step(
        self,
        q_command: NDArray[np.float64] | None = None,
        on_time: bool = True,
        elapsed_s: float | None = None,
    ) -> SimSample:
        """One period with the newest command (DH, or None); see the module notes for the order.

        lbr_stack: ``q_command`` is a new forward command (held until the next), ``elapsed_s`` is
        not used.
        """
        with self._lock:
            return self._step(q_command, on_time, elapsed_s)

    def _step(
        self, q_command: NDArray[np.float64] | None, on_time: bool, elapsed_s: float | None
    ) -> SimSample:
        """:meth:`step` with the lock held."""
        fri, stack = self.fri, self.stack
        was_active = fri.commanding
        if stack is None:
            reference = fri.cycle(q_command, self._q_measured, on_time, elapsed_s)
        else:
            if q_command is not None:
                stack.receive(q_command)
            command, stop = stack.cycle(self.index, fri.state, self._q_measured)
            client_stop = None if stop is None else (stop.reason.value, stop.detail)
            reference = fri.cycle(command, self._q_measured, on_time, None, client_stop)
        if self._auto_start_pending and fri.state is SessionState.MONITORING_READY:
            self._auto_start_pending = False
            fri.request_commanding()
        robot, limb = self.robot, self.limb
        if fri.commanding and not was_active:
            rest = robot.ee_position.copy()
            limb.start(rest)
            impedance = limb.impedance
            self._hand = HandCoupling(
                impedance.inertia,
                impedance.viscosity,
                impedance.stiffness,
                rest,
                limb.drift.copy(),
            )
            self.ground_truth_version += 1
        return self._physics_step(reference)

    def advance(self, periods: int) -> SimSample:
        """Run ``periods`` periods of physics on the reference in force; the last sample.

        For periods the simulator's own loop missed (it was held off the CPU): the robot and the
        hand go on in simulated time, so that every sample's state belongs to its stamp; the FRI
        session does not count them (no client missed a cycle). lbr_stack: the emulated stack
        is part of the robot's side and runs those periods too (as :meth:`step` without a new
        forward command): only the messages of their controller updates are missing.
        """
        if periods < 1:
            raise ValueError(f"periods={periods} must be >= 1")
        with self._lock:
            if self.stack is not None:
                for _ in range(periods):
                    sample = self._step(None, True, None)
                return sample
            reference = self.fri.reference
            for _ in range(periods):
                sample = self._physics_step(reference)
            return sample

    def _physics_step(self, reference: NDArray[np.float64]) -> SimSample:
        """One period of robot and hand toward ``reference``; the new sample (lock held)."""
        robot, limb, hand = self.robot, self.limb, self._hand
        if hand is not None:
            hand.exogenous_force[:] = limb.drift  # the previous sample's drift: it is slow
        robot.step(reference, hand)
        forces = limb.step(robot.ee_position, robot.ee_velocity, robot.ee_acceleration)
        q_measured = robot.measured_positions()
        self._q_measured = q_measured
        T = robot.T_base_ee if robot.position_noise_std_rad == 0.0 else robot.pose_of(q_measured)
        self.index += 1
        tau_external = robot.external_torque(forces.measured)
        if self.stack is not None:
            self.stack.measure(self.index, q_measured, tau_external)
        return SimSample(
            self.index,
            robot.q,
            robot.qdot,
            q_measured,
            tau_external,
            T,
            robot.ee_position,
            robot.ee_velocity,
            robot.ee_acceleration,
            forces,
        )

    def request_commanding(self) -> tuple[bool, str]:
        """(Re)start commanding (the ``/iiwa/start_commanding`` service)."""
        with self._lock:
            return self.fri.request_commanding()

    def restart(self) -> tuple[bool, str]:
        """lbr_stack: restart the robot app after a stop (the ``~/restart`` service).

        Outside COMMANDING_WAIT / COMMANDING_ACTIVE the stack forgets its held command and its
        guard's memory (:meth:`~.lbr_stack.LbrStackClient.restart`: the robot holds its
        measured position until the next forward command), then commanding starts again
        (:meth:`~.fri.FriSession.request_commanding`).
        """
        with self._lock:
            fri = self.fri
            active = fri.state in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
            if self.stack is not None and not active:
                self.stack.restart()
            return fri.request_commanding()

    def fri_status(self) -> tuple[int, str, dict[str, str]]:
        """``(version, session state name, contract values)`` of the FRI session."""
        with self._lock:
            return self.fri.version, self.fri.state.name, self.fri.status()

    def transitions_since(self, seen: int) -> tuple[int, list[Transition], str]:
        """``(transitions so far, those after the first seen ones, last stop detail)``.

        The list holds at most the session's history (the oldest may be gone).
        """
        with self._lock:
            fri = self.fri
            new = min(fri.transitions - seen, len(fri.history))
            return (
                fri.transitions,
                list(fri.history)[len(fri.history) - new :],
                fri.last_stop_detail,
            )

    def ground_truth(self) -> dict[str, Any]:
        """Return the contract's ground-truth dict."""
        with self._lock:
            return ground_truth(
                self.limb,
                self.config.position_noise_std_rad,
                self.config.seed,
                self.config.period_s,
                joint_stiffness_nm_per_rad=self.config.joint_stiffness_nm_per_rad,
                servo_bandwidth_hz=self.config.servo_bandwidth_hz,
                servo_damping_ratio=self.config.servo_damping_ratio,
            )


def compile_kernels(config: SimConfig) -> None:
    """Run every compiled kernel of a period once, on a scratch core of ``config``.

    numba compiles a kernel (or loads it from its cache: milliseconds) at its first call; done
    before the cyclic loop starts, the first periods are not late for it.
    """
    scratch = SimCore(config)
    sample = scratch.step(None)
    scratch.fri.check_command(sample.q_measured, sample.q_measured, config.period_s)
    if scratch.stack is not None:  # the client's command, guard, filter and estimate
        scratch.stack.cycle(0, SessionState.COMMANDING_WAIT, sample.q_measured)
        scratch.stack.measure(0, sample.q_measured, sample.tau_external)
    scratch.limb.start(sample.ee_position)
    scratch.limb.step(sample.ee_position, sample.ee_velocity, sample.ee_acceleration)
    write_topic_values(sample, *(np.empty(n) for n in (N_JOINTS, N_JOINTS, N_JOINTS, 7, 3)))
