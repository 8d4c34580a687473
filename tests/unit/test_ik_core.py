"""Unit tests of the rclpy-free IK node core: config, validation, safety of the command step."""

from __future__ import annotations

import collections

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iiwa_common import kinematics
from iiwa_common.kinematics import forward_kinematics, pose_error
from iiwa_common.parameters import config_from_parameters, parameter_fields, parameter_spec
from iiwa_ik_node import ik_core
from iiwa_ik_node.ik_core import Command, IKConfig, IKCore, Rejection, Status
from sim_bridge.fri import FriConfig, FriSession

Q_HOME = np.array([0.1, 0.5, -0.1, -1.2, 0.1, 0.8, 0.2])  # DH, well inside the limits
PERIOD_NS = 1_000_000
T0_NS = 1_000_000_000_000


def pose_arrays(T):
    return T[:3, 3].copy(), Rotation.from_matrix(T[:3, :3]).as_quat()  # (x, y, z, w)


def start_core(
    config: IKConfig | None = None, q_measured=Q_HOME, **core_kwargs
) -> tuple[IKCore, int]:
    core = IKCore(config or IKConfig(), **core_kwargs)
    core.on_measurement(q_measured, T0_NS)
    return core, T0_NS


def offer_target(core: IKCore, position, quaternion, frame_id: str, stamp_ns: int, now_ns: int):
    """Validate a target and make it the newest (prepare_target, use_target); the rejection."""
    prepared = core.prepare_target(position, quaternion, frame_id, stamp_ns, now_ns)
    if isinstance(prepared, Rejection):
        return prepared
    core.use_target(prepared)
    return None


def send_target(
    core: IKCore, T, t_ns: int, stamp_ns: int | None = None, frame_id: str = "iiwa_link_0"
):
    position, quaternion = pose_arrays(T)
    return offer_target(
        core, position, quaternion, frame_id, t_ns if stamp_ns is None else stamp_ns, t_ns
    )


def run_until_settled(core: IKCore, t_ns: int, steps: int = 5000) -> tuple[list[Command], int]:
    """Step at the period until no command comes; the target is kept fresh, the robot follows."""
    commands = []
    for _ in range(steps):
        t_ns += PERIOD_NS
        core._target = ik_core.Sample(core._target.value, core._target.stamp_ns, t_ns)
        if core.q_command is not None:
            core.on_measurement(core.q_command, t_ns)
        command = core.step(t_ns)
        if command is None:
            break
        commands.append(command)
    return commands, t_ns


def settled_at_home(config: IKConfig) -> tuple[IKCore, int]:
    """A core that has tracked the home pose until it settled, the robot following."""
    core, t = start_core(config)
    send_target(core, forward_kinematics(Q_HOME, config.model), t)
    _, t = run_until_settled(core, t)
    return core, t


# ------------------------------------------------------------------------------------------ config
def test_defaults_are_valid_and_described():
    config = IKConfig()
    assert config.model.q_max[0] == pytest.approx(np.deg2rad(170) - 0.05)
    assert all(parameter_spec(f).description for f in parameter_fields(IKConfig))
    # the safety-relevant ones are fixed at start (a margin change could not be met without a jump)
    fixed = {f.name for f in parameter_fields(IKConfig) if parameter_spec(f).read_only}
    assert {"joint_limit_margin_rad", "command_trigger", "qos_depth"} <= fixed
    assert {"method", "velocity_limit_scale", "command_period_s"}.isdisjoint(fixed)


@pytest.mark.parametrize(
    "name, value",
    [
        ("method", "gauss"),
        ("position_tolerance_m", 0.0),
        ("rotation_tolerance_rad", float("nan")),
        ("max_iterations", 0),
        ("weight_position", -1.0),
        ("weight_orientation", 0.0),
        ("weight_elbow", -0.1),
        ("tool_length_m", -0.01),
        ("joint_limit_margin_rad", -0.1),
        ("joint_limit_margin_rad", 3.0),
        ("velocity_limit_scale", 0.0),
        ("velocity_limit_scale", 1.5),
        ("command_period_s", 0.0),
        ("command_period_s", 1.0),
        ("stale_timeout_s", float("inf")),
        ("frame_id", ""),
        ("max_future_stamp_s", -1.0),
        ("reseed_threshold_rad", 0.0),
        ("qos_depth", 0),
        ("qos_reliability", "sometimes"),
        ("diagnostics_rate_hz", 100.0),
        ("max_iterations", 2.5),
        ("max_iterations", True),
        ("velocity_limit_scale", "fast"),
        ("publish_forward_commands", 1),
    ],
)
def test_invalid_values_are_refused_with_the_parameter_name(name, value):
    with pytest.raises(ValueError, match=name):
        IKConfig().replace(**{name: value})


def test_unknown_parameter_is_refused():
    with pytest.raises(ValueError, match="unknown"):
        config_from_parameters(IKConfig, {"not_a_parameter": 1})


