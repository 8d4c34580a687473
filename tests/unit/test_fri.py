"""The FRI-like session (sim_bridge.fri): every transition of the table, each safety stop, the
restart, connection quality; and how SimCore drives it (auto start, rest position of the hand).
"""

from __future__ import annotations

import numpy as np
import pytest

from iiwa_common.kinematics import IIWA14
from sim_bridge import fri
from sim_bridge.fri import ConnectionQuality, FriConfig, FriSession, SessionState, StopReason
from sim_bridge.sim_core import SimConfig, SimCore

Q = np.array([0.0, -0.6, 0.0, 1.3, 0.0, -1.2, 0.0])  # DH, measured position in these tests
PERIOD_S = 0.002
CONFIG = FriConfig(
    period_s=PERIOD_S,
    command_timeout_periods=20,
    start_tolerance_rad=0.05,
    max_command_deviation_rad=0.2,
)
SMALL = IIWA14.v_max * PERIOD_S * 0.5  # a step at half the velocity limit


def session_in(state: SessionState) -> FriSession:
    """A session brought to ``state`` through the regular transitions."""
    session = FriSession(CONFIG)
    if state is SessionState.IDLE:
        return session
    session.open(Q)
    if state is SessionState.MONITORING_WAIT:
        return session
    for _ in range(fri.MONITORING_WAIT_PERIODS):
        session.cycle(None, Q)
    if state is SessionState.MONITORING_READY:
        return session
    assert session.request_commanding()[0]
    if state is SessionState.COMMANDING_WAIT:
        return session
    session.cycle(Q + 0.01, Q)
    assert session.state is state
    return session


def test_open_monitoring_ready_and_commanding_wait():
    session = FriSession(CONFIG)
    assert session.state is SessionState.IDLE and not session.commanding
    assert session.request_commanding()[0] is False  # IDLE: refused
    session.open(Q)
    assert session.state is SessionState.MONITORING_WAIT
    np.testing.assert_array_equal(session.reference, Q)  # holds where it is
    for _ in range(fri.MONITORING_WAIT_PERIODS - 1):
        session.cycle(None, Q)
    ok, message = session.request_commanding()
    assert not ok and "MONITORING_WAIT" in message  # not ready yet
    assert session.state is SessionState.MONITORING_WAIT
    session.cycle(None, Q)
    assert session.state is SessionState.MONITORING_READY
    assert session.quality is ConnectionQuality.EXCELLENT
    session.cycle(Q + 0.01, Q)  # a command before commanding is requested does nothing
    assert (
        session.state is SessionState.MONITORING_READY
        and session.counters["commands_ignored"] == 1
    )
    np.testing.assert_array_equal(session.reference, Q)
    ok, message = session.request_commanding()
    assert ok and session.state is SessionState.COMMANDING_WAIT and "0.05" in message
    assert [t.to_state for t in session.history] == [
        SessionState.MONITORING_WAIT,
        SessionState.MONITORING_READY,
        SessionState.COMMANDING_WAIT,
    ]


def test_commanding_wait_accepts_only_a_command_close_to_the_measured_joints():
    session = session_in(SessionState.COMMANDING_WAIT)
    for far in (Q + 0.06, np.full(7, np.nan), Q + np.r_[0, 0, 0, 0, 0, 0, 10.0]):
        session.cycle(far, Q)
        assert session.state is SessionState.COMMANDING_WAIT
        np.testing.assert_array_equal(session.reference, Q)
    assert session.counters["start_rejections"] == 3
    for _ in range(100):  # no timeout while waiting
        session.cycle(None, Q)
    assert session.state is SessionState.COMMANDING_WAIT
    near = Q + 0.04
    session.cycle(near, Q)
    assert session.state is SessionState.COMMANDING_ACTIVE and session.commanding
    np.testing.assert_array_equal(session.reference, near)
    assert session.request_commanding() == (True, "already commanding (COMMANDING_ACTIVE)")


def test_commands_are_applied_while_active():
    session = session_in(SessionState.COMMANDING_ACTIVE)
    command = session.reference
    for _ in range(50):
        command = command + SMALL
        np.testing.assert_array_equal(session.cycle(command, command - SMALL), command)
    assert session.state is SessionState.COMMANDING_ACTIVE and session.safety_stops == 0
    # a period without command keeps the last one (and later commands may cover the missed time)
    session.cycle(None, command)
    command = command + 3 * SMALL  # 1.5 v_max dt, over two periods
    np.testing.assert_array_equal(session.cycle(command, command), command)
    assert session.state is SessionState.COMMANDING_ACTIVE


