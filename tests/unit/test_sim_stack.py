"""The lbr_stack profile's emulation of lbr_fri_ros2_stack (sim_bridge.lbr_stack, SimCore).

Command smoothing against its closed form, the wrench estimator against an independent one (the
URDF oracle's finite-difference Jacobian, numpy's SVD), the soft deadband, the command guard on
the measured velocity, the controller-update decimation, and what the broadcasters read out.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
from urdf_oracle import URDF  # tests/data/iiwa14.urdf, its own parser: shares no code

from iiwa_common.kinematics import (
    IIWA14,
    KUKA_JOINT_SIGN,
    dh_from_kuka,
    forward_kinematics,
    geometric_jacobian,
    iiwa14_flange_model,
)
from sim_bridge import fri
from sim_bridge.fri import SessionState
from sim_bridge.lbr_stack import (
    DEFAULT_FT_THRESHOLDS,
    CommandGuard,
    ExponentialFilter,
    GuardReason,
    cutoff_alpha,
    damped_wrench,
    decimation,
    estimate_wrench,
    smoothing_alpha,
    soft_deadband,
)
from sim_bridge.robot import SUPPORTED_PERIODS_S
from sim_bridge.sim_core import SimConfig, SimCore

LBR_NAMES = tuple(f"lbr_A{i + 1}" for i in range(7))
A4 = 3  # joint index of A4 (its velocity limit is the lowest: 75 deg/s)


def stack_core(**overrides) -> SimCore:
    """A SimCore in the lbr_stack profile with lbr names, brought to COMMANDING_ACTIVE."""
    config = SimConfig(
        interface_profile="lbr_stack",
        joint_names=LBR_NAMES,
        base_frame="lbr_link_0",
        **{"period_s": 0.005, **overrides},
    )
    core = SimCore(config)
    for _ in range(100):
        if core.fri.commanding:
            return core
        core.step(None)
    raise AssertionError(f"not commanding: {core.fri.state}")


def step_until_update(core: SimCore) -> None:
    """Step without a command until the newest sample is a controller update."""
    while not core.controller_update_due():
        core.step(None)


# ------------------------------------------------------------------------------- command smoothing
@pytest.mark.parametrize("period_s", SUPPORTED_PERIODS_S)
@pytest.mark.parametrize("tau_s", [0.01, 0.04, 0.25])
def test_the_smoothing_step_response_is_the_closed_form(period_s, tau_s):
    """A unit step through the filter at the FRI samples: ``1 - exp(-t / tau)``, t = k dt."""
    smoothed = ExponentialFilter(smoothing_alpha(period_s, tau_s), np.zeros(7))
    k = np.arange(1, int(1.0 / period_s) + 1)
    response = np.array([smoothed.update(np.ones(7))[2] for _ in k])
    np.testing.assert_allclose(response, 1.0 - np.exp(-k * period_s / tau_s), rtol=0, atol=1e-13)


def test_no_smoothing_with_tau_zero_and_the_alpha_of_a_cutoff():
    assert smoothing_alpha(0.005, 0.0) == 1.0
    # the stack's formula puts the -3 dB point of y = a x + (1 - a) y_prev at the cut-off
    dt, fc = 0.005, 10.0
    a = cutoff_alpha(fc, dt)
    _, h = scipy.signal.freqz([a], [1.0, -(1.0 - a)], worN=[fc], fs=1.0 / dt)
    assert abs(h[0]) == pytest.approx(1.0 / np.sqrt(2.0), rel=1e-12)
    with pytest.raises(ValueError, match="Nyquist"):
        cutoff_alpha(100.0, 0.005)


@pytest.mark.parametrize("period_s, tau_s", [(0.005, 0.04), (0.002, 0.04), (0.001, 0.1)])
def test_the_robot_is_sent_the_smoothed_target_which_changes_at_controller_updates(
    period_s, tau_s
):
    """SimCore: a forward command given between two controller updates is the target from the
    next update on; the command sent (the session's reference) then follows the closed form."""
    core = stack_core(period_s=period_s, joint_position_tau_s=tau_s)
    every = core.config.stack.controller_every
    step_until_update(core)
    if every > 1:
        core.step(None)  # off the update: the next command arrives between two updates
    q0 = core.fri.reference.copy()
    target = q0 + np.r_[0.01, -0.02, 0.0, 0.015, 0.0, -0.01, 0.02]
    core.step(target)  # received now, written as the target at the next update
    references = []
    while not core.controller_update_due():
        core.step(None)
        references.append(core.fri.reference)
    if every > 1:
        np.testing.assert_allclose(references, [q0] * len(references), atol=1e-14)  # held
    smoothed = []
    for _ in range(int(0.3 / period_s)):
        core.step(None)
        smoothed.append(core.fri.reference)
    k = np.arange(1, len(smoothed) + 1)[:, None]
    expected = q0 + (target - q0) * (1.0 - np.exp(-k * period_s / tau_s))
    np.testing.assert_allclose(smoothed, expected, rtol=0, atol=1e-12)  # round-off
    assert core.fri.commanding


def test_the_forward_controller_holds_its_command_and_a_nan_command_holds_the_robot():
    core = stack_core(period_s=0.002)
    step_until_update(core)
    target = core.fri.reference + 0.01
    core.step(target)
    for _ in range(1000):  # 2 s without a new command: no timeout, the target stays
        core.step(None)
    assert core.fri.commanding
    np.testing.assert_allclose(core.fri.reference, target, atol=1e-15)
    np.testing.assert_allclose(core.robot.q, target, atol=1e-9)
    far = target + 0.02
    core.step(far)  # on its way there ...
    for _ in range(20):
        core.step(None)
    core.step(np.full(7, np.nan))  # ... NaN: the stack re-initialises at the measured joints
    for _ in range(200):
        sample = core.step(None)
    assert core.fri.commanding
    assert np.all(np.abs(sample.q_measured - far) > 0.005)  # it stopped on the way
    np.testing.assert_allclose(core.fri.reference, sample.q_measured, atol=1e-9)


# ------------------------------------------------------------------------------ wrench estimator
def urdf_jacobian(q_kuka: np.ndarray, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(6x7 Jacobian of iiwa_link_ee by central differences of the URDF's FK, its rotation).

    Columns for KUKA's joints; rows linear, angular (``vee(dR/dq R^T)``), base frame.
    """
    T = URDF.link_poses(q_kuka)["iiwa_link_ee"]
    jacobian = np.empty((6, 7))
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        T_plus = URDF.link_poses(q_kuka + dq)["iiwa_link_ee"]
        T_minus = URDF.link_poses(q_kuka - dq)["iiwa_link_ee"]
        jacobian[:3, i] = (T_plus[:3, 3] - T_minus[:3, 3]) / (2 * h)
        S = (T_plus[:3, :3] - T_minus[:3, :3]) / (2 * h) @ T[:3, :3].T
        jacobian[3:, i] = 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])
    return jacobian, T[:3, :3]


def oracle_estimate(q_kuka, tau_kuka, damping, thresholds):
    """The stack's estimate written out with numpy's SVD on the URDF's Jacobian."""
    J, R = urdf_jacobian(q_kuka)
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    pinv = Vt.T @ np.diag(s / (s**2 + damping**2)) @ U.T  # lbr_fri_ros2 pinv.hpp
    f = pinv.T @ tau_kuka
    f = np.array([np.sign(v) * max(abs(v) - t, 0.0) for v, t in zip(f, thresholds, strict=True)])
    return np.r_[R.T @ f[:3], R.T @ f[3:]], f


#: tilted flange (no axis of it along a base axis), and a wrench with six different components
Q_TILTED_KUKA = np.array([0.4, 0.7, -0.5, -1.1, 0.9, 1.3, -0.6])
WRENCH_BASE = np.array([6.0, -3.5, 9.0, 0.8, -1.6, 0.35])


def test_the_estimate_equals_an_independent_one_with_a_tilted_flange():
    J_urdf, R = urdf_jacobian(Q_TILTED_KUKA)
    assert np.min(np.abs(R)) > 0.05  # tilted: every base axis has a share of every flange axis
    tau_kuka = J_urdf.T @ WRENCH_BASE  # the joint torques of that wrench at the flange
    core = stack_core()
    estimate = core.stack.estimate(dh_from_kuka(Q_TILTED_KUKA), tau_kuka * KUKA_JOINT_SIGN)
    expected_flange, expected_base = oracle_estimate(
        Q_TILTED_KUKA, tau_kuka, 0.2, DEFAULT_FT_THRESHOLDS
    )
    np.testing.assert_allclose(estimate.base, expected_base, atol=1e-6)
    np.testing.assert_allclose(estimate.flange, expected_flange, atol=1e-6)
    # the checks could fail: the rotation, and the thresholds, change the numbers a lot
    assert np.max(np.abs(expected_flange[:3] - expected_base[:3])) > 1.0
    assert np.max(np.abs(estimate.raw_base - estimate.base)) >= 0.5
    # without damping and thresholds the wrench itself comes back, in either frame
    plain = estimate_wrench(J_urdf, R, tau_kuka, damping=0.0, thresholds=np.zeros(6))
    np.testing.assert_allclose(plain.base, WRENCH_BASE, atol=1e-9)
    np.testing.assert_allclose(plain.flange, np.r_[R.T @ WRENCH_BASE[:3], R.T @ WRENCH_BASE[3:]])


def test_the_damped_wrench_is_the_damped_svd_pseudo_inverse():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(6, 7))
    J[:, 0] = J[:, 1]  # rank 6 still, but badly conditioned columns do not matter here
    tau = rng.normal(size=7)
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    for damping in (0.0, 0.2, 1.0):
        pinv = Vt.T @ np.diag(s / (s**2 + damping**2)) @ U.T
        np.testing.assert_allclose(damped_wrench(J, tau, damping), pinv.T @ tau, atol=1e-10)


@pytest.mark.parametrize(
    "value, threshold, expected",
    [
        (3.0, 2.0, 1.0),
        (-3.0, 2.0, -1.0),
        (1.5, 2.0, 0.0),
        (-2.0, 2.0, 0.0),
        (0.6, 0.5, 0.1),
        (-0.7, 0.5, -0.2),
        (0.0, 0.5, 0.0),
        (4.0, 0.0, 4.0),
    ],
)
def test_the_soft_deadband(value, threshold, expected):
    assert soft_deadband([value], [threshold])[0] == pytest.approx(expected, abs=1e-15)


def test_the_deadband_is_per_component_in_the_base_frame():
    """A wrench that is small per base axis reads zero even where a flange axis would exceed it."""
    q = dh_from_kuka(Q_TILTED_KUKA)
    model = iiwa14_flange_model()
    J, R = geometric_jacobian(q, model), forward_kinematics(q, model)[:3, :3]
    force = np.array([1.9, -1.9, 1.9])  # 3.3 N in all, each base component under 2 N
    estimate = estimate_wrench(J, R, J.T @ np.r_[force, 0, 0, 0], damping=1e-9)
    np.testing.assert_allclose(estimate.raw_base[:3], force, atol=1e-6)
    assert np.all(estimate.flange == 0.0)
    assert np.any(soft_deadband(R.T @ force, 2.0) != 0.0)  # in the flange frame it would not be


# ----------------------------------------------------------------------------------------- guard
def test_the_guard_checks_the_command_limits_and_the_measured_velocity():
    dt = 0.005
    guard = CommandGuard(dt, IIWA14, LBR_NAMES)
    q = np.array([0.0, -0.6, 0.0, 1.3, 0.0, -1.2, 0.0])
    assert guard.check(q, q + 0.1) is None  # the first check records, whatever the jump
    q = q + 0.1
    just_below = q.copy()
    just_below[A4] += 0.999 * IIWA14.v_max[A4] * dt
    assert guard.check(q, just_below) is None
    too_fast = just_below.copy()
    too_fast[A4] += 1.001 * IIWA14.v_max[A4] * dt
    stop = guard.check(q, too_fast)
    assert stop.reason is GuardReason.MEASURED_VELOCITY_LIMIT
    assert stop.detail.startswith("joint 4 (lbr_A4): measured 1.3103 rad/s > 1.3090 rad/s (1.001")
    assert guard.check(q, too_fast).reason is GuardReason.MEASURED_VELOCITY_LIMIT  # not recorded
    outside = q.copy()
    outside[1] = IIWA14.q_max[1] + 1e-6
    stop = guard.check(outside, just_below)
    assert stop.reason is GuardReason.JOINT_LIMIT and stop.detail.startswith("joint 2 (lbr_A2)")
    assert "-2.0944 rad outside [-2.0944, 2.0944] (KUKA convention)" in stop.detail
    guard.reset()
    assert guard.check(q, too_fast) is None


def ramp_on_a4(core: SimCore, share_of_v_max: float, duration_s: float) -> float:
    """Send a forward command at every controller update that moves A4 at ``share_of_v_max``
    of its velocity limit; return the largest measured velocity over v_max until a stop."""
    period_s = core.config.period_s
    q0 = core.fri.reference.copy()
    k0 = core.index
    direction = -np.sign(q0[A4])  # toward the middle of the range
    q_previous, largest = core.robot.q.copy(), 0.0
    for _ in range(int(duration_s / period_s)):
        command = None
        if core.controller_update_due():
            command = q0.copy()
            command[A4] += (
                direction * share_of_v_max * IIWA14.v_max[A4] * (core.index - k0) * (period_s)
            )
        sample = core.step(command)
        velocity = abs(sample.q_measured[A4] - q_previous[A4]) / period_s
        largest = max(largest, velocity / IIWA14.v_max[A4])
        q_previous = sample.q_measured
        if not core.fri.commanding:
            break
    return largest


@pytest.mark.parametrize("period_s", SUPPORTED_PERIODS_S)
def test_a_stream_a_little_too_fast_ends_the_session_until_the_restart(period_s):
    """A4 commanded 2 % over its velocity limit: the measured velocity passes the limit and the
    session stops; 2 % under it, it runs on. The restart brings commanding back, holding the
    measured position (the old command is gone) until a new command moves the robot."""
    core = stack_core(period_s=period_s)
    assert ramp_on_a4(core, 0.98, 0.5) < 1.0 and core.fri.commanding
    core = stack_core(period_s=period_s)
    largest = ramp_on_a4(core, 1.02, 0.6)
    assert 1.0 < largest < 1.02
    assert core.fri.state is SessionState.MONITORING_READY and core.fri.safety_stops == 1
    status = core.fri.status()
    assert status["last_stop_reason"] == "measured_velocity_limit"
    assert status["last_stop_detail"].startswith("joint 4 (lbr_A4): measured 1.3")
    assert f"({largest:.3f} x v_max)" in status["last_stop_detail"]
    held = core.fri.reference.copy()
    for _ in range(int(0.3 / period_s)):
        sample = core.step(held + 0.1)  # held by the forward controller, not sent
    np.testing.assert_allclose(sample.q_measured, held, atol=1e-6)  # it brakes and holds

    assert core.restart()[0] and core.fri.state is SessionState.COMMANDING_WAIT
    for _ in range(4 * core.config.stack.controller_every):
        sample = core.step(None)
    assert core.fri.commanding
    np.testing.assert_allclose(core.fri.reference, sample.q_measured, atol=1e-12)
    step_until_update(core)
    target = sample.q_measured + np.r_[0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0]
    core.step(target)
    for _ in range(int(0.5 / period_s)):
        sample = core.step(None)
    np.testing.assert_allclose(sample.q_measured, target, atol=1e-5)
    assert core.fri.commanding and core.fri.safety_stops == 1
    assert core.restart() == (True, "already commanding (COMMANDING_ACTIVE)")


def test_a_command_outside_the_limits_stops_with_the_joint_named():
    core = stack_core(period_s=0.005, joint_position_tau_s=0.0)  # no smoothing: the target
    step_until_update(core)
    target = core.fri.reference.copy()
    target[6] = IIWA14.q_max[6] + 0.01
    core.step(target)
    while core.fri.commanding:
        core.step(None)
    assert core.fri.last_stop_reason == "joint_limit"
    assert core.fri.last_stop_detail.startswith("joint 7 (lbr_A7): command 3.0643 rad outside")


# ------------------------------------------------------------------------------------ decimation
@pytest.mark.parametrize(
    "period_s, rate_hz, every",
    [(0.001, 100, 10), (0.002, 100, 5), (0.005, 100, 2), (0.01, 100, 1), (0.002, 500, 1)],
)
def test_controller_updates_every_so_many_fri_periods(period_s, rate_hz, every):
    core = stack_core(period_s=period_s, controller_update_rate_hz=rate_hz)
    due = []
    for _ in range(40):
        core.step(None)
        due.append((core.index, core.controller_update_due()))
    assert [k for k, is_due in due if is_due] == [k for k, _ in due if k % every == 0]
    assert core.config.stack.controller_every == every
    readout = core.stack.readout
    assert readout.period_index == max(k for k, is_due in due if is_due)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"period_s": 0.002, "controller_update_rate_hz": 300}, "controller_update_rate_hz"),
        ({"period_s": 0.005, "controller_update_rate_hz": 400}, "controller_update_rate_hz"),
        ({"controller_update_rate_hz": 100, "ft_update_rate_hz": 30}, "ft_update_rate_hz"),
        ({"controller_update_rate_hz": 100, "ft_update_rate_hz": 200}, "ft_update_rate_hz"),
        ({"period_s": 0.01, "external_torque_cutoff_hz": 50.0}, "Nyquist"),
        ({"ft_thresholds": (2.0, 2.0, 2.0)}, "ft_thresholds"),
        ({"lock_step_timeout_s": 0.5}, "lock-step"),
        ({"base_frame": "world"}, "flange_frame"),
    ],
)
def test_invalid_stack_parameters_are_refused(changes, match):
    with pytest.raises(ValueError, match=match):
        SimConfig(interface_profile="lbr_stack", **changes)