# -------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "position, quaternion, frame_id, stamp_offset_s, expected",
    [
        ([0.5, 0.0, 0.5], [0, 0, 0, 1], "iiwa_link_0", 0.0, None),
        ([0.5, 0.0, 0.5], [0, 0, 0, 3.0], "iiwa_link_0", 0.0, None),  # normalised
        (
            [0.5, 0.0, 0.5],
            [0, 0, 0, 1],
            "iiwa_link_0",
            -100.0,
            None,
        ),  # old is fine here (staleness is by arrival)
        ([np.nan, 0.0, 0.5], [0, 0, 0, 1], "iiwa_link_0", 0.0, Rejection.NON_FINITE),
        ([0.5, np.inf, 0.5], [0, 0, 0, 1], "iiwa_link_0", 0.0, Rejection.NON_FINITE),
        ([0.5, 0.0, 0.5], [0, 0, np.nan, 1], "iiwa_link_0", 0.0, Rejection.NON_FINITE),
        ([0.5, 0.0, 0.5], [0, 0, 0, 0], "iiwa_link_0", 0.0, Rejection.BAD_QUATERNION),
        ([0.5, 0.0, 0.5], [1e-9, 0, 0, 0], "iiwa_link_0", 0.0, Rejection.BAD_QUATERNION),
        ([0.5, 0.0, 0.5], [0, 0, 0, 1], "world", 0.0, Rejection.WRONG_FRAME),
        ([0.5, 0.0, 0.5], [0, 0, 0, 1], "", 0.0, Rejection.WRONG_FRAME),
        ([0.5, 0.0, 0.5], [0, 0, 0, 1], "iiwa_link_0", 5.0, Rejection.FUTURE_STAMP),
    ],
)
def test_validate_pose(position, quaternion, frame_id, stamp_offset_s, expected):
    now_ns = T0_NS
    T, rejection = ik_core.validate_pose(
        np.array(position),
        np.array(quaternion, dtype=float),
        frame_id,
        now_ns + int(stamp_offset_s * 1e9),
        now_ns,
        IKConfig(),
    )
    assert rejection is expected
    if expected is None:
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], position)
    else:
        assert T is None


def test_quaternion_conversions_match_scipy():
    rng = np.random.default_rng(1)
    for quaternion in Rotation.random(200, random_state=rng).as_quat():
        np.testing.assert_allclose(
            kinematics.quaternion_to_matrix(2.0 * quaternion),
            Rotation.from_quat(quaternion).as_matrix(),
            atol=1e-12,
        )
        back = kinematics.matrix_to_quaternion(Rotation.from_quat(quaternion).as_matrix())
        assert back[3] >= 0
        np.testing.assert_allclose(np.abs(back @ quaternion), 1.0, atol=1e-12)


def test_rejections_are_counted_and_keep_the_previous_target():
    core, t = start_core()
    T_good = forward_kinematics(Q_HOME, core.config.model)
    assert send_target(core, T_good, t) is None
    position, _ = pose_arrays(T_good)
    assert (
        offer_target(core, position, np.zeros(4), "iiwa_link_0", t, t) is Rejection.BAD_QUATERNION
    )
    assert (
        offer_target(core, position * np.nan, np.array([0, 0, 0, 1.0]), "iiwa_link_0", t, t)
        is Rejection.NON_FINITE
    )
    assert (
        core.on_elbow_target(np.array([0, 0, np.inf]), "iiwa_link_0", t, t) is Rejection.NON_FINITE
    )
    assert core.on_measurement(np.full(7, np.nan), t) is Rejection.BAD_JOINT_STATE
    assert core.counters["inputs_rejected"] == 4
    assert core.counters["target_rejected_bad_quaternion"] == 1
    assert core._target.value is not None and np.allclose(core._target.value, T_good)


# ------------------------------------------------------------------------------------ command step
def test_first_command_waits_for_joint_states_then_starts_at_them():
    core = IKCore(IKConfig())
    T = forward_kinematics(Q_HOME + 0.01, core.config.model)
    send_target(core, T, T0_NS)
    assert core.step(T0_NS) is None
    assert core.status is Status.WAITING_FOR_JOINT_STATE
    core.on_measurement(Q_HOME, T0_NS)
    command = core.step(T0_NS + PERIOD_NS)
    assert command.reseeded and command.solved
    assert np.all(np.abs(command.q - Q_HOME) <= core.config.max_step_rad + 1e-12)


def test_tracks_a_stream_of_targets_and_fk_matches():
    core, t = start_core()
    rng = np.random.default_rng(2)
    q_path = (
        Q_HOME + 0.002 * np.cumsum(rng.standard_normal((200, 7)), axis=0) * 0.1
    )  # slow random walk
    for q in q_path:
        t += PERIOD_NS
        T = forward_kinematics(q, core.config.model)
        send_target(core, T, t, stamp_ns=t - 123)
        command = core.step(t)
        assert command is not None and command.stamp_ns == t - 123 and command.reachable
        if not command.rate_limited:
            position_error, rotation_error = pose_error(
                forward_kinematics(command.q, core.config.model), T
            )
            assert position_error < 1e-4 and rotation_error < 1e-3
    assert core.counters["solves"] == len(q_path)


