"""Simulated iiwa 14 joints: seven second-order position servos with the robot's limits (no rclpy).

Servo model
-----------
Each joint follows its reference ``r(t)`` as

    qddot = wn^2 (r - q) - 2 zeta wn qdot,        wn = 2 pi bandwidth_hz,

i.e. ``bandwidth_hz`` is the undamped natural frequency. All seven joints share ``wn`` and
``zeta``, so one 2x2 transition matrix serves them all (vectorised over joints).

The reference ramps over each period from the previous command to the new one (first-order hold),
as a robot controller interpolates position commands between its FRI cycles. Why not hold it
(zero-order hold): a held reference jumps at every sample, so does the servo's acceleration (by
``wn^2 (r_new - r_old)``), and the hand's force ``-(I a + ...)`` at a sample would depend on which
side of the jump it is taken; against the sampled displacement that bias looks like a viscosity
of about ``wn^2 dt / 2 * I`` (24 N s/m for I = 1.5 kg at 20 Hz, 2 ms: more than the arm's own).
With the ramp, the acceleration is continuous and the sampled motion is one smooth trajectory.

* **Stiff servo** (``joint_stiffness_nm_per_rad = 0``, the default): the hand cannot move the
  robot. The step is the exact discretisation of the servo with the ramp: with ``e = q - r(t)``
  and the ramp's slope ``s``, ``[e, e']' = A [e, e'] + [0, -2 zeta wn s]``, so
  ``[e, e']_{k+1} = Phi [e, e']_k + gamma (-2 zeta wn s)``, ``Phi = expm(A dt)``,
  ``gamma = A^-1 (Phi - I) [0, 1]``; a response sampled at the period equals the analytic response
  of the servo to the linearly interpolated commands to round-off (``scipy.signal.lsim``).
* **Compliant servo** (``joint_stiffness_nm_per_rad = k > 0``): each joint is the mass-spring-
  damper with the same poles, ``M_s qddot + C_s qdot + k (q - r) = tau_ext``, ``M_s = k / wn^2``,
  ``C_s = 2 zeta wn M_s``, and the hand acts through ``tau_ext = J^T F``,
  ``F = -(I a + B v + K x) + f_exo`` (:class:`HandCoupling`). The hand's inertia and viscosity
  enter the mass and damping matrices implicitly (``M = M_s + J^T I J``, ``C = C_s + J^T B J``),
  which an explicit, one-period-delayed force could not do stably (``J^T I J`` exceeds ``M_s``
  for realistic stiffnesses); the step is the trapezoidal rule (A-stable, second order) with
  ``J`` frozen over the period. Static deflection: ``q - r = tau_ext / k``.

Limits: after each step the position increment is limited to ``v_max dt`` and the velocity to
``v_max`` (a saturated joint moves at ``v_max`` with zero acceleration), and the position is
clamped into ``[q_min, q_max]`` (a joint at a limit stops: velocity and acceleration zero). The
position limits are never left, whatever the reference.

End-effector kinematics at each sample (frame 7 of the model, base frame): position ``p(q)``;
velocity ``v = J qdot``; acceleration ``a = J qddot + Jdot qdot``, where ``qddot`` is the servo's
acceleration at the end of the period (from the dynamics above, not a finite difference) and
``Jdot qdot = d^2/ds^2 p(q + s qdot)`` at s = 0, a central second difference of the FK along
``qdot`` (accurate to about 1e-6 relative). The FK and Jacobian are the project's compiled
kernels (``iiwa_common.kinematics``). A period of the stiff servo is two compiled calls (servo
step with limits and acceleration; end-effector motion) and no numpy call, which at 1 kHz would
each take a share of the loop's budget (the compliant servo keeps numpy).

Every step makes new state arrays (``q``, ``qdot``, ``T_base_ee``, ...): a caller may keep them.

Joint angles here are in the DH convention of ``iiwa_common.kinematics``; the node converts
to KUKA's at the topic boundary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from iiwa_common.kinematics import (
    IIWA14,
    N_JOINTS,
    RobotModel,
    frames_kernel,
    geometric_jacobian_kernel,
)

#: FRI send periods the simulator supports [s].
SUPPORTED_PERIODS_S = (0.001, 0.002, 0.005, 0.01)
#: Step [rad] of the second difference along qdot that gives Jdot qdot.
_JDOT_STEP_RAD = 1e-3


@dataclass(frozen=True)
class HandCoupling:
    """The hand as the compliant robot sees it: ``F = -(I a + B v + K (p - rest)) + exogenous``.

    Attributes
    ----------
    inertia, viscosity, stiffness : (3, 3) arrays [kg, N s/m, N/m], base frame.
    rest_position : (3,) [m] end-effector position at which the hand's spring is relaxed.
    exogenous_force : (3,) [N] force the hand adds whatever the motion (voluntary drift).
    """

    inertia: NDArray[np.float64]
    viscosity: NDArray[np.float64]
    stiffness: NDArray[np.float64]
    rest_position: NDArray[np.float64]
    exogenous_force: NDArray[np.float64]


#: Rows of the (4, 3) end-effector motion array that :class:`EndEffectorKinematics` fills.
EE_POSITION, EE_VELOCITY, EE_ACCELERATION, EE_JDOT_QDOT = range(4)


@numba.njit(cache=True)
def _ee_motion_kernel(
    q, qdot, qddot, a, cos_alpha, sin_alpha, d, frames, jacobian6, T, jacobian, motion
):
    """Write FK ``T`` (4, 4), linear Jacobian (3, 7) and ``motion`` (4, 3) of frame 7.

    At the state ``(q, qdot, qddot)``. ``motion`` rows: position, velocity ``J qdot``,
    acceleration ``J qddot + Jdot qdot``, ``Jdot qdot`` (the second difference of the FK along
    ``qdot``). ``frames`` (8, 4, 4) and ``jacobian6`` (6, 7) are scratch.
    """
    frames_kernel(q, a, cos_alpha, sin_alpha, d, frames)
    geometric_jacobian_kernel(frames, jacobian6)
    T[:, :] = frames[N_JOINTS]
    jacobian[:, :] = jacobian6[:3]
    speed_squared = 0.0
    for i in range(q.shape[0]):
        speed_squared += qdot[i] * qdot[i]
    speed = math.sqrt(speed_squared)
    for r in range(3):
        motion[EE_POSITION, r] = T[r, 3]
        motion[EE_JDOT_QDOT, r] = 0.0
    if speed >= 1e-12:
        q_step = qdot * (_JDOT_STEP_RAD / speed)
        frames_kernel(q + q_step, a, cos_alpha, sin_alpha, d, frames)
        for r in range(3):
            motion[EE_JDOT_QDOT, r] = frames[N_JOINTS, r, 3] - 2.0 * T[r, 3]
        frames_kernel(q - q_step, a, cos_alpha, sin_alpha, d, frames)
        for r in range(3):
            curvature = (motion[EE_JDOT_QDOT, r] + frames[N_JOINTS, r, 3]) / _JDOT_STEP_RAD**2
            motion[EE_JDOT_QDOT, r] = curvature * speed**2
    for r in range(3):
        velocity = 0.0
        acceleration = motion[EE_JDOT_QDOT, r]
        for i in range(q.shape[0]):
            velocity += jacobian[r, i] * qdot[i]
            acceleration += jacobian[r, i] * qddot[i]
        motion[EE_VELOCITY, r] = velocity
        motion[EE_ACCELERATION, r] = acceleration


class EndEffectorKinematics:
    """FK, 3x7 linear Jacobian, ``Jdot qdot`` and end-effector motion of frame 7.

    It keeps scratch buffers: one instance per thread.
    """

    def __init__(self, model: RobotModel = IIWA14) -> None:
        self._model = model
        self._frames = np.empty((N_JOINTS + 1, 4, 4))
        self._jacobian6 = np.empty((6, N_JOINTS))
        self._q = np.empty(N_JOINTS)

    def pose(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the 4x4 ``T_base_ee`` (a new array) at DH joints ``q``."""
        m = self._model
        self._q[:] = q
        frames_kernel(self._q, m.a, m.cos_alpha, m.sin_alpha, m.d, self._frames)
        return self._frames[N_JOINTS].copy()

    def motion(
        self, q: NDArray[np.float64], qdot: NDArray[np.float64], qddot: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Return new arrays ``(T_base_ee (4, 4), J_linear (3, 7), motion (4, 3))``.

        At the state ``(q, qdot, qddot)``, DH joints. ``motion`` rows (:data:`EE_POSITION`, ...):
        position [m], velocity [m/s], acceleration [m/s^2] of the end effector, and ``Jdot qdot``
        [m/s^2], base frame. One compiled call.
        """
        m = self._model
        T, jacobian, motion = np.empty((4, 4)), np.empty((3, N_JOINTS)), np.empty((4, 3))
        _ee_motion_kernel(
            q,
            qdot,
            qddot,
            m.a,
            m.cos_alpha,
            m.sin_alpha,
            m.d,
            self._frames,
            self._jacobian6,
            T,
            jacobian,
            motion,
        )
        return T, jacobian, motion

    def evaluate(
        self, q: NDArray[np.float64], qdot: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Return ``(T_base_ee (4, 4), J_linear (3, 7), Jdot qdot (3,))`` at ``(q, qdot)``."""
        q, qdot = (np.ascontiguousarray(v, dtype=np.float64) for v in (q, qdot))
        T, jacobian, motion = self.motion(q, qdot, np.zeros(N_JOINTS))
        return T, jacobian, motion[EE_JDOT_QDOT]


@numba.njit(cache=True)
def _limit_step_kernel(q, q_new, qdot_new, max_step, v_max, q_min, q_max, limited):
    """Apply velocity saturation and hard position stops in place on ``q_new``, ``qdot_new``.

    ``limited[i]`` is set where joint i saturated or stopped (its acceleration is then zero).
    """
    for i in range(q.shape[0]):
        increment = q_new[i] - q[i]
        limited[i] = False
        if increment > max_step[i] or increment < -max_step[i]:
            increment = max_step[i] if increment > 0.0 else -max_step[i]
            qdot_new[i] = v_max[i] if increment > 0.0 else -v_max[i]
            limited[i] = True
        elif qdot_new[i] > v_max[i]:
            qdot_new[i] = v_max[i]
        elif qdot_new[i] < -v_max[i]:
            qdot_new[i] = -v_max[i]
        position = q[i] + increment
        if position > q_max[i] or position < q_min[i]:
            position = q_max[i] if position > q_max[i] else q_min[i]
            qdot_new[i] = 0.0
            limited[i] = True
        q_new[i] = position


@numba.njit(cache=True)
def _servo_step_kernel(q, qdot, r_start, r, phi, gamma, zeta_wn, period_s, q_new, qdot_new):
    """Step every joint exactly, the reference ramping from ``r_start`` to ``r`` (module notes)."""
    for i in range(q.shape[0]):
        slope = (r[i] - r_start[i]) / period_s
        error = q[i] - r_start[i]
        error_rate = qdot[i] - slope
        forcing = -2.0 * zeta_wn * slope
        q_new[i] = r[i] + phi[0, 0] * error + phi[0, 1] * error_rate + gamma[0] * forcing
        qdot_new[i] = slope + phi[1, 0] * error + phi[1, 1] * error_rate + gamma[1] * forcing


@numba.njit(cache=True)
def _stiff_step_kernel(
    q,
    qdot,
    r_start,
    r,
    phi,
    gamma,
    period_s,
    wn,
    zeta,
    max_step,
    v_max,
    q_min,
    q_max,
    limited,
    state,
):
    """Step the stiff servo one period into ``state`` (3, 7) = new q, qdot, qddot.

    The exact step, the limits, and the servo acceleration at the end of the period (zero where
    limited).
    """
    q_new, qdot_new, qddot_new = state[0], state[1], state[2]
    _servo_step_kernel(q, qdot, r_start, r, phi, gamma, zeta * wn, period_s, q_new, qdot_new)
    _limit_step_kernel(q, q_new, qdot_new, max_step, v_max, q_min, q_max, limited)
    for i in range(q.shape[0]):
        # the same expression as SimulatedRobot._acceleration, in the same order (same rounding)
        qddot_new[i] = (
            0.0 if limited[i] else wn * wn * (r[i] - q_new[i]) - 2.0 * zeta * wn * qdot_new[i]
        )


def servo_transition(
    bandwidth_hz: float, damping_ratio: float, period_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return ``(Phi, gamma)``, the exact one-period transition of the servo error.

    ``Phi = expm(A dt)`` of ``[e, edot]' = A [e, edot]``, ``A = [[0, 1], [-wn^2, -2 zeta wn]]``,
    and ``gamma = A^-1 (Phi - I) [0, 1]``, the response to a constant unit forcing of ``edot'``.
    """
    wn = 2.0 * math.pi * bandwidth_hz
    A = np.array([[0.0, 1.0], [-wn * wn, -2.0 * damping_ratio * wn]])
    phi = scipy.linalg.expm(A * period_s)
    gamma = np.linalg.solve(A, (phi - np.eye(2)) @ np.array([0.0, 1.0]))
    return phi, gamma


class SimulatedRobot:
    """Seven joint position servos with iiwa 14 limits, stepped once per period.

    Parameters
    ----------
    q_initial : (7,) DH joint positions [rad] at rest; must lie within the limits.
    period_s : one of :data:`SUPPORTED_PERIODS_S`.
    bandwidth_hz : servo natural frequency [Hz], > 0 and below the Nyquist frequency.
    damping_ratio : servo damping ratio, > 0.
    joint_stiffness_nm_per_rad : 0 for a stiff servo (the hand cannot move the robot), else the
        servo stiffness of every joint [Nm/rad] (see the module notes).
    position_noise_std_rad : standard deviation of the white noise on :meth:`measured_positions`.
    seed : seed of the measurement noise.
    model : limits, velocity limits and kinematics (``iiwa_common.kinematics.IIWA14``).
    """

    def __init__(
        self,
        q_initial: NDArray[np.float64],
        period_s: float = 0.002,
        bandwidth_hz: float = 20.0,
        damping_ratio: float = 0.7,
        joint_stiffness_nm_per_rad: float = 0.0,
        position_noise_std_rad: float = 0.0,
        seed: int | np.random.SeedSequence = 0,
        model: RobotModel = IIWA14,
    ) -> None:
        if period_s not in SUPPORTED_PERIODS_S:
            raise ValueError(f"{period_s=} must be one of {SUPPORTED_PERIODS_S}")
        if not (math.isfinite(bandwidth_hz) and 0.0 < bandwidth_hz < 0.5 / period_s):
            raise ValueError(
                f"{bandwidth_hz=} must be in (0, {0.5 / period_s:g}) Hz (the Nyquist frequency)"
            )
        if not (math.isfinite(damping_ratio) and damping_ratio > 0.0):
            raise ValueError(f"{damping_ratio=} must be > 0")
        if not (math.isfinite(joint_stiffness_nm_per_rad) and joint_stiffness_nm_per_rad >= 0.0):
            raise ValueError(f"{joint_stiffness_nm_per_rad=} must be >= 0 (0: stiff servo)")
        if not (math.isfinite(position_noise_std_rad) and position_noise_std_rad >= 0.0):
            raise ValueError(f"{position_noise_std_rad=} must be >= 0")
        q0 = np.array(q_initial, dtype=np.float64)
        if q0.shape != (N_JOINTS,) or not model.within_limits(q0):
            raise ValueError(
                f"q_initial={q0!r} must be {N_JOINTS} joint positions within the limits"
            )
        self.model = model
        self.period_s = float(period_s)
        self.bandwidth_hz = float(bandwidth_hz)
        self.damping_ratio = float(damping_ratio)
        self.joint_stiffness_nm_per_rad = float(joint_stiffness_nm_per_rad)
        self.position_noise_std_rad = float(position_noise_std_rad)
        self._wn = 2.0 * math.pi * bandwidth_hz
        self._phi, self._gamma = servo_transition(bandwidth_hz, damping_ratio, period_s)
        self._max_step = model.v_max * period_s
        self._rng = np.random.default_rng(seed)
        self._kinematics = EndEffectorKinematics(model)
        self._limited = np.zeros(N_JOINTS, dtype=np.bool_)
        self.q = q0
        self.reference = q0.copy()  # the last command: where the next period's ramp starts
        self.qdot = np.zeros(N_JOINTS)
        self.qddot = np.zeros(N_JOINTS)
        self._update_kinematics()

    @property
    def compliant(self) -> bool:
        """True if the hand force moves the joints (finite servo stiffness)."""
        return self.joint_stiffness_nm_per_rad > 0.0

    def _update_kinematics(self) -> None:
        """Update the end-effector pose, Jacobian and motion (new arrays) from the joint state."""
        self.T_base_ee, self.jacobian, motion = self._kinematics.motion(
            self.q, self.qdot, self.qddot
        )
        self.ee_position, self.ee_velocity, self.ee_acceleration, self._jdot_qdot = motion

    def step(self, q_reference: NDArray[np.float64], hand: HandCoupling | None = None) -> None:
        """Advance one period; the reference ramps from the previous ``q_reference`` to this one.

        ``q_reference`` in DH joints [rad].

        ``hand`` acts only on a compliant servo (ignored by a stiff one).
        """
        r = np.array(q_reference, dtype=np.float64)
        r_start, self.reference = self.reference, r
        limited = self._limited
        m = self.model
        if not (self.compliant and hand is not None):
            state = np.empty((3, N_JOINTS))
            _stiff_step_kernel(
                self.q,
                self.qdot,
                r_start,
                r,
                self._phi,
                self._gamma,
                self.period_s,
                self._wn,
                self.damping_ratio,
                self._max_step,
                m.v_max,
                m.q_min,
                m.q_max,
                limited,
                state,
            )
            self.q, self.qdot, self.qddot = state
            self._update_kinematics()
            return
        # the ramp's mean: the trapezoidal rule of the first-order hold
        q_new, qdot_new = self._trapezoidal_step(0.5 * (r_start + r), hand)
        _limit_step_kernel(
            self.q, q_new, qdot_new, self._max_step, m.v_max, m.q_min, m.q_max, limited
        )
        self.q, self.qdot = q_new, qdot_new
        self._update_kinematics()  # the hand's terms in the acceleration need the new Jacobian
        self.qddot = self._acceleration(r, hand)
        self.qddot[limited] = 0.0
        self.ee_acceleration = self.jacobian @ self.qddot + self._jdot_qdot

    def _acceleration(
        self, r: NDArray[np.float64], hand: HandCoupling | None
    ) -> NDArray[np.float64]:
        """Return the servo acceleration at the current state (end of the period) for ``r``."""
        wn, zeta = self._wn, self.damping_ratio
        servo = wn * wn * (r - self.q) - 2.0 * zeta * wn * self.qdot
        if not (self.compliant and hand is not None):
            return servo
        # M qddot = M_s servo + J^T F(qddot): solve for qddot with the hand's inertia on the left
        J = self.jacobian
        m_s = self.joint_stiffness_nm_per_rad / (wn * wn)
        force_without_inertia = self._hand_force_without_inertia(hand)
        mass = m_s * np.eye(N_JOINTS) + J.T @ hand.inertia @ J
        qddot: NDArray[np.float64] = np.linalg.solve(
            mass, m_s * servo + J.T @ force_without_inertia
        )  # type: ignore[assignment]
        return qddot

    def _hand_force_without_inertia(self, hand: HandCoupling) -> NDArray[np.float64]:
        """Return ``-(I Jdot qdot + B v + K x) + f_exo`` [N] at the current state."""
        x = self.ee_position - hand.rest_position
        return (
            -(
                hand.inertia @ self._jdot_qdot
                + hand.viscosity @ (self.jacobian @ self.qdot)
                + hand.stiffness @ x
            )
            + hand.exogenous_force
        )

    def _trapezoidal_step(
        self, r: NDArray[np.float64], hand: HandCoupling
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return ``(q, qdot)`` after one trapezoidal step of the compliant servo.

        The step integrates ``M qddot + C qdot + k (q - r) = J^T g`` with J, M, C, g frozen over
        the period; ``r`` is the mean of the reference at the period's
        two ends (the rule evaluates ``k (r - q)`` at both).
        """
        dt = self.period_s
        k = self.joint_stiffness_nm_per_rad
        wn = self._wn
        m_s = k / (wn * wn)
        c_s = 2.0 * self.damping_ratio * wn * m_s
        J = self.jacobian
        x = self.ee_position - hand.rest_position
        mass = m_s * np.eye(N_JOINTS) + J.T @ hand.inertia @ J
        damping = c_s * np.eye(N_JOINTS) + J.T @ hand.viscosity @ J
        exogenous = J.T @ (
            hand.exogenous_force - hand.inertia @ self._jdot_qdot - hand.stiffness @ x
        )
        qdot = self.qdot
        # qdot_{k+1}: M (qdot' - qdot) = dt/2 [f(q, qdot) + f(q', qdot')],
        # q' = q + dt/2 (qdot + qdot')
        lhs = mass + 0.5 * dt * damping + 0.25 * dt * dt * k * np.eye(N_JOINTS)
        rhs = (
            mass @ qdot
            + dt * (k * (r - self.q) + exogenous)
            - 0.5 * dt * (damping @ qdot)
            - 0.25 * dt * dt * k * qdot
        )
        qdot_new: NDArray[np.float64] = np.linalg.solve(lhs, rhs)  # type: ignore[assignment]
        return self.q + 0.5 * dt * (qdot + qdot_new), qdot_new

    def measured_positions(self) -> NDArray[np.float64]:
        """Return the joint positions as the encoders report them: true plus seeded white noise."""
        if self.position_noise_std_rad == 0.0:
            return self.q.copy()
        return self.q + self._rng.normal(0.0, self.position_noise_std_rad, N_JOINTS)

    def external_torque(self, force_n: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the joint torques ``J^T F`` [Nm] (DH) of a force [N] on the end effector.

        ``force_n`` in the base frame.
        """
        return self.jacobian.T @ np.asarray(force_n, dtype=np.float64)

    def pose_of(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the 4x4 ``T_base_ee`` at DH joints ``q`` (e.g. the measured positions)."""
        return self._kinematics.pose(q)