def _limit_command(q):
    command = q.copy()
    command[1] = IIWA14.q_max[1] + 1e-6
    return command


STOPS = {  # name: (command from the reference and measured position, reason)
    "jump": (lambda ref, q: q + np.r_[0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0], StopReason.JUMP),
    "joint_limit": (lambda ref, q: _limit_command(q), StopReason.JOINT_LIMIT),
    "velocity_limit": (
        lambda ref, q: ref + np.r_[0, 0, 0, 0, 0, 2.0, 0] * IIWA14.v_max * PERIOD_S,
        StopReason.VELOCITY_LIMIT,
    ),
    "non_finite": (lambda ref, q: np.r_[ref[:6], np.inf], StopReason.NON_FINITE),
    "malformed": (lambda ref, q: ref[:6], StopReason.NON_FINITE),
}


@pytest.mark.parametrize("name", sorted(STOPS))
def test_a_bad_command_makes_a_safety_stop_that_holds_position(name):
    make_command, reason = STOPS[name]
    session = session_in(SessionState.COMMANDING_ACTIVE)
    if (
        name == "joint_limit"
    ):  # get near the limit first, within the velocity limit, so only the limit fails
        session = FriSession(CONFIG)
        q_near = Q.copy()
        q_near[1] = IIWA14.q_max[1] - 1e-6
        session.open(q_near)
        for _ in range(fri.MONITORING_WAIT_PERIODS):
            session.cycle(None, q_near)
        session.request_commanding()
        session.cycle(q_near, q_near)
    reference = session.reference
    q_measured = reference + 0.001  # the robot lags its reference a little
    session.cycle(make_command(reference, q_measured), q_measured)
    assert session.state is SessionState.MONITORING_READY and not session.commanding
    assert session.last_stop_reason == reason.value and session.safety_stops == 1
    assert session.history[-1].reason == reason.value
    np.testing.assert_array_equal(session.reference, q_measured)  # holds the measured position
    session.cycle(reference, q_measured)  # ignored until a restart
    np.testing.assert_array_equal(session.reference, q_measured)
    status = session.status()
    assert (
        status["session_state"] == "MONITORING_READY"
        and status["last_stop_reason"] == reason.value
    )
    assert status["safety_stops"] == "1" and status["commanding"] == "false"


def test_the_checks_run_in_order_limit_before_jump_before_velocity():
    session = session_in(SessionState.COMMANDING_ACTIVE)
    reference = session.reference
    far_and_out = reference.copy()
    far_and_out[0] = IIWA14.q_max[0] + 1.0  # outside, a jump and too fast at once
    assert session.check_command(far_and_out, reference, PERIOD_S) is StopReason.JOINT_LIMIT
    far = reference + 0.3
    assert session.check_command(far, reference, PERIOD_S) is StopReason.JUMP
    assert (
        session.check_command(far, reference, 1.0) is StopReason.JUMP
    )  # slow enough, still a jump
    fast = reference + 2 * IIWA14.v_max * PERIOD_S
    assert session.check_command(fast, reference, PERIOD_S) is StopReason.VELOCITY_LIMIT
    assert (
        session.check_command(fast, reference, 2.5 * PERIOD_S) is None
    )  # the clock says more time passed


def test_the_velocity_check_uses_the_longer_of_the_counted_and_the_clock_elapsed_time():
    session = session_in(SessionState.COMMANDING_ACTIVE)
    fast = session.reference + 1.5 * IIWA14.v_max * PERIOD_S
    session.cycle(fast, fast, elapsed_s=2 * PERIOD_S)  # the loop stalled: two periods of wall time
    assert session.state is SessionState.COMMANDING_ACTIVE
    session.cycle(
        fast + 1.5 * IIWA14.v_max * PERIOD_S, fast, elapsed_s=0.5 * PERIOD_S
    )  # counted time wins
    assert session.last_stop_reason == StopReason.VELOCITY_LIMIT.value
    # the report says which joint and how fast: 1.5 x v_max over the counted period, every joint
    assert (
        session.status()["last_stop_detail"].startswith("joint ")
        and "(1.50 x v_max)" in session.last_stop_detail
    )


def test_no_command_for_the_timeout_stops_commanding():
    session = session_in(SessionState.COMMANDING_ACTIVE)
    held = session.reference
    for _ in range(CONFIG.command_timeout_periods - 1):
        session.cycle(None, held)
    assert session.state is SessionState.COMMANDING_ACTIVE
    session.cycle(None, held + 0.001)
    assert session.state is SessionState.MONITORING_READY
    assert session.last_stop_reason == StopReason.COMMAND_TIMEOUT.value
    np.testing.assert_array_equal(session.reference, held + 0.001)