def test_only_the_newest_of_a_burst_of_targets_is_solved():
    """Targets that arrive between two steps never queue: one solve, for the newest."""
    core, t = start_core()
    model = core.config.model
    send_target(core, forward_kinematics(Q_HOME, model), t)
    core.step(t)
    solves = core.counters["solves"]
    burst = [
        forward_kinematics(Q_HOME + 1e-5 * k, model) for k in range(1, 21)
    ]  # within one rate-limited step
    for k, T in enumerate(burst):
        send_target(core, T, t + k, stamp_ns=t + k)
    t += PERIOD_NS
    command = core.step(t)
    assert core.counters["solves"] == solves + 1
    assert command.stamp_ns == t - PERIOD_NS + len(burst) - 1
    assert not command.rate_limited
    position_error, _ = pose_error(forward_kinematics(command.q, model), burst[-1])
    assert position_error < 1e-6 < pose_error(burst[-2], burst[-1])[0]


def test_a_30_cm_jump_is_followed_within_the_velocity_limits():
    config = IKConfig()
    core, t = settled_at_home(config)
    model = config.model
    T_start = forward_kinematics(Q_HOME, model)
    T_jump = T_start.copy()
    T_jump[:3, 3] += np.array([0.0, 0.3, 0.0])
    send_target(core, T_jump, t)
    q_previous = core.q_command
    commands, t = run_until_settled(core, t)
    steps = np.abs(np.diff(np.vstack([q_previous] + [c.q for c in commands]), axis=0))
    assert np.all(steps <= config.max_step_rad + 1e-12)
    assert commands[0].rate_limited and core.counters["rate_limited_steps"] > 10
    assert not commands[-1].rate_limited
    position_error, _ = pose_error(forward_kinematics(commands[-1].q, model), T_jump)
    assert position_error < 1e-4


def test_stale_target_holds_the_last_command_then_resumes():
    config = IKConfig(stale_timeout_s=0.05)
    core, t = start_core(config)
    T = forward_kinematics(Q_HOME, config.model)
    T_far = T.copy()
    T_far[:3, 3] += [0.0, 0.2, 0.0]
    send_target(core, T_far, t)
    moving = [core.step(t + k * PERIOD_NS) for k in range(1, 40)]
    assert all(c is not None for c in moving)
    q_held = core.q_command
    t += 60 * PERIOD_NS  # no target for longer than the timeout
    assert core.step(t) is None and core.status is Status.HOLDING_STALE
    assert core.step(t + PERIOD_NS) is None
    np.testing.assert_array_equal(core.q_command, q_held)
    # a node that answers every robot cycle repeats the held command: the robot stands, no stop
    repeated = core.repeat_last_command()
    assert repeated is not None and not repeated.reseeded
    np.testing.assert_array_equal(repeated.q, q_held)
    core.on_measurement(q_held, t)
    send_target(core, T_far, t + 2 * PERIOD_NS)
    assert core.step(t + 3 * PERIOD_NS) is not None


def test_reseeds_from_measurement_when_the_robot_did_not_follow():
    config = IKConfig()
    core, t = settled_at_home(config)
    T = forward_kinematics(Q_HOME, config.model)
    # robot moved away (e.g. pushed)
    q_stopped = Q_HOME + np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(1, config.reseed_confirmations):  # not confirmed yet: hold
        t += PERIOD_NS
        core.on_measurement(q_stopped, t)
        send_target(core, T, t)
        assert core.step(t) is None and core.status is Status.DIVERGED
    t += PERIOD_NS
    core.on_measurement(q_stopped, t)
    send_target(core, T, t)
    command = core.step(t)
    assert command.reseeded and core.counters["reseeds"] == 1
    assert np.all(np.abs(command.q - q_stopped) <= config.max_step_rad + 1e-12)


def run_with_robot(core: IKCore, t_ns: int, targets, robot_follows: bool, q_robot):
    """Step once a period for each target pose (streamed, as teleoperation does).

    The robot reports ``q_robot`` each period and, if it follows, moves to each command. Returns
    the commands, the time and the robot's position.
    """
    commands = []
    for T in targets:
        t_ns += PERIOD_NS
        core.on_measurement(q_robot, t_ns)
        send_target(core, T, t_ns)
        command = core.step(t_ns)
        if command is not None:
            commands.append(command)
            if robot_follows:
                q_robot = command.q
    return commands, t_ns, q_robot


