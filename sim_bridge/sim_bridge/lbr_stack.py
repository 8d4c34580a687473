"""What lbr_fri_ros2_stack puts between a client and the robot, emulated (no rclpy).

The ``lbr_stack`` interface profile of the simulator (:class:`~.sim_core.SimConfig`) makes it look
like lbr-stack/lbr_fri_ros2_stack on a real iiwa: ros2_control's ``forward_position_controller``
(std_msgs/Float64MultiArray in), the stack's FRI client with its command smoothing and command
guard, ``joint_state_broadcaster`` and the estimated force-torque sensor. :class:`LbrStackClient`
is that emulation, one :meth:`LbrStackClient.cycle` and one :meth:`LbrStackClient.measure` per FRI
period; the pieces are small functions beside it.

Timing (FRI sample ``k``, sample time ``dt`` = the FRI period)
--------------------------------------------------------------
* Every sample, in every session state: the external joint torque is low-passed,
  ``tau_k = alpha tau_ext_k + (1 - alpha) tau_{k-1}`` from 0 (the stack's ExponentialFilter, alpha
  from a cut-off, :func:`cutoff_alpha`).
* Every sample in COMMANDING_WAIT / COMMANDING_ACTIVE: the command the client sends is
  ``c_k = a target + (1 - a) c_{k-1}``, ``a = 1 - exp(-dt / joint_position_tau_s)``
  (:func:`smoothing_alpha`); on every change of the session state and in every COMMANDING_WAIT
  period the target and the command are the measured position, and so is the target while no
  valid command is held (NaN in ros2_control's command interfaces). The command guard then checks
  ``c_k`` within the joint limits and the MEASURED velocity
  ``|q_k - q_prev| / dt <= v_max`` (``q_prev`` the measured position of the last check that
  passed; the first check after a (re)start passes and records it): :class:`CommandGuard`,
  ``command_guard_variant: default``. A refused command ends the session (the stack throws in
  its FRI thread and the connection drops).
* Controller updates, every ``controller_every`` samples (``update_rate`` of the controller
  manager, 100 Hz): ``read`` (joint states: measured positions, their finite difference over
  the controller period, the filtered torque; the newest wrench estimate), then ``write``: in
  COMMANDING_ACTIVE the command the forward controller holds (the newest message received, kept
  without timeout) becomes the target. The target changes at controller updates only.
* Force-torque updates, every ``ft_every`` samples (``estimated_ft_sensor.update_rate``, <= the
  controller rate): :func:`estimate_wrench` of the measured joints and the filtered torque.

Conventions: joints in the DH convention of :mod:`iiwa_common.kinematics` (every operation here
is elementwise or through ``J tau`` and ``J J^T``, which the KUKA sign flip leaves unchanged);
the wrench rows are force [N] then torque [Nm] at KUKA's flange ``<prefix>link_ee``, in the
flange frame, the torque about the flange origin.

Sources: lbr_fri_ros2 ``src/command_guard.cpp``, ``src/ft_estimator.cpp``, ``src/filters.cpp``,
``include/lbr_fri_ros2/pinv.hpp``, ``src/interfaces/*.cpp``; lbr_ros2_control
``src/system_interface.cpp``, ``config/lbr_controllers.yaml``; lbr_description
``ros2_control/lbr_system_config.yaml`` (defaults: :data:`DEFAULT_CONTROLLER_UPDATE_RATE_HZ` ...).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from iiwa_common.kinematics import (
    IIWA14,
    KUKA_JOINT_SIGN,
    N_JOINTS,
    RobotModel,
    frame_transforms,
    geometric_jacobian_kernel,
    iiwa14_flange_model,
)

from .fri import SessionState

#: The stack's defaults: controller manager ``update_rate`` [Hz] (lbr_controllers.yaml).
DEFAULT_CONTROLLER_UPDATE_RATE_HZ = 100
#: ``estimated_ft_sensor.update_rate`` [Hz] (lbr_system_config.yaml).
DEFAULT_FT_UPDATE_RATE_HZ = 100
#: ``joint_position_tau`` [s], the command smoothing of newer stack versions.
DEFAULT_JOINT_POSITION_TAU_S = 0.04
#: ``external_torque_cutoff_frequency`` [Hz] (lbr_system_config.yaml).
DEFAULT_EXTERNAL_TORQUE_CUTOFF_HZ = 10.0
#: ``estimated_ft_sensor.damping`` of the damped pseudo-inverse.
DEFAULT_FT_DAMPING = 0.2
#: ``force_{x,y,z}_th`` [N], ``torque_{x,y,z}_th`` [Nm] of the estimated wrench.
DEFAULT_FT_THRESHOLDS = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5)
#: Rows of a wrench.
WRENCH_SIZE = 6
_ACTIVE_STATES = (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)


# ---------------------------------------------------------------------- compiled per-sample path
@numba.njit(cache=True)
def _smoothing_kernel(x, y, alpha):
    """Write ``y = alpha x + (1 - alpha) y`` in place (every joint)."""
    for i in range(y.shape[0]):
        y[i] = alpha * x[i] + (1.0 - alpha) * y[i]


@numba.njit(cache=True)
def _command_kernel(target, command, q_measured, alpha):
    """Smooth ``command`` toward ``target`` in place; a non-finite target is the measured joints.

    Then ``target`` and ``command`` both start from ``q_measured`` (the stack's init_command).
    """
    n = target.shape[0]
    for i in range(n):
        if not math.isfinite(target[i]):
            for j in range(n):
                target[j] = q_measured[j]
                command[j] = q_measured[j]
            break
    _smoothing_kernel(target, command, alpha)


@numba.njit(cache=True)
def _guard_kernel(command, q_measured, q_previous, has_previous, q_min, q_max, v_max, dt):
    """Return ``(check, joint)``: 0 a joint limit, 1 the measured velocity (-1: none fails).

    The joint is the first outside its limits, or the one furthest beyond its velocity limit.
    ``q_previous`` takes ``q_measured`` when no check fails.
    """
    n = command.shape[0]
    for i in range(n):
        if command[i] < q_min[i] or command[i] > q_max[i]:
            return 0, i
    if has_previous:
        worst, worst_ratio = -1, 1.0
        for i in range(n):
            ratio = abs(q_measured[i] - q_previous[i]) / dt / v_max[i]
            if ratio > worst_ratio:
                worst, worst_ratio = i, ratio
        if worst >= 0:
            return 1, worst
    for i in range(n):
        q_previous[i] = q_measured[i]
    return -1, -1


# ------------------------------------------------------------------------------------ the pieces
def smoothing_alpha(sample_time_s: float, tau_s: float) -> float:
    """Return ``1 - exp(-sample_time_s / tau_s)``, the stack's command smoothing gain (1 if tau 0).

    A step of the target reaches ``1 - exp(-t / tau_s)`` of its height at the sample times ``t``.
    """
    if not (math.isfinite(sample_time_s) and sample_time_s > 0.0):
        raise ValueError(f"{sample_time_s=} must be > 0")
    if not (math.isfinite(tau_s) and tau_s >= 0.0):
        raise ValueError(f"{tau_s=} must be >= 0 (0: no smoothing)")
    return 1.0 if tau_s == 0.0 else -math.expm1(-sample_time_s / tau_s)


def cutoff_alpha(cutoff_hz: float, sample_time_s: float) -> float:
    """Return the gain of the stack's ExponentialFilter with a -3 dB cut-off ``cutoff_hz``.

    ``alpha = cos w - 1 + sqrt(cos^2 w - 4 cos w + 3)``, ``w = 2 pi sample_time_s cutoff_hz``
    (lbr_fri_ros2 ``filters.cpp``), for cut-offs below the Nyquist frequency.
    """
    if not (math.isfinite(sample_time_s) and sample_time_s > 0.0):
        raise ValueError(f"{sample_time_s=} must be > 0")
    if not (math.isfinite(cutoff_hz) and 0.0 < cutoff_hz < 0.5 / sample_time_s):
        raise ValueError(f"{cutoff_hz=} must be in (0, {0.5 / sample_time_s:g}) Hz (Nyquist)")
    c = math.cos(2.0 * math.pi * sample_time_s * cutoff_hz)
    return c - 1.0 + math.sqrt(c * c - 4.0 * c + 3.0)


class ExponentialFilter:
    """Elementwise exponential smoothing ``y_k = alpha x_k + (1 - alpha) y_{k-1}``.

    control_toolbox's ``exponentialSmoothing``, as the stack applies it to its command and to the
    measured torques. ``value`` is the state (a new array after each :meth:`update`).
    """

    def __init__(self, alpha: float, initial: ArrayLike) -> None:
        if not (math.isfinite(alpha) and 0.0 <= alpha <= 1.0):
            raise ValueError(f"{alpha=} must be in [0, 1]")
        self.alpha = float(alpha)
        self.value: NDArray[np.float64] = np.array(initial, dtype=np.float64)

    def reset(self, value: ArrayLike) -> None:
        """Set the state to ``value``."""
        self.value = np.array(value, dtype=np.float64)

    def update(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Take one sample ``x`` (float64, the state's shape); return the state (in place)."""
        _smoothing_kernel(x, self.value, self.alpha)
        return self.value


def soft_deadband(values: ArrayLike, thresholds: ArrayLike) -> NDArray[np.float64]:
    """Return ``sign(v) * max(|v| - th, 0)`` elementwise (the estimated wrench's thresholds)."""
    v = np.asarray(values, dtype=np.float64)
    return np.sign(v) * np.maximum(np.abs(v) - np.asarray(thresholds, dtype=np.float64), 0.0)


def damped_wrench(
    jacobian: NDArray[np.float64], tau: NDArray[np.float64], damping: float
) -> NDArray[np.float64]:
    """Return ``pinv_damped(J)^T tau``: the wrench whose ``J^T w`` is closest to ``tau``, damped.

    ``pinv_damped(J) = V diag(s / (s^2 + damping^2)) U^T`` (lbr_fri_ros2 ``pinv.hpp``) equals
    ``J^T (J J^T + damping^2 I)^-1``, so the wrench is ``solve(J J^T + damping^2 I, J tau)``.
    ``damping`` 0 is the plain pseudo-inverse (``LinAlgError`` where J loses rank).
    """
    if not (math.isfinite(damping) and damping >= 0.0):
        raise ValueError(f"{damping=} must be >= 0")
    J = np.asarray(jacobian, dtype=np.float64)
    gram = J @ J.T + damping * damping * np.eye(J.shape[0])
    wrench = np.linalg.solve(gram, J @ np.asarray(tau, dtype=np.float64))
    return np.asarray(wrench, dtype=np.float64)


class WrenchEstimate(NamedTuple):
    """The estimator's stages: base frame before and after the deadband, then the flange frame.

    Each (6,): force [N], torque [Nm] about the flange origin.
    """

    raw_base: NDArray[np.float64]
    base: NDArray[np.float64]
    flange: NDArray[np.float64]


def estimate_wrench(
    jacobian: NDArray[np.float64],
    R_base_flange: NDArray[np.float64],
    tau_external: NDArray[np.float64],
    damping: float = DEFAULT_FT_DAMPING,
    thresholds: ArrayLike = DEFAULT_FT_THRESHOLDS,
) -> WrenchEstimate:
    """Estimate the external wrench at the flange from external joint torques, as the stack does.

    Parameters
    ----------
    jacobian : (6, 7) geometric Jacobian of the flange, base frame, rows (linear, angular).
    R_base_flange : (3, 3) orientation of the flange in the base frame.
    tau_external : (7,) external joint torques [Nm] (the stack's low-passed ones).
    damping : of the damped pseudo-inverse (:func:`damped_wrench`).
    thresholds : (6,) soft deadband [N, N, N, Nm, Nm, Nm], applied in the base frame.

    Notes
    -----
    lbr_fri_ros2 ``FTEstimatorImpl::compute``: ``f = pinv_damped(J)^T tau``, the deadband per
    component in the base frame, then force and torque rotated into the chain tip:
    ``R_base_flange^T f`` (KDL's row-major rotation mapped column-major by Eigen is the transpose).
    """
    raw = damped_wrench(jacobian, tau_external, damping)
    base = soft_deadband(raw, thresholds)
    # (R^T f)^T = f^T R, for the force and the torque at once
    flange = (base.reshape(2, 3) @ np.asarray(R_base_flange, dtype=np.float64)).ravel()
    return WrenchEstimate(raw, base, flange)


def decimation(base_rate_hz: float, rate_hz: float, name: str = "rate_hz") -> int:
    """Return ``base_rate_hz / rate_hz``, samples per update; ``ValueError`` unless integral."""
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"{name}={rate_hz!r} must be > 0")
    ratio = base_rate_hz / rate_hz
    every = round(ratio)
    if every < 1 or abs(ratio - every) > 1e-9 * ratio:
        raise ValueError(
            f"{name}={rate_hz!r} must divide {base_rate_hz:g} Hz (an integer number of samples "
            "per update)"
        )
    return every