def test_periods_run_back_to_back_after_a_stall_are_not_a_timeout():
    """A loop that catches up late periods finds no new command in them.

    With the time since the last applied command on its clock (short), that is not the client's
    silence; with that time long, it is.
    """
    session = session_in(SessionState.COMMANDING_ACTIVE)
    held = session.reference
    for _ in range(2 * CONFIG.command_timeout_periods):
        session.cycle(None, held, elapsed_s=0.3 * CONFIG.command_timeout_periods * PERIOD_S)
    assert session.state is SessionState.COMMANDING_ACTIVE
    session.cycle(None, held, elapsed_s=CONFIG.command_timeout_periods * PERIOD_S)
    assert session.last_stop_reason == StopReason.COMMAND_TIMEOUT.value


def test_restart_after_a_stop_goes_through_commanding_wait():
    session = session_in(SessionState.COMMANDING_ACTIVE)
    q_measured = session.reference
    session.cycle(q_measured + 0.5, q_measured)  # jump: stop
    assert session.state is SessionState.MONITORING_READY
    q_robot = q_measured + 0.01  # it moved a little while braking
    session.cycle(q_measured + 0.5, q_robot)  # the client keeps sending its stale stream: ignored
    ok, _ = session.request_commanding()
    assert ok and session.state is SessionState.COMMANDING_WAIT
    session.cycle(q_measured + 0.5, q_robot)  # still far: not accepted
    assert session.state is SessionState.COMMANDING_WAIT
    session.cycle(q_robot, q_robot)  # re-seeded from the measured joints
    assert session.state is SessionState.COMMANDING_ACTIVE
    np.testing.assert_array_equal(session.reference, q_robot)
    assert session.safety_stops == 1 and session.last_stop_reason == "jump"


def test_close_returns_to_idle_from_any_state():
    for state in SessionState:
        session = session_in(state)
        session.close(Q)
        assert session.state is SessionState.IDLE
    with pytest.raises(RuntimeError, match="already open"):
        session_in(SessionState.MONITORING_READY).open(Q)


def test_connection_quality_follows_late_periods_and_missing_commands():
    session = FriSession(CONFIG)
    session.open(Q)
    for _ in range(fri.QUALITY_WINDOW_PERIODS):
        session.cycle(None, Q, on_time=False)  # a loop that is always late never gets ready
    assert (
        session.quality is ConnectionQuality.POOR and session.state is SessionState.MONITORING_WAIT
    )
    version = session.version
    for _ in range(fri.QUALITY_WINDOW_PERIODS):
        session.cycle(None, Q)
    assert (
        session.quality is ConnectionQuality.EXCELLENT
        and session.state is SessionState.MONITORING_READY
    )
    assert session.version > version  # quality changes are changes a publisher sends
    session.request_commanding()
    session.cycle(Q, Q)
    for k in range(fri.QUALITY_WINDOW_PERIODS):  # a command every other period
        session.cycle(Q if k % 2 else None, Q)
    assert (
        session.quality is ConnectionQuality.POOR
        and session.state is SessionState.COMMANDING_ACTIVE
    )
    for k in range(fri.QUALITY_WINDOW_PERIODS):  # one period in 12 without a command: 92 %
        session.cycle(None if k % 12 == 0 else Q, Q)
    assert session.quality is ConnectionQuality.GOOD


@pytest.mark.parametrize(
    "name, value",
    [
        ("period_s", 0.0),
        ("command_timeout_periods", 0),
        ("start_tolerance_rad", -1.0),
        ("max_command_deviation_rad", np.nan),
    ],
)
def test_invalid_fri_config_is_refused(name, value):
    with pytest.raises(ValueError, match=name):
        FriConfig(**{name: value})


# ----------------------------------------------------------------------------------------- SimCore
def test_sim_core_starts_commanding_by_itself_and_sets_the_rest_position():
    core = SimCore(SimConfig(period_s=0.002))
    for _ in range(fri.MONITORING_WAIT_PERIODS + 1):
        sample = core.step(None)
    assert core.fri.state is SessionState.COMMANDING_WAIT
    assert core.ground_truth()["rest_position"] is None and core.ground_truth_version == 0
    np.testing.assert_array_equal(
        sample.forces.impedance, 0.0
    )  # no rest position yet: no spring force
    command = sample.q_measured + 0.002
    sample = core.step(command)
    assert core.fri.commanding and core.ground_truth_version == 1
    rest = np.array(core.ground_truth()["rest_position"])
    sample = core.step(command)
    # the hand's spring acts from the position where commanding started
    np.testing.assert_allclose(
        sample.forces.impedance,
        core.limb.impedance.force(
            sample.ee_position - rest, sample.ee_velocity, sample.ee_acceleration
        ),
        atol=1e-12,
    )
    assert np.linalg.norm(sample.ee_position - rest) > 0  # it moved toward the new command