def test_after_a_reseed_a_target_at_the_robots_pose_settles_there():
    """The robot was held (did not follow a far target); then the target is where the robot is.

    The re-seed solves from the measured joints: the command stays on the robot, no cycle of
    drift and re-seed.
    """
    config = IKConfig()
    model = config.model
    core, t = start_core(config)
    T_home = forward_kinematics(Q_HOME, model)
    # a far target in another part of the null space of the home pose
    T_far = forward_kinematics(Q_HOME + np.array([0.8, 0.0, 0.8, 0.0, 0.0, 0.0, 0.0]), model)
    # held: the command leaves the robot, diverges and re-seeds again and again
    _, t, _ = run_with_robot(core, t, [T_far] * 1000, robot_follows=False, q_robot=Q_HOME)
    assert core.counters["reseeds"] >= 1
    _, t, _ = run_with_robot(core, t, [T_home] * 500, robot_follows=False, q_robot=Q_HOME)
    reseeds = core.counters["reseeds"]
    commands, t, _ = run_with_robot(core, t, [T_home] * 3000, robot_follows=False, q_robot=Q_HOME)
    assert core.counters["reseeds"] == reseeds, "drifted off the robot and re-seeded again"
    assert np.max(np.abs(core.q_command - Q_HOME)) < 1e-6
    assert all(np.max(np.abs(c.q - Q_HOME)) < 1e-6 for c in commands)


def test_held_while_targets_move_then_released_settles_on_the_last_target():
    config = IKConfig()
    model = config.model
    core, t = start_core(config)
    path = [
        forward_kinematics(
            Q_HOME + np.array([0.0, 0.3, 0.0, 0.2, 0.0, 0.0, 0.3]) * k / 1000, model
        )
        for k in range(1000)
    ]
    _, t, q_robot = run_with_robot(core, t, path, robot_follows=False, q_robot=Q_HOME)
    assert core.counters["reseeds"] >= 1
    T_last = path[-1]
    # released: the robot follows; after it has arrived nothing moves any more
    _, t, q_robot = run_with_robot(core, t, [T_last] * 2000, robot_follows=True, q_robot=q_robot)
    reseeds = core.counters["reseeds"]
    commands, t, q_robot = run_with_robot(
        core, t, [T_last] * 2000, robot_follows=True, q_robot=q_robot
    )
    assert core.counters["reseeds"] == reseeds
    assert all(np.max(np.abs(c.q - q_robot)) < 1e-9 for c in commands)
    position_error, rotation_error = pose_error(forward_kinematics(q_robot, model), T_last)
    assert position_error < 1e-5 and rotation_error < 1e-4


def run_with_lagging_robot(core: IKCore, t_ns: int, T, lag_periods: int, periods: int):
    """Stream ``T`` once a period; the robot reports the command of ``lag_periods`` ago."""
    reported = collections.deque([core.q_command] * lag_periods, maxlen=lag_periods)
    commands = []
    for _ in range(periods):
        t_ns += PERIOD_NS
        core.on_measurement(reported[0], t_ns)
        send_target(core, T, t_ns)
        command = core.step(t_ns)
        if command is not None:
            commands.append(command)
        reported.append(core.q_command)
    return commands, t_ns


@pytest.mark.parametrize("lag_s, reseeds", [(0.08, False), (0.25, True)])
def test_a_robot_that_follows_late_is_not_reseeded(lag_s, reseeds):
    """A robot that reports the commands late (here at the rate limit, further from the newest
    command than the re-seed threshold) follows: no re-seed, every step within the bound of the
    previous command. Beyond ``follow_lag_s`` it counts as not following."""
    config = IKConfig()
    core, t = settled_at_home(config)
    lag_periods = round(lag_s * 1e9 / PERIOD_NS)
    # the lagging robot is further from the newest command than the threshold
    assert lag_periods * config.max_step_rad.min() > config.reseed_threshold_rad
    q_far = Q_HOME + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.8])
    T_far = forward_kinematics(q_far, config.model)
    commands, t = run_with_lagging_robot(core, t, T_far, lag_periods, periods=600)
    assert (core.counters["reseeds"] > 0) is reseeds
    if not reseeds:
        assert len(commands) == 600 and not any(c.reseeded for c in commands)
        steps = np.abs(np.diff([c.q for c in commands], axis=0))
        assert np.all(steps <= config.max_step_rad * (1 + 1e-9))


def test_one_odd_joint_state_holds_without_a_jump():
    """A single sample far from the command (e.g. a publisher in the wrong joint convention)."""
    config = IKConfig()
    core, t = settled_at_home(config)
    q_before = core.q_command
    core.on_measurement(Q_HOME * [1, -1, 1, -1, 1, -1, 1], t + PERIOD_NS)
    send_target(core, forward_kinematics(Q_HOME + 1e-4, config.model), t + PERIOD_NS)
    assert core.step(t + PERIOD_NS) is None and core.status is Status.DIVERGED
    core.on_measurement(q_before, t + 2 * PERIOD_NS)  # the robot is where it was commanded
    command = core.step(t + 2 * PERIOD_NS)
    assert command is not None and not command.reseeded and core.counters["reseeds"] == 0
    assert np.all(np.abs(command.q - q_before) <= config.max_step_rad + 1e-12)