class GuardReason(enum.Enum):
    """Why the stack's command guard refused a command (the session's ``last_stop_reason``)."""

    JOINT_LIMIT = "joint_limit"
    MEASURED_VELOCITY_LIMIT = "measured_velocity_limit"


class GuardStop(NamedTuple):
    """A command the stack's guard refused: why, and which joint by how much (for the log)."""

    reason: GuardReason
    detail: str


class CommandGuard:
    """lbr_fri_ros2's ``CommandGuard`` (variant ``default``) on joint position commands.

    :meth:`check` refuses a command outside the joint limits (``joint_limit``) or, with it, a
    measured joint velocity ``|q_k - q_prev| / sample_time_s`` above its limit
    (``measured_velocity_limit``). ``q_prev`` is the measured position of the last check that
    passed; the first check after :meth:`reset` passes and records it. Details name the joint
    by number and by ``joint_names``, positions in KUKA's convention.
    """

    def __init__(
        self, sample_time_s: float, model: RobotModel = IIWA14, joint_names: Sequence[str] = ()
    ) -> None:
        if not (math.isfinite(sample_time_s) and sample_time_s > 0.0):
            raise ValueError(f"{sample_time_s=} must be > 0")
        self.sample_time_s = float(sample_time_s)
        self.model = model
        self.joint_names = tuple(joint_names) or tuple(f"A{i + 1}" for i in range(N_JOINTS))
        self._q_previous = np.zeros(N_JOINTS)
        self._has_previous = False

    def reset(self) -> None:
        """Forget the previous measured position (a new client: the stack's guard is new)."""
        self._has_previous = False

    def check(
        self, command: NDArray[np.float64], q_measured: NDArray[np.float64]
    ) -> GuardStop | None:
        """Return why ``command`` is refused with the measured joints ``q_measured``, or None.

        Both (7,) float64, DH.
        """
        model, previous = self.model, self._q_previous
        check, i = _guard_kernel(
            command,
            q_measured,
            previous,
            self._has_previous,
            model.q_min,
            model.q_max,
            model.v_max,
            self.sample_time_s,
        )
        if check < 0:
            self._has_previous = True
            return None
        joint = f"joint {i + 1} ({self.joint_names[i]})"
        if check == 0:
            return GuardStop(
                GuardReason.JOINT_LIMIT,
                f"{joint}: command {command[i] * KUKA_JOINT_SIGN[i]:.4f} rad outside "
                f"[{model.q_min[i]:.4f}, {model.q_max[i]:.4f}] (KUKA convention)",
            )
        step = abs(q_measured[i] - previous[i])  # a refusal leaves the previous position
        velocity = step / self.sample_time_s
        return GuardStop(
            GuardReason.MEASURED_VELOCITY_LIMIT,
            f"{joint}: measured {velocity:.4f} rad/s > {model.v_max[i]:.4f} rad/s "
            f"({velocity / model.v_max[i]:.3f} x v_max), {step:.6f} rad in "
            f"{self.sample_time_s * 1e3:g} ms",
        )