def test_sim_core_advance_runs_the_physics_of_periods_no_client_missed():
    """advance(n): the robot and the hand move on exactly as in n periods without a new command
    (the reference held), with the hand's spring on and moving; the FRI session counts none."""
    cores = [SimCore(SimConfig(period_s=0.002, seed=7)) for _ in range(2)]
    for core in cores:
        for _ in range(fri.MONITORING_WAIT_PERIODS + 1):
            sample = core.step(None)
        sample = core.step(sample.q_measured + 0.002)  # commanding: the hand is on
        for _ in range(5):
            sample = core.step(core.fri.reference + 0.001)
    stepped, advanced = cores
    periods_before = advanced.fri.period_index
    for _ in range(30):
        expected = stepped.step(None)
    sample = advanced.advance(30)
    np.testing.assert_array_equal(sample.q, expected.q)
    np.testing.assert_array_equal(sample.q_measured, expected.q_measured)
    np.testing.assert_array_equal(sample.forces.measured, expected.forces.measured)
    assert sample.period_index == expected.period_index
    assert np.any(sample.forces.impedance != 0.0) and np.any(sample.qdot != 0.0)
    assert advanced.fri.period_index == periods_before and advanced.fri.commanding
    with pytest.raises(ValueError, match="periods"):
        advanced.advance(0)


def test_sim_core_without_auto_start_waits_for_the_request():
    core = SimCore(SimConfig(auto_start_commanding=False))
    for _ in range(50):
        core.step(None)
    assert core.fri.state is SessionState.MONITORING_READY
    assert core.request_commanding()[0] and core.fri.state is SessionState.COMMANDING_WAIT


def test_sim_core_external_torque_is_j_transpose_of_the_measured_force():
    core = SimCore(SimConfig())
    for _ in range(20):
        sample = core.step(None)
    sample = core.step(sample.q_measured + 0.01)
    for _ in range(5):
        sample = core.step(core.fri.reference + 0.001)
    np.testing.assert_allclose(
        sample.tau_external, core.robot.jacobian.T @ sample.forces.measured, atol=1e-12
    )
    assert np.any(sample.tau_external != 0.0)


def _guard_oracle(command, reference, q_measured, elapsed_s):
    """The documented checks in their order, written out for the property test (None: accept)."""
    if command.shape != (7,) or not np.all(np.isfinite(command)):
        return StopReason.NON_FINITE
    if np.any(command < IIWA14.q_min) or np.any(command > IIWA14.q_max):
        return StopReason.JOINT_LIMIT
    if np.any(np.abs(command - q_measured) > CONFIG.max_command_deviation_rad):
        return StopReason.JUMP
    if np.any(np.abs(command - reference) > IIWA14.v_max * elapsed_s):
        return StopReason.VELOCITY_LIMIT
    return None


_KINDS = ("slow", "fast", "limit", "nan", "jump")
_KIND_CUMULATIVE = np.cumsum((0.7, 0.12, 0.08, 0.05))  # the rest: jump


def _random_command(rng, reference, q_measured, elapsed_s):
    """A command near ``reference``: within or beyond the velocity bound, at or past a limit, NaN.

    A step's share of the bound is never within 0.1 % of 1, so that round-off cannot decide.
    """
    kind = _KINDS[np.searchsorted(_KIND_CUMULATIVE, rng.random())]
    bound = IIWA14.v_max * elapsed_s
    share = rng.uniform(-0.999, 0.999, 7)
    if kind == "fast":
        joint = rng.integers(7)
        share[joint] = np.copysign(rng.uniform(1.001, 3.0), rng.random() - 0.5)
    command = reference + share * bound
    joint = rng.integers(7)
    if kind == "limit":  # just past the nearer limit, often also slow enough
        to_max = IIWA14.q_max[joint] - reference[joint]
        to_min = reference[joint] - IIWA14.q_min[joint]
        past = rng.uniform(1e-9, 0.5 * bound[joint])
        command[joint] = (
            IIWA14.q_max[joint] + past if to_max < to_min else IIWA14.q_min[joint] - past
        )
    elif kind == "nan":
        command[joint] = (np.nan, np.inf, -np.inf)[rng.integers(3)]
    elif kind == "jump":
        command[joint] = q_measured[joint] + np.copysign(
            rng.uniform(0.2001, 0.5), rng.random() - 0.5
        )
    return command


