"""The simulated joints (sim_bridge.robot): servo response against the analytic second-order one.

Also velocity and position limits, measurement noise, end-effector kinematics and the compliant
servo.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from iiwa_common.kinematics import IIWA14, forward_kinematics, geometric_jacobian
from sim_bridge.limb import DEFAULT_LIMB
from sim_bridge.robot import (
    SUPPORTED_PERIODS_S,
    EndEffectorKinematics,
    HandCoupling,
    SimulatedRobot,
)

Q_HOME = np.array([0.0, -0.6, 0.0, 1.3, 0.0, -1.2, 0.0])  # DH (the sim's default pose)
STEP_RAD = 0.005  # small enough that no joint reaches its velocity limit


def servo_system(bandwidth_hz: float, damping_ratio: float) -> tuple[list[float], list[float]]:
    wn = 2 * np.pi * bandwidth_hz
    return [wn**2], [1.0, 2 * damping_ratio * wn, wn**2]


def analytic_step(bandwidth_hz: float, damping_ratio: float, t: np.ndarray) -> np.ndarray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2) (scipy, the independent oracle)."""
    _, y = scipy.signal.step(servo_system(bandwidth_hz, damping_ratio), T=t)
    return y


def analytic_commanded_step(
    bandwidth_hz: float, damping_ratio: float, t: np.ndarray
) -> np.ndarray:
    """Response to a unit step command at the first sample, the reference ramping over the first
    period (the robot's first-order hold): scipy's lsim with linearly interpolated input."""
    command = np.ones_like(t)
    command[0] = 0.0
    _, y, _ = scipy.signal.lsim(servo_system(bandwidth_hz, damping_ratio), command, t, interp=True)
    return y


def simulate_step(robot: SimulatedRobot, step: np.ndarray, n: int) -> np.ndarray:
    q0 = robot.q.copy()
    trajectory = [q0]
    for _ in range(n):
        robot.step(q0 + step)
        trajectory.append(robot.q.copy())
    return np.array(trajectory) - q0


@pytest.mark.parametrize("period_s", SUPPORTED_PERIODS_S)
@pytest.mark.parametrize(
    "bandwidth_hz, damping_ratio", [(20.0, 0.3), (20.0, 0.7), (10.0, 1.0), (5.0, 1.8)]
)
def test_step_response_equals_the_analytic_second_order_response(
    period_s, bandwidth_hz, damping_ratio
):
    robot = SimulatedRobot(Q_HOME, period_s, bandwidth_hz, damping_ratio)
    n = int(round(0.6 / period_s))
    step = STEP_RAD * np.linspace(-1.0, 1.0, 7)  # each joint its own amplitude and sign
    response = simulate_step(robot, step, n)
    y = analytic_commanded_step(bandwidth_hz, damping_ratio, np.arange(n + 1) * period_s)
    np.testing.assert_allclose(response, np.outer(y, step), atol=1e-9 * STEP_RAD, rtol=0)


def test_the_reference_ramps_so_the_acceleration_is_continuous_at_the_samples():
    """With a new command every period, the servo acceleration at the end of a period equals the
    one at the start of the next (no jump of wn^2 * command step), unlike a held reference."""
    robot = SimulatedRobot(Q_HOME, 0.002, 20.0, 0.7)
    commands = Q_HOME + 0.01 * np.sin(2 * np.pi * 5.0 * 0.002 * np.arange(200))[
        :, None
    ] * np.linspace(-1, 1, 7)
    wn, zeta = 2 * np.pi * 20.0, 0.7
    for command in commands:
        before = robot.qddot.copy()  # end of the previous period
        start_of_this_period = wn**2 * (robot.reference - robot.q) - 2 * zeta * wn * robot.qdot
        np.testing.assert_allclose(start_of_this_period, before, atol=1e-9)
        robot.step(command)


def test_overshoot_and_rise_time_of_the_sampled_response():
    period_s, bandwidth_hz, zeta = 0.001, 20.0, 0.3
    robot = SimulatedRobot(Q_HOME, period_s, bandwidth_hz, zeta)
    response = simulate_step(robot, np.full(7, STEP_RAD), 400)[:, 0] / STEP_RAD
    t = np.arange(len(response)) * period_s
    overshoot = response.max() - 1.0
    assert overshoot == pytest.approx(np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), abs=2e-3)
    wd = 2 * np.pi * bandwidth_hz * np.sqrt(1 - zeta**2)
    assert t[np.argmax(response)] == pytest.approx(np.pi / wd, abs=period_s)  # peak time
    fine_t = np.linspace(0, 0.1, 100_001)
    fine_y = analytic_step(bandwidth_hz, zeta, fine_t)
    rise_analytic = fine_t[np.argmax(fine_y >= 0.9)] - fine_t[np.argmax(fine_y >= 0.1)]
    rise = t[np.argmax(response >= 0.9)] - t[np.argmax(response >= 0.1)]
    assert abs(rise - rise_analytic) <= 2 * period_s