# ------------------------------------------------------------------------------- the emulation
@dataclass(frozen=True)
class StackConfig:
    """Parameters of :class:`LbrStackClient` (the ``lbr_stack`` profile's part of ``SimConfig``).

    Attributes
    ----------
    period_s : FRI sample time [s].
    controller_update_rate_hz : controller manager ``update_rate`` [Hz]; divides ``1/period_s``.
    ft_update_rate_hz : ``estimated_ft_sensor.update_rate`` [Hz]; divides the controller rate.
    joint_position_tau_s : command smoothing time constant [s] (0: none).
    external_torque_cutoff_hz : cut-off of the external torque's low-pass [Hz].
    ft_damping, ft_thresholds : the wrench estimator's (:func:`estimate_wrench`).
    model : joint and velocity limits of the guard.
    flange_model : its end effector is the flange (``iiwa14_flange_model()``): the estimator's
        Jacobian and rotation.
    joint_names : for the guard's details.
    controller_every, ft_every : samples per controller / force-torque update (derived).
    """

    period_s: float = 0.002
    controller_update_rate_hz: float = DEFAULT_CONTROLLER_UPDATE_RATE_HZ
    ft_update_rate_hz: float = DEFAULT_FT_UPDATE_RATE_HZ
    joint_position_tau_s: float = DEFAULT_JOINT_POSITION_TAU_S
    external_torque_cutoff_hz: float = DEFAULT_EXTERNAL_TORQUE_CUTOFF_HZ
    ft_damping: float = DEFAULT_FT_DAMPING
    ft_thresholds: tuple[float, ...] = DEFAULT_FT_THRESHOLDS
    model: RobotModel = IIWA14
    flange_model: RobotModel = field(default_factory=iiwa14_flange_model)
    joint_names: tuple[str, ...] = ()
    controller_every: int = field(init=False)
    ft_every: int = field(init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ValueError(f"period_s={self.period_s!r} must be > 0")
        controller_every = decimation(
            1.0 / self.period_s, self.controller_update_rate_hz, "controller_update_rate_hz"
        )
        ft_per_update = decimation(
            self.controller_update_rate_hz, self.ft_update_rate_hz, "ft_update_rate_hz"
        )
        smoothing_alpha(self.period_s, self.joint_position_tau_s)  # validates
        cutoff_alpha(self.external_torque_cutoff_hz, self.period_s)
        if len(self.ft_thresholds) != WRENCH_SIZE or not all(
            math.isfinite(t) and t >= 0.0 for t in self.ft_thresholds
        ):
            raise ValueError(
                f"ft_thresholds={self.ft_thresholds!r} must be {WRENCH_SIZE} numbers >= 0 "
                "(force x, y, z [N], torque x, y, z [Nm])"
            )
        if not (math.isfinite(self.ft_damping) and self.ft_damping > 0.0):
            raise ValueError(f"ft_damping={self.ft_damping!r} must be > 0")
        object.__setattr__(self, "controller_every", controller_every)
        object.__setattr__(self, "ft_every", controller_every * ft_per_update)


class StackReadout(NamedTuple):
    """What the broadcasters publish at a controller update (DH joints, flange-frame wrench).

    position : (7,) measured joint positions [rad].
    velocity : (7,) their difference to the previous update over the controller period [rad/s]
        (zero at the first update).
    effort : (7,) the low-passed external joint torque [Nm] (on a robot: the measured torque,
        gravity included, which the simulator does not model).
    wrench : (6,) the newest estimate (:func:`estimate_wrench`), flange frame.
    period_index : the sample of the update.
    """

    period_index: int
    position: NDArray[np.float64]
    velocity: NDArray[np.float64]
    effort: NDArray[np.float64]
    wrench: NDArray[np.float64]


def write_readout_values(
    readout: StackReadout,
    joint_position: NDArray[np.float64],
    joint_velocity: NDArray[np.float64],
    joint_effort: NDArray[np.float64],
    wrench: NDArray[np.float64],
) -> None:
    """Write ``readout`` into the published arrays (views of messages), joints in KUKA's sign."""
    joint_position[:] = readout.position * KUKA_JOINT_SIGN
    joint_velocity[:] = readout.velocity * KUKA_JOINT_SIGN
    joint_effort[:] = readout.effort * KUKA_JOINT_SIGN
    wrench[:] = readout.wrench


class LbrStackClient:
    """The stack between a client and the robot: forward controller, FRI client, broadcasters.

    Per FRI period (single-threaded; :class:`~.sim_core.SimCore` holds the lock): :meth:`receive`
    any new forward command, :meth:`cycle` for the command to send, and, once the robot has
    stepped, :meth:`measure` of the new sample. :attr:`readout` is what the broadcasters publish
    at the newest controller update. See the module notes for the order of things.

    Attributes
    ----------
    config : StackConfig
    target, command : (7,) the target in the FRI client (NaN: none) and its smoothed command.
    held : the forward controller's command, or None before the first one.
    readout : StackReadout of the last controller update.
    counters : commands received, targets taken (controller updates that wrote one).
    """

    def __init__(self, config: StackConfig, q_measured: NDArray[np.float64]) -> None:
        self.config = config
        q = np.array(q_measured, dtype=np.float64)
        self.guard = CommandGuard(config.period_s, config.model, config.joint_names)
        self._smoothing = smoothing_alpha(config.period_s, config.joint_position_tau_s)
        self.torque_filter = ExponentialFilter(
            cutoff_alpha(config.external_torque_cutoff_hz, config.period_s), np.zeros(N_JOINTS)
        )
        self.target = q.copy()
        self.command = q.copy()
        self.held: NDArray[np.float64] | None = None
        self.counters = {"forward_commands_received": 0, "targets_written": 0}
        self._thresholds = np.array(config.ft_thresholds, dtype=np.float64)
        self._state: SessionState | None = None
        self._last_update_q: NDArray[np.float64] | None = None
        self._wrench = np.zeros(WRENCH_SIZE)
        self._jacobian = np.empty((WRENCH_SIZE, N_JOINTS))
        zeros = np.zeros(N_JOINTS)
        self.readout = StackReadout(0, q, zeros, zeros, self._wrench)

    def is_controller_update(self, period_index: int) -> bool:
        """Whether sample ``period_index`` is a controller update (published, targets written)."""
        return period_index % self.config.controller_every == 0

    def receive(self, command: NDArray[np.float64]) -> None:
        """Hold ``command`` (7,), DH, as the forward controller holds the newest message."""
        self.held = np.array(command, dtype=np.float64)
        self.counters["forward_commands_received"] += 1

    def restart(self) -> None:
        """Start a new session of the robot app: forget the held command and the guard's memory."""
        self.held = None
        self.guard.reset()
        self._state = None  # the next cycle is a change of state: the command is re-initialised

    def _init_command(self, q_measured: NDArray[np.float64]) -> None:
        self.target = q_measured.copy()
        self.command = q_measured.copy()

    def cycle(
        self, period_index: int, state: SessionState, q_measured: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64] | None, GuardStop | None]:
        """One FRI cycle at sample ``period_index`` in session ``state``: what the client sends.

        ``q_measured`` (7,) float64, DH: the newest sample's. Returns ``(command, None)`` with the
        command for the robot (DH; None outside COMMANDING_WAIT / COMMANDING_ACTIVE), or
        ``(None, stop)`` if the guard refused it.
        """
        q = q_measured
        if self.is_controller_update(period_index) and state is SessionState.COMMANDING_ACTIVE:
            # write(): the command interfaces (NaN until the controller has a command)
            if self.held is None:
                self.target = np.full(N_JOINTS, np.nan)
            else:
                self.target = self.held.copy()
                self.counters["targets_written"] += 1
        if state is not self._state or state is SessionState.COMMANDING_WAIT:
            self._init_command(q)  # onStateChange, waitForCommand
        self._state = state
        if state not in _ACTIVE_STATES:
            return None, None
        # a NaN target (no command held): target and command are the measured joints
        _command_kernel(self.target, self.command, q, self._smoothing)
        stop = self.guard.check(self.command, q)
        return (None, stop) if stop is not None else (self.command.copy(), None)

    def measure(
        self,
        period_index: int,
        q_measured: NDArray[np.float64],
        tau_external: NDArray[np.float64],
    ) -> None:
        """Take sample ``period_index``: filter its torque; at updates, read out and estimate."""
        tau = self.torque_filter.update(tau_external)
        config = self.config
        if period_index % config.ft_every == 0:
            self._wrench = self.estimate(q_measured, tau).flange
        if not self.is_controller_update(period_index):
            return
        q = np.array(q_measured, dtype=np.float64)
        previous = self._last_update_q
        velocity = (
            np.zeros(N_JOINTS)
            if previous is None
            else (q - previous) / (config.controller_every * config.period_s)
        )
        self._last_update_q = q
        self.readout = StackReadout(period_index, q, velocity, tau.copy(), self._wrench)

    def estimate(
        self, q_measured: NDArray[np.float64], tau_external: NDArray[np.float64]
    ) -> WrenchEstimate:
        """Estimate the wrench at the flange at DH joints ``q_measured`` (:func:`estimate_wrench`).

        ``tau_external`` (7,) [Nm], DH.
        """
        model = self.config.flange_model
        frames = frame_transforms(q_measured, model)
        geometric_jacobian_kernel(frames, self._jacobian)
        return estimate_wrench(
            self._jacobian,
            frames[N_JOINTS, :3, :3],
            tau_external,
            self.config.ft_damping,
            self._thresholds,
        )