@pytest.mark.parametrize("seed", range(4))
def test_random_command_streams_accept_nothing_outside_the_limits_or_too_fast(seed):
    """Random streams at the guard: it accepts exactly what the documented checks allow.

    Between two cycles the loop's clock advances a random ``dt`` (a burst of catch-up periods:
    ~0; on time: one period; a stall: up to 40 periods); a period may bring no command (now and
    then for a timeout's worth of periods). The guard
    is given the clock time since the last accepted command, as the node gives it; its
    documented elapsed time is the larger of that and the periods counted since. Every accepted
    command is within the joint limits, within ``max_command_deviation_rad`` of the measured
    joints and within ``v_max * elapsed`` of the last accepted one; every refused one is the
    documented stop (the first failing check, the measured position held, a restart through
    COMMANDING_WAIT); a command the checks allow is never refused.
    """
    rng = np.random.default_rng(seed)
    q_start = rng.uniform(IIWA14.q_min + 0.05, IIWA14.q_max - 0.05)
    near = rng.random(7) < 0.5  # these joints start just inside a limit
    q_start[near] = np.where(rng.random(7) < 0.5, IIWA14.q_max - 1e-3, IIWA14.q_min + 1e-3)[near]
    session = FriSession(CONFIG)
    session.open(q_start)
    for _ in range(fri.MONITORING_WAIT_PERIODS):
        session.cycle(None, q_start)
    session.request_commanding()
    session.cycle(q_start, q_start)
    assert session.commanding
    accepted = q_start.copy()  # the last accepted command
    clock_since_s, periods_since, silent_periods, silence_left = 0.0, 0, 0, 0
    counts = {"accepted": 0, **{reason: 0 for reason in StopReason}}
    for _ in range(2500):
        draw = rng.random()
        dt_s = (
            0.0 if draw < 0.15 else PERIOD_S if draw < 0.85 else PERIOD_S * rng.uniform(1.0, 40.0)
        ) * rng.uniform(0.99, 1.01)
        clock_since_s += dt_s
        periods_since += 1
        q_measured = np.clip(
            accepted + rng.uniform(-0.02, 0.02, 7), IIWA14.q_min, IIWA14.q_max
        )  # the robot lags its reference
        elapsed_s = max(clock_since_s, periods_since * PERIOD_S)
        if silence_left == 0 and rng.random() < 0.002:
            silence_left = CONFIG.command_timeout_periods + 5
        silence_left = max(0, silence_left - 1)
        command = (
            None
            if silence_left or rng.random() < 0.1
            else _random_command(rng, accepted, q_measured, elapsed_s)
        )
        stops = session.safety_stops
        reference = session.cycle(command, q_measured, elapsed_s=clock_since_s).copy()
        if command is None:
            silent_periods += 1
            expected = (
                StopReason.COMMAND_TIMEOUT
                if silent_periods >= CONFIG.command_timeout_periods
                and clock_since_s >= CONFIG.command_timeout_periods * PERIOD_S
                else None
            )
        else:
            expected = _guard_oracle(command, accepted, q_measured, elapsed_s)
        if expected is None:
            assert session.commanding and session.safety_stops == stops
            if command is not None:
                np.testing.assert_array_equal(reference, command)
                assert np.all((command >= IIWA14.q_min) & (command <= IIWA14.q_max))
                assert np.all(np.abs(command - accepted) <= IIWA14.v_max * elapsed_s)
                accepted = command
                clock_since_s, periods_since, silent_periods = 0.0, 0, 0
                counts["accepted"] += 1
            continue
        # refused: the documented stop, then a restart from where the robot is
        counts[expected] += 1
        assert not session.commanding and session.state is SessionState.MONITORING_READY
        assert session.safety_stops == stops + 1
        assert session.last_stop_reason == expected.value
        if expected is StopReason.JOINT_LIMIT:  # the report names a joint outside its limits
            joint = int(session.last_stop_detail.split(":")[0].removeprefix("joint ")) - 1
            assert not IIWA14.q_min[joint] <= command[joint] <= IIWA14.q_max[joint]
        np.testing.assert_array_equal(reference, q_measured)
        assert session.request_commanding()[0]
        session.cycle(q_measured, q_measured)
        assert session.commanding
        accepted = q_measured
        clock_since_s, periods_since, silent_periods, silence_left = 0.0, 0, 0, 0
    # every kind of outcome happened, else the stream tested less than it claims
    assert counts["accepted"] > 1000 and all(counts[reason] > 0 for reason in StopReason), counts