def test_the_wrench_frame_and_the_fri_profile_need_none_of_it():
    assert SimConfig(interface_profile="lbr_stack", base_frame="lbr_link_0").wrench_frame == (
        "lbr_link_ee"
    )
    assert SimConfig(interface_profile="lbr_stack").wrench_frame == "iiwa_link_ee"
    explicit = SimConfig(interface_profile="lbr_stack", base_frame="world", flange_frame="tool0")
    assert explicit.wrench_frame == "tool0"
    config = SimConfig(base_frame="world", lock_step_timeout_s=0.5, ft_update_rate_hz=30)
    assert config.stack is None and config.drive_model is config.model
    assert SimCore(config).stack is None and SimCore(config).controller_update_due()
    with pytest.raises(ValueError, match="integer number of samples"):
        decimation(500.0, 300.0)


def test_the_ft_estimate_runs_at_its_own_rate():
    core = stack_core(period_s=0.002, controller_update_rate_hz=100, ft_update_rate_hz=50)
    assert core.config.stack.ft_every == 10
    estimates = []
    core.stack.estimate = lambda q, tau, real=core.stack.estimate: (
        estimates.append(core.index) or real(q, tau)
    )
    for _ in range(100):
        core.step(None)
    assert estimates and all(k % 10 == 0 for k in estimates)
    assert len(estimates) == 10