def test_an_old_joint_state_does_not_reseed():
    """Joint states stop arriving while the arm moves: the last one is no reason to jump back."""
    config = IKConfig()
    core, t = settled_at_home(config)
    model = config.model
    core.on_measurement(core.q_command, t)  # the last joint state
    q_far = Q_HOME + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.4])
    previous = core.q_command
    for _ in range(300):  # 0.3 s of wrist motion at the rate limit, no joint states
        t += PERIOD_NS
        send_target(core, forward_kinematics(q_far, model), t)
        command = core.step(t)
        if command is not None:
            assert not command.reseeded
            assert np.all(np.abs(command.q - previous) <= config.max_step_rad + 1e-12)
            previous = command.q
    assert core.counters["reseeds"] == 0


def test_resuming_after_a_stale_hold_starts_from_the_robot():
    """The robot moved while the node held (e.g. hand guiding): no jump back to the old command."""
    config = IKConfig()
    core, t = settled_at_home(config)
    model = config.model
    t += int(2 * config.stale_timeout_s * 1e9)
    assert core.step(t) is None and core.status is Status.HOLDING_STALE
    q_moved = Q_HOME + 0.03  # below the divergence threshold, yet 25 steps away
    core.on_measurement(q_moved, t)
    send_target(core, forward_kinematics(Q_HOME, model), t)
    command = core.step(t)
    assert command.reseeded
    assert np.all(np.abs(command.q - q_moved) <= config.max_step_rad + 1e-12)


def test_measured_outside_limits_refuses_to_command():
    config = IKConfig()
    q_outside = Q_HOME.copy()
    q_outside[1] = config.model.q_max[1] + 0.01
    core, t = start_core(config, q_measured=q_outside)
    send_target(core, forward_kinematics(Q_HOME, config.model), t)
    assert core.step(t + PERIOD_NS) is None
    assert core.status is Status.MEASURED_OUTSIDE_LIMITS
    assert core.diagnostics()[0] == "ERROR"


def test_unreachable_target_moves_toward_the_best_pose_without_a_jump():
    config = IKConfig()
    core, t = start_core(config)
    T = forward_kinematics(Q_HOME, config.model)
    T[:3, 3] = [2.0, 0.0, 0.5]  # 2 m away: out of reach
    send_target(core, T, t)
    q_previous = core.q_command if core.q_command is not None else Q_HOME
    commands, _ = run_until_settled(core, t, steps=3000)
    assert commands and not commands[0].reachable
    assert core.counters["solve_failures"] == 1
    q = np.vstack([q_previous] + [c.q for c in commands])
    assert np.all(np.abs(np.diff(q, axis=0)) <= config.max_step_rad + 1e-12)
    reach = np.linalg.norm(forward_kinematics(commands[-1].q, config.model)[:3, 3] - T[:3, 3])
    assert reach < np.linalg.norm(forward_kinematics(Q_HOME, config.model)[:3, 3] - T[:3, 3])
    assert core.diagnostics()[0] == "WARN"


class CountingSolve:
    """The default solve, recording the elbow argument of every call."""

    def __init__(self):
        self.elbows = []

    def __call__(self, config, T, q_seed, elbow):
        self.elbows.append(elbow)
        return ik_core.solve_with_config(config, T, q_seed, elbow)


def test_targets_solved_ahead_give_the_same_commands_and_their_steps_do_not_solve():
    """prepare_target + solve_ahead between steps, use_target at the step (joint_state trigger).

    That commands exactly what solving in the step does, seeds and rate limits included.
    """
    model = IKConfig().model
    path = [
        forward_kinematics(
            Q_HOME + np.array([0.02, -0.01, 0.015, 0.02, -0.01, 0.02, 0.01]) * k, model
        )
        for k in range(40)
    ]  # 20 mrad per joint per target: the rate limit binds
    solve_lazily, solve_ahead = CountingSolve(), CountingSolve()
    lazy, t = start_core(solve=solve_lazily)
    ahead, _ = start_core(solve=solve_ahead)
    prepared = None
    for k, T in enumerate(path):
        t += PERIOD_NS
        send_target(lazy, T, t, stamp_ns=k)
        if prepared is None:  # the first target: nothing to start from until the first step
            prepared = ahead.prepare_target(*pose_arrays(T), "iiwa_link_0", k, t)
        ahead.use_target(prepared)
        calls_before_step = len(solve_ahead.elbows)
        lazy_command, ahead_command = lazy.step(t), ahead.step(t)
        assert len(solve_ahead.elbows) == calls_before_step + (
            k == 0
        )  # only the first step solved
        assert ahead_command.stamp_ns == lazy_command.stamp_ns == k
        np.testing.assert_array_equal(ahead_command.q, lazy_command.q)
        assert (ahead_command.solved, ahead_command.rate_limited) == (
            lazy_command.solved,
            lazy_command.rate_limited,
        )
        for core in (lazy, ahead):
            core.on_measurement(core.q_command, t)
        if k + 1 < len(path):  # the next target arrives between two steps and is solved there
            prepared = ahead.prepare_target(*pose_arrays(path[k + 1]), "iiwa_link_0", k + 1, t)
            ahead.solve_ahead(prepared, t)
            assert prepared.goal is not None
    assert lazy.counters["rate_limited_steps"] > 0
    assert len(solve_ahead.elbows) == len(solve_lazily.elbows) == len(path)