def test_velocity_saturates_at_the_limit():
    period_s = 0.001
    robot = SimulatedRobot(Q_HOME, period_s, 20.0, 0.7)
    target = Q_HOME + np.array(
        [1.0, -1.0, 1.0, -1.0, 1.0, 0.5, 1.0]
    )  # inside the limits, far away
    q, qdot = [robot.q.copy()], []
    for _ in range(3000):
        robot.step(target)
        q.append(robot.q.copy())
        qdot.append(robot.qdot.copy())
    steps, qdot = np.abs(np.diff(q, axis=0)), np.abs(np.array(qdot))
    assert np.all(steps <= IIWA14.v_max * period_s * (1 + 1e-12))
    assert np.all(qdot <= IIWA14.v_max * (1 + 1e-12))
    # every joint spent a while at exactly its limit, and still arrived
    assert np.all(np.sum(np.isclose(qdot, IIWA14.v_max, rtol=1e-12), axis=0) > 50)
    np.testing.assert_allclose(robot.q, target, atol=1e-9)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_position_limits_are_never_left(side):
    robot = SimulatedRobot(Q_HOME, 0.002, 20.0, 0.2)  # strong overshoot toward the limit
    limit = IIWA14.q_max if side > 0 else IIWA14.q_min
    for reference in (
        limit - side * 0.01,
        limit + side * 0.5,
    ):  # overshoot past a near reference, then beyond
        for _ in range(2000):
            robot.step(reference)
            assert np.all(robot.q <= IIWA14.q_max) and np.all(robot.q >= IIWA14.q_min)
    np.testing.assert_array_equal(robot.q, limit)  # parked on the limit, at rest
    np.testing.assert_array_equal(robot.qdot, 0.0)


def test_measurement_noise_is_seeded_and_has_its_std():
    clean = SimulatedRobot(Q_HOME)
    np.testing.assert_array_equal(clean.measured_positions(), Q_HOME)
    a, b, other = (
        SimulatedRobot(Q_HOME, position_noise_std_rad=1e-3, seed=seed) for seed in (1, 1, 2)
    )
    samples_a = np.array([a.measured_positions() for _ in range(5000)])
    samples_b = np.array([b.measured_positions() for _ in range(5000)])
    np.testing.assert_array_equal(samples_a, samples_b)
    assert not np.array_equal(samples_a[0], other.measured_positions())
    assert np.std(samples_a - Q_HOME) == pytest.approx(1e-3, rel=0.03)
    np.testing.assert_array_equal(a.q, Q_HOME)  # noise on the measurement only


@pytest.mark.parametrize("seed", range(5))
def test_jdot_qdot_matches_a_finite_difference_of_the_jacobian(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(IIWA14.q_min, IIWA14.q_max) * 0.8
    qdot = rng.uniform(-1.0, 1.0, 7)
    T, jacobian, jdot_qdot = EndEffectorKinematics().evaluate(q, qdot)
    np.testing.assert_allclose(T, forward_kinematics(q), atol=1e-15)
    np.testing.assert_allclose(jacobian, geometric_jacobian(q)[:3], atol=1e-15)
    h = 1e-6  # central difference of J along the joint path q + t qdot (the public numpy API)
    jdot = (geometric_jacobian(q + h * qdot)[:3] - geometric_jacobian(q - h * qdot)[:3]) / (2 * h)
    np.testing.assert_allclose(
        jdot_qdot, jdot @ qdot, atol=1e-6 * max(1.0, np.abs(jdot @ qdot).max())
    )


def test_ee_velocity_and_acceleration_are_the_derivatives_of_the_ee_position():
    period_s = 0.001
    robot = SimulatedRobot(Q_HOME, period_s, 5.0, 1.0)  # a smooth move
    target = Q_HOME + np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.1, 0.3])
    p, v, a = [], [], []
    for _ in range(300):
        robot.step(target)
        p.append(robot.ee_position)
        v.append(robot.ee_velocity)
        a.append(robot.ee_acceleration)
    p, v, a = np.array(p), np.array(v), np.array(a)
    v_fd = (p[2:] - p[:-2]) / (2 * period_s)
    a_fd = (v[2:] - v[:-2]) / (2 * period_s)
    # central differences are second order: errors O(dt^2) of the motion's scale, after the
    # first samples (the step in the reference makes the acceleration jump at t = 0)
    settled = slice(10, None)
    assert np.max(np.abs(v_fd - v[1:-1])[settled]) < 1e-3 * np.max(np.abs(v))
    assert np.max(np.abs(a_fd - a[1:-1])[settled]) < 1e-2 * np.max(np.abs(a))