# -------------------------------------------------------------------------------------- readout
def test_the_readout_is_the_filtered_torque_the_velocity_over_an_update_and_the_estimate():
    """Against independent computations over a run with the hand on: scipy's lfilter of the
    sampled torques, finite differences of the sampled joints, the estimator of those."""
    core = stack_core(period_s=0.002, force_noise_std_n=2.0, force_drift_rms_n=3.0, seed=4)
    config = core.config.stack
    a = cutoff_alpha(config.external_torque_cutoff_hz, config.period_s)
    zi = (1.0 - a) * core.stack.torque_filter.value  # the filter's state before this run
    target = core.fri.reference + np.r_[0.05, -0.04, 0.03, -0.05, 0.02, 0.04, -0.03]
    samples, readouts = [], []
    for i in range(600):
        samples.append(core.step(target if i == 0 else None))
        if core.controller_update_due():
            readouts.append(core.stack.readout)
    tau = np.array([s.tau_external for s in samples])
    filtered, _ = scipy.signal.lfilter([a], [1.0, -(1.0 - a)], tau, axis=0, zi=zi[None, :])
    by_index = {s.period_index: (s, f) for s, f in zip(samples, filtered, strict=True)}
    model = iiwa14_flange_model()
    assert len(readouts) == 600 // config.controller_every
    for readout, previous in zip(readouts[1:], readouts[:-1], strict=True):
        sample, tau_filtered = by_index[readout.period_index]
        q = sample.q_measured
        np.testing.assert_array_equal(readout.position, q)
        np.testing.assert_allclose(
            readout.velocity,
            (q - by_index[previous.period_index][0].q_measured)
            / (config.controller_every * config.period_s),
            rtol=1e-12,
            atol=1e-12,
        )
        np.testing.assert_allclose(readout.effort, tau_filtered, rtol=1e-10, atol=1e-10)
        expected = estimate_wrench(
            geometric_jacobian(q, model),
            forward_kinematics(q, model)[:3, :3],
            tau_filtered,
            config.ft_damping,
            config.ft_thresholds,
        ).flange
        np.testing.assert_allclose(readout.wrench, expected, atol=1e-8)
    assert any(np.any(r.wrench != 0.0) for r in readouts)  # the hand pushed past the deadband
    assert any(np.any(r.velocity != 0.0) for r in readouts)
    assert np.max(np.abs(filtered - tau)) > 0.1  # the filter does something


def test_the_session_is_the_fri_one_without_its_motion_checks():
    """lbr_stack: the stack answers every period (no command timeout, however long nothing comes)
    and its smoothed steps are never a jump or a command velocity stop of the session."""
    core = stack_core(period_s=0.005, command_timeout_periods=2)
    assert not core.fri.config.motion_checks
    for _ in range(fri.QUALITY_WINDOW_PERIODS * 3):
        core.step(None)
    assert core.fri.commanding and core.fri.quality.name == "EXCELLENT"
    assert core.fri.counters["commands_applied"] >= fri.QUALITY_WINDOW_PERIODS * 3