def test_an_elbow_target_after_solving_ahead_is_solved_again_at_the_step():
    solve = CountingSolve()
    core, t = start_core(solve=solve)
    model = core.config.model
    send_target(core, forward_kinematics(Q_HOME, model), t)
    core.step(t)
    prepared = core.prepare_target(
        *pose_arrays(forward_kinematics(Q_HOME + 0.001, model)), "iiwa_link_0", t, t
    )
    core.solve_ahead(prepared, t)
    assert solve.elbows[-1] is None
    elbow = kinematics.elbow_position(Q_HOME, model) + np.array([0.0, 0.05, 0.0])
    assert core.on_elbow_target(elbow, "iiwa_link_0", t, t) is None
    core.use_target(prepared)
    calls = len(solve.elbows)
    command = core.step(t + PERIOD_NS)
    assert len(solve.elbows) == calls + 1 and np.array_equal(solve.elbows[-1], elbow)
    assert command is not None and command.solved


def test_solving_ahead_without_a_seed_leaves_the_solve_to_the_step():
    solve = CountingSolve()
    core = IKCore(IKConfig(), solve=solve)  # no joint state, no command yet
    prepared = core.prepare_target(
        *pose_arrays(forward_kinematics(Q_HOME, core.config.model)), "iiwa_link_0", T0_NS, T0_NS
    )
    core.solve_ahead(prepared, T0_NS)
    assert prepared.goal is None and not solve.elbows
    core.use_target(prepared)
    core.on_measurement(Q_HOME, T0_NS)
    command = core.step(T0_NS)
    assert command is not None and command.solved and len(solve.elbows) == 1


def test_prepare_target_validates_and_counts_without_using_the_target():
    core, t = start_core()
    position, quaternion = pose_arrays(forward_kinematics(Q_HOME, core.config.model))
    assert core.prepare_target(position, quaternion, "world", t, t) is Rejection.WRONG_FRAME
    assert (
        core.prepare_target(position * np.nan, quaternion, "iiwa_link_0", t, t)
        is Rejection.NON_FINITE
    )
    assert isinstance(
        core.prepare_target(position, quaternion, "iiwa_link_0", t, t), ik_core.PreparedTarget
    )
    assert core.counters["targets_received"] == 3 and core.counters["inputs_rejected"] == 2
    assert core.step(t) is None  # prepared, not used: no target yet


def test_solver_exceptions_are_contained_and_the_next_target_served():
    calls = []

    def flaky_solve(config, T, q_seed, elbow):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("solver blew up")
        return ik_core.solve_with_config(config, T, q_seed, elbow)

    core, t = start_core(solve=flaky_solve)
    T = forward_kinematics(Q_HOME, core.config.model)
    for k in range(3):
        t += PERIOD_NS
        send_target(core, T, t, stamp_ns=k)
        command = core.step(t)
        if k == 1:
            assert command is None or not command.solved
    assert core.counters["solver_errors"] == 1 and "blew up" in core.last_error
    assert command is not None and command.solved and command.stamp_ns == 2


def test_elbow_target_moves_the_elbow_and_keeps_the_pose():
    from iiwa_common.kinematics import elbow_position

    config = IKConfig(weight_elbow=1.0)
    core, t = start_core(config)
    T = forward_kinematics(Q_HOME, config.model)
    elbow_home = elbow_position(Q_HOME, config.model)
    elbow_target = elbow_home + np.array([0.0, 0.1, 0.0])
    core.on_elbow_target(elbow_target, "iiwa_link_0", t, t)
    send_target(core, T, t)
    commands, _ = run_until_settled(core, t)
    q = commands[-1].q
    assert np.linalg.norm(elbow_position(q, config.model) - elbow_target) < 0.5 * np.linalg.norm(
        elbow_home - elbow_target
    )
    position_error, rotation_error = pose_error(forward_kinematics(q, config.model), T)
    assert position_error < 1e-4 and rotation_error < 1e-3


def test_config_swap_applies_to_the_next_step():
    core, t = start_core()
    T = forward_kinematics(Q_HOME, core.config.model)
    T[:3, 3] += [0.0, 0.2, 0.0]
    send_target(core, T, t)
    first = core.step(t + PERIOD_NS)
    core.config = core.config.replace(velocity_limit_scale=0.1, method="nr")
    second = core.step(t + 2 * PERIOD_NS)
    assert np.all(np.abs(second.q - first.q) <= 0.1 * core.config.model.v_max * 1e-3 + 1e-12)