def zero_hand(rest):
    zeros = np.zeros((3, 3))
    return HandCoupling(zeros, zeros, zeros, np.asarray(rest, dtype=float), np.zeros(3))


def test_compliant_servo_without_a_hand_force_has_the_same_response():
    period_s = 0.001
    robot = SimulatedRobot(Q_HOME, period_s, 20.0, 0.7, joint_stiffness_nm_per_rad=800.0)
    hand = zero_hand(robot.ee_position)
    q0 = robot.q.copy()
    response = [np.zeros(7)]
    for _ in range(300):
        robot.step(q0 + STEP_RAD, hand)
        response.append(robot.q - q0)
    y = analytic_commanded_step(20.0, 0.7, np.arange(301) * period_s)
    # the trapezoidal rule is second order: 1 % at wn dt = 0.13
    np.testing.assert_allclose(np.array(response)[:, 3], STEP_RAD * y, atol=1e-2 * STEP_RAD)


def test_compliant_servo_deflects_by_the_hand_torque_over_the_stiffness():
    stiffness = 500.0
    robot = SimulatedRobot(Q_HOME, 0.002, 20.0, 0.7, joint_stiffness_nm_per_rad=stiffness)
    rest = robot.ee_position.copy()
    push = np.array([5.0, -3.0, 8.0])  # a constant voluntary force on top of the impedance
    hand = HandCoupling(
        DEFAULT_LIMB.inertia, DEFAULT_LIMB.viscosity, DEFAULT_LIMB.stiffness, rest, push
    )
    for _ in range(3000):
        robot.step(Q_HOME, hand)
    force = (
        DEFAULT_LIMB.force(robot.ee_position - rest, robot.ee_velocity, robot.ee_acceleration)
        + push
    )
    deflection = robot.q - Q_HOME
    assert np.max(np.abs(deflection)) > 1e-3  # the hand moved the robot
    np.testing.assert_allclose(stiffness * deflection, robot.external_torque(force), atol=1e-8)
    np.testing.assert_allclose(robot.qdot, 0.0, atol=1e-9)


@pytest.mark.parametrize("period_s", SUPPORTED_PERIODS_S)
def test_compliant_servo_with_the_default_hand_is_stable(period_s):
    # the hand's inertia (J^T I J) exceeds the servo's here: an explicit coupling would diverge
    robot = SimulatedRobot(Q_HOME, period_s, 20.0, 0.5, joint_stiffness_nm_per_rad=200.0)
    hand = HandCoupling(
        DEFAULT_LIMB.inertia,
        DEFAULT_LIMB.viscosity,
        DEFAULT_LIMB.stiffness,
        robot.ee_position.copy(),
        np.zeros(3),
    )
    for k in range(int(2.0 / period_s)):
        robot.step(Q_HOME + (0.05 if k * period_s < 0.5 else 0.0), hand)
        assert np.all(np.isfinite(robot.q))
    np.testing.assert_allclose(
        robot.q, Q_HOME, atol=1e-4
    )  # settled back (no sustained oscillation)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(period_s=0.003), "period_s"),
        (dict(bandwidth_hz=0.0), "bandwidth_hz"),
        (dict(bandwidth_hz=300.0), "bandwidth_hz"),
        (dict(damping_ratio=-1.0), "damping_ratio"),
        (dict(joint_stiffness_nm_per_rad=-1.0), "joint_stiffness"),
        (dict(position_noise_std_rad=np.nan), "noise"),
        (dict(q_initial=np.full(7, 3.0)), "q_initial"),
    ],
)
def test_invalid_robot_parameters_are_refused(kwargs, match):
    arguments = dict(q_initial=Q_HOME) | kwargs
    with pytest.raises(ValueError, match=match):
        SimulatedRobot(**arguments)