# -------------------------------------------------------------------------------------- properties
@pytest.mark.parametrize("seed", range(4))
def test_no_input_stream_produces_an_unsafe_command(seed):
    """Random streams of good, jumping, unreachable and garbage inputs, random timing.

    Every command lies inside limits minus margin and within ``v_max * scale * min(dt, period)``
    of the previous command, ``dt`` the time since it (or within one period's step of the measured
    joints when re-seeded).
    """
    rng = np.random.default_rng(seed)
    config = IKConfig(method=("lm", "nr", "bfgs", "lm")[seed], stale_timeout_s=0.02)
    model = config.model
    core, t = start_core(config)
    q_measured, q_previous, t_previous = Q_HOME.copy(), None, None
    n_commands = 0
    period_s = config.command_period_s
    short_steps = 0  # commands less than a period after the previous one
    pending = []
    for _ in range(1500):
        t += int(rng.choice([0, 1, 1, 1, 3, 50]) * PERIOD_NS * rng.uniform(0.1, 1.5)) - (
            PERIOD_NS if rng.random() < 0.01 else 0
        )  # zero, normal, late, stalled and backwards steps
        kind = rng.random()
        q_random = rng.uniform(model.q_min - 0.5, model.q_max + 0.5)
        if kind < 0.4:
            T = forward_kinematics(np.clip(q_random, model.q_min, model.q_max), model)
            if rng.random() < 0.5:
                send_target(core, T, t)
            else:  # the joint_state trigger's path: validated now, maybe solved ahead, used later
                prepared = core.prepare_target(*pose_arrays(T), "iiwa_link_0", t, t)
                if rng.random() < 0.8:
                    core.solve_ahead(prepared, t)
                pending.append(prepared)
            if pending and rng.random() < 0.5:
                core.use_target(pending.pop(int(rng.integers(len(pending)))))
        elif kind < 0.5:  # unreachable
            position = rng.uniform(-3, 3, 3)
            offer_target(core, position, rng.standard_normal(4), "iiwa_link_0", t, t)
        elif kind < 0.6:  # garbage
            position = rng.choice([np.nan, np.inf, -np.inf, 1e300, 0.0], 3)
            quaternion = rng.choice([np.nan, 0.0, 1e-12, 1.0, 1e300], 4)
            offer_target(
                core,
                position,
                quaternion,
                str(rng.choice(["iiwa_link_0", "world"])),
                t + int(rng.choice([0, 10**10])),
                t,
            )
        elif kind < 0.7:
            core.on_elbow_target(rng.uniform(-1, 1, 3), "iiwa_link_0", t, t)
        elif kind < 0.85:  # the robot follows, lags, or is somewhere else
            if q_previous is not None:
                q_measured = q_previous + rng.choice([0.0, 0.01, 0.5]) * rng.standard_normal(7)
            core.on_measurement(q_measured, t)
            if rng.random() < 0.7:  # the position the robot reports it applied: ours, or not
                core.on_robot_reference(
                    q_measured if rng.random() < 0.5 else rng.choice([np.nan, 0.0, 1.0], 7), t
                )
        command = core.step(t)
        if command is None:
            continue
        n_commands += 1
        q = command.q
        assert np.all(np.isfinite(q))
        assert np.all(q >= model.q_min) and np.all(q <= model.q_max)
        if command.reseeded:
            reference, dt_s = core._measured.value, period_s
        else:
            reference, dt_s = q_previous, min(max(t - t_previous, 0) * 1e-9, period_s)
            short_steps += dt_s < 0.9 * period_s and bool(np.any(q != reference))
        max_step = model.v_max * config.velocity_limit_scale * dt_s
        assert np.all(np.abs(q - reference) <= max_step + 1e-12)
        q_previous, t_previous = q, t
    assert n_commands > 100 and short_steps > 10  # the time-dependent part was exercised
    assert core.counters["rate_limited_steps"] > 0 and core.counters["inputs_rejected"] > 0


@pytest.mark.parametrize("seed", range(2))
def test_a_robot_that_applies_only_some_commands_never_receives_a_step_beyond_the_bound(seed):
    """Random step times, stalls and publish delays (the loop held off between a step and its
    publish); a robot that takes the newest command sent at each of its own (late, jittered)
    cycles, so that most are overwritten unseen (dropped). Two commands it applies one after the
    other differ by at most ``v_max * scale * (period + elapsed)``, ``elapsed`` the robot's time
    between them (at least a period): within the robot's velocity guard at the default scale 0.5.

    The first step after the robot's applied command is capped at a period, the rest sum to at
    most the time between their steps, which lies inside ``elapsed`` when each command reaches
    the robot as it is sent (a delivery delayed by more than a period is outside this bound)."""
    rng = np.random.default_rng(seed)
    config = IKConfig(stale_timeout_s=1.0)
    model, period_ns = config.model, PERIOD_NS
    core, t = start_core(config)
    far = [forward_kinematics(q, model) for q in (Q_HOME + 0.6, Q_HOME - 0.6)]
    sent = []  # (send time, command), in order
    for k in range(2500):
        send_target(core, far[(k // 400) % 2], t)  # always on the way: rate limited
        if core.q_command is not None:
            core.on_measurement(core.q_command, t)
        command = core.step(t)
        if command is not None:
            if rng.random() < 0.2:  # held off before the publish
                t += int(rng.uniform(0.0, 3.0) * period_ns)
            sent.append((t, command.q))
        t += int(period_ns * rng.choice([0.1, 0.5, 1.0, 1.0, 1.0, 1.3, 4.0]))
    assert core.counters["rate_limited_steps"] > 800
    send_times = np.array([s for s, _ in sent])
    reference, applied_ns, newest = None, None, -1
    robot_ns, n_applied = send_times[0], 0
    while robot_ns < send_times[-1]:
        robot_ns += period_ns
        tick_ns = robot_ns + int(rng.uniform(0.0, 0.9) * period_ns)  # the robot's loop is late
        index = int(np.searchsorted(send_times, tick_ns, side="right")) - 1
        if index <= newest:
            continue
        newest, q = index, sent[index][1]
        if reference is not None:
            elapsed_s = max(tick_ns - applied_ns, period_ns) * 1e-9
            bound = (
                model.v_max * config.velocity_limit_scale * (config.command_period_s + elapsed_s)
            )
            assert np.all(np.abs(q - reference) <= bound + 1e-12)
            assert np.all(np.abs(q - reference) <= model.v_max * elapsed_s + 1e-12)
        reference, applied_ns, n_applied = q, tick_ns, n_applied + 1
    assert 0.2 * len(sent) < n_applied < 0.9 * len(sent)  # the robot applied only some


def run_against_fri_guard(
    seed: int, reports_reference: bool, delays=(0, 0, 0, 0, 1, 2, 3), periods: int = 3000
):
    """The core answering a simulated FRI session (``sim_bridge.fri``) once per robot period, at
    full speed toward far targets, its commands reaching the robot late by a number of periods
    drawn from ``delays`` (in order); the robot takes the newest arrived command each period.
    Returns (the session, the core, the robot's references, one per period)."""
    rng = np.random.default_rng(seed)
    config = IKConfig(stale_timeout_s=1.0)
    period_ns = int(config.command_period_s * 1e9)
    session = FriSession(
        FriConfig(
            period_s=config.command_period_s,
            command_timeout_periods=100,
            start_tolerance_rad=0.05,
            max_command_deviation_rad=0.2,
        )
    )
    session.open(Q_HOME)
    while not session.request_commanding()[0]:
        session.cycle(None, Q_HOME)
    core = IKCore(config)
    far = [forward_kinematics(q, config.model) for q in (Q_HOME + 0.6, Q_HOME - 0.6)]
    in_flight: collections.deque = collections.deque()  # (first period it can be taken, q)
    arrival, references = 0, []
    for k in range(periods):
        t = T0_NS + k * period_ns
        reference = session.reference  # a stiff servo: the robot is where it is commanded
        core.on_measurement(reference, t)
        if reports_reference:
            core.on_robot_reference(reference, t)
        send_target(core, far[(k // 400) % 2], t)
        # the robot's take of period k comes before this state's answer (the next period's at
        # the earliest)
        newest = None
        while in_flight and in_flight[0][0] <= k:
            newest = in_flight.popleft()[1]
        session.cycle(newest, reference)
        references.append(session.reference)
        if session.safety_stops:
            break
        command = core.step(t)
        if command is not None:
            arrival = max(arrival, k + 1 + int(rng.choice(delays)))
            in_flight.append((arrival, command.q))
    return session, core, np.array(references)


@pytest.mark.parametrize("seed", range(2))
def test_commands_that_reach_the_robot_late_stay_within_its_guard_when_it_reports_its_position(
    seed,
):
    """Without the robot's reported position, commands delivered late reach the robot as several
    steps in one period and its guard stops it; with it, none does, and the arm still moves."""
    stopped, _, _ = run_against_fri_guard(seed, reports_reference=False)
    assert stopped.last_stop_reason == "velocity_limit"

    session, core, references = run_against_fri_guard(seed, reports_reference=True)
    assert session.safety_stops == 0 and session.commanding
    assert core.counters["robot_guard_limited_steps"] > 10  # the bound was at work
    # the bound slows the arm, it does not hold it: at least half the way of commands on time
    _, on_time_core, on_time = run_against_fri_guard(seed, reports_reference=True, delays=(0,))
    assert on_time_core.counters["robot_guard_limited_steps"] == 0  # on time it costs nothing
    travel, travel_on_time = (
        np.abs(np.diff(r, axis=0)).max(axis=1).sum() for r in (references, on_time)
    )
    assert travel > 0.5 * travel_on_time
