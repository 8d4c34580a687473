"""rclpy-free core of the IK node: configuration, input validation and the safe command step.

The node (:mod:`iiwa_ik_node.ik_node`) is a thin shell over :class:`IKCore`: it converts messages
into arrays, hands them to ``prepare_target`` / ``use_target``, ``on_elbow_target`` and
``on_measurement``, and publishes what :meth:`IKCore.step` returns.

Conventions
-----------
* Joint angles here are in the DH convention of :mod:`iiwa_common.kinematics`; the node converts
  from / to KUKA's convention at the topic boundary.
* Poses are ``T_base_ee`` (4x4) in the base frame ``iiwa_link_0``; quaternions are ``(x, y, z, w)``
  as in geometry_msgs.
* Times are integer nanoseconds of the node clock (``now_ns``); stamps are the senders'.

Safety invariants of every :class:`Command` (tested as properties over random input streams):

* ``q_min + margin <= q <= q_max - margin`` (the limits of ``config.model``);
* ``|q - q_previous| <= v_max * velocity_limit_scale * min(dt, command_period_s)`` per joint,
  where ``q_previous`` is the previous command, or the measured position after a re-seed
  (``Command.reseeded``) or for the first command. A limited step is the full step scaled down
  by its most limited joint, so the arm keeps its direction in joint space.

When the robot reports the joint position it has applied (:meth:`IKCore.on_robot_reference`, the
FRI's commanded joint position), each command also lies within ``v_max * command_period_s`` (the
robot's guard for one period) of that position and of every command issued after it, joint by
joint, where the previous-command bound allows it: whichever of them the robot holds when it takes
the command, the step is one the guard accepts. Commands that reach the robot late (a loaded
machine, a queue) otherwise add up to several steps in one period. ``command_period_s`` is the
robot's period here.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from iiwa_common.kinematics import (
    BASE_FRAME,
    N_JOINTS,
    RobotModel,
    iiwa14_flange_model,
    quaternion_to_matrix,
)
from iiwa_common.parameters import (
    check_joint_names,
    check_parameters,
    joint_names_param,
    param,
    realtime_priority_param,
    tool_length_param,
)

from . import solvers

METHODS = ("lm", "nr", "bfgs")
# Targets further than this from the base are no poses of this robot's world (its reach is 1.3 m).
MAX_TARGET_DISTANCE_M = 10.0
RELIABILITIES = ("best_effort", "reliable")
COMMAND_TRIGGERS = ("target", "joint_state")


@dataclass(frozen=True)
class IKConfig:
    """Validated, immutable configuration of the IK node; field names are the ROS parameter names.

    Construct with keywords (``IKConfig(method='nr')``) or :meth:`replace`; an invalid value raises
    ``ValueError`` naming it. Derived: ``model`` (limits shrunk by the margin, tool length added),
    ``weights`` and ``solver`` (a :class:`solvers.IKSolver` with these options).
    """

    method: str = param(
        "lm",
        "IK solver: lm (Levenberg-Marquardt), nr (Newton-Raphson) or bfgs.",
        read_only=False,
        choices=METHODS,
    )
    position_tolerance_m: float = param(
        1e-6, "Solver convergence tolerance on position [m].", read_only=False, gt=0.0
    )
    rotation_tolerance_rad: float = param(
        1e-6, "Solver convergence tolerance on orientation [rad].", read_only=False, gt=0.0
    )
    max_iterations: int = param(50, "Solver iteration budget per target.", read_only=False, ge=1)
    weight_position: float = param(
        1.0, "Cost weight of the position error.", read_only=False, gt=0.0
    )
    weight_orientation: float = param(
        1.0, "Cost weight of the orientation error.", read_only=False, gt=0.0
    )
    weight_elbow: float = param(
        0.1,
        "Cost weight of the elbow error (used only with a fresh elbow target).",
        read_only=False,
        ge=0.0,
    )
    tool_length_m: float = tool_length_param(read_only=False)
    joint_limit_margin_rad: float = param(
        0.05,
        "Commands stay this far inside every joint limit [rad] (read-only: a change could not be "
        "met without a jump).",
        ge=0.0,
    )
    velocity_limit_scale: float = param(
        0.5,
        "Fraction (0, 1] of the joint velocity limits that commands may use.",
        read_only=False,
        gt=0.0,
        le=1.0,
    )
    command_period_s: float = param(
        0.001,
        "Command loop period [s]: longest wait for a target, and the dt cap of the rate limit.",
        read_only=False,
        ge=1e-4,
        le=0.1,
    )
    command_trigger: str = param(
        "target",
        "What a command answers: target (each new target, and every command_period_s while the "
        "arm is on its way) or joint_state (each measured joint state, once, as an FRI client "
        "answers each robot cycle: at most one command per robot period, never a burst after a "
        "stall).",
        choices=COMMAND_TRIGGERS,
    )
    stale_timeout_s: float = param(
        0.2,
        "A target (or elbow target, joint state) older than this is stale: hold the last command "
        "[s].",
        read_only=False,
        gt=0.0,
    )
    frame_id: str = param(
        BASE_FRAME, "Expected frame_id of targets; others are rejected.", read_only=False
    )
    joint_names: tuple[str, ...] = joint_names_param()
    max_future_stamp_s: float = param(
        0.1,
        "Targets stamped further than this in the future are rejected [s].",
        read_only=False,
        ge=0.0,
    )
    measurement_timeout_s: float = param(
        0.05,
        "A joint state older than this (by arrival) is not used to seed or to check divergence "
        "[s].",
        read_only=False,
        gt=0.0,
    )
    reseed_confirmations: int = param(
        3,
        "Consecutive fresh joint states that must diverge from the command before a re-seed; "
        "until then the node holds (publishes nothing).",
        read_only=False,
        ge=1,
        le=1000,
    )
    reseed_threshold_rad: float = param(
        0.05,
        "Re-seed from the measured joints when any differs by more from every command of the "
        "last follow_lag_s [rad]: the robot did not follow (stopped, or moved by something else).",
        read_only=False,
        gt=0.0,
    )
    follow_lag_s: float = param(
        0.1,
        "How far the measured joints may lag behind the commands (transport, scheduling, servo) "
        "and still count as following: they are compared with every command of this window [s].",
        read_only=False,
        gt=0.0,
        le=1.0,
    )
    qos_depth: int = param(1, "History depth of the real-time topics.", ge=1, le=10_000)
    qos_reliability: str = param(
        "best_effort",
        "Reliability of the real-time topics: best_effort or reliable.",
        choices=RELIABILITIES,
    )
    publish_forward_commands: bool = param(
        False,
        "Also publish std_msgs/Float64MultiArray for a ros2_control forward command controller.",
    )
    diagnostics_rate_hz: float = param(
        2.0, "Rate of /iiwa_ik/diagnostics [Hz], 1 to 10.", ge=1.0, le=10.0
    )
    realtime_priority: int = realtime_priority_param()

    model: RobotModel = field(init=False, repr=False, compare=False)
    weights: solvers.IKWeights = field(init=False, repr=False, compare=False)
    solver: solvers.IKSolver = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_parameters(self)
        if not self.frame_id:
            raise ValueError("frame_id must not be empty")
        check_joint_names(self.joint_names)
        try:
            model = iiwa14_flange_model(self.tool_length_m, self.joint_limit_margin_rad)
        except ValueError as err:
            raise ValueError(
                f"joint_limit_margin_rad={self.joint_limit_margin_rad!r}: {err}"
            ) from err
        object.__setattr__(self, "model", model)
        object.__setattr__(
            self,
            "weights",
            solvers.IKWeights(
                position=self.weight_position,
                orientation=self.weight_orientation,
                elbow=self.weight_elbow,
            ),
        )
        # warm-started samples either converge in a few iterations or chase an unreachable target:
        # end stalled searches early, so that the loop keeps its period
        options = solvers.IKOptions(
            max_iterations=self.max_iterations,
            position_tolerance=self.position_tolerance_m,
            rotation_tolerance=self.rotation_tolerance_rad,
            stall_window=solvers.DEFAULT_STALL_WINDOW,
        )
        # a reusable solver validates its options once, not at every solve
        object.__setattr__(
            self, "solver", solvers.IKSolver(self.method, options, self.weights, self.model)
        )

    def replace(self, **changes: Any) -> IKConfig:
        """Return a validated copy with ``changes`` applied (``ValueError`` if one is invalid)."""
        return replace(self, **changes)

    @property
    def max_step_rad(self) -> NDArray[np.float64]:
        """Largest joint step per command period [rad], (7,)."""
        return self.model.v_max * self.velocity_limit_scale * self.command_period_s


class Rejection(enum.Enum):
    """Why an input sample was rejected."""

    NON_FINITE = "non_finite"
    BAD_QUATERNION = "bad_quaternion"
    WRONG_FRAME = "wrong_frame"
    FUTURE_STAMP = "future_stamp"
    OUT_OF_WORKSPACE = "out_of_workspace"
    BAD_JOINT_STATE = "bad_joint_state"


class Status(enum.Enum):
    """State of the command step (diagnostics)."""

    WAITING_FOR_TARGET = "waiting for a target"
    WAITING_FOR_JOINT_STATE = "waiting for joint states to seed"
    MEASURED_OUTSIDE_LIMITS = "measured joints outside limits minus margin: not commanding"
    TRACKING = "tracking"
    HOLDING_STALE = "target stale: holding the last command"
    DIVERGED = "robot not at the command: holding until joint states confirm (then re-seeding)"


def validate_header(
    frame_id: str, stamp_ns: int, now_ns: int, config: IKConfig
) -> Rejection | None:
    """Return the rejection of a wrong ``frame_id`` or of a stamp ``max_future_stamp_s`` ahead.

    None if the header is acceptable.
    """
    if frame_id != config.frame_id:
        return Rejection.WRONG_FRAME
    if stamp_ns - now_ns > config.max_future_stamp_s * 1e9:
        return Rejection.FUTURE_STAMP
    return None


def validate_pose(
    position_m: NDArray[np.float64],
    quaternion_xyzw: NDArray[np.float64],
    frame_id: str,
    stamp_ns: int,
    now_ns: int,
    config: IKConfig,
) -> tuple[NDArray[np.float64] | None, Rejection | None]:
    """Check a target pose: ``(T_base_ee, None)`` if acceptable, else ``(None, rejection)``.

    Parameters
    ----------
    position_m : (3,) position of the end effector in ``frame_id`` [m].
    quaternion_xyzw : (4,) orientation, any non-zero norm (it is normalised).
    frame_id, stamp_ns : header of the sample; ``now_ns`` the node clock [ns].
    """
    position = np.asarray(position_m, dtype=np.float64)
    quaternion = np.asarray(quaternion_xyzw, dtype=np.float64)
    # cheaper than np.isfinite for 7 values
    if not all(map(math.isfinite, position.tolist() + quaternion.tolist())):
        return None, Rejection.NON_FINITE
    rejection = validate_header(frame_id, stamp_ns, now_ns, config)
    if rejection is not None:
        return None, rejection
    if math.hypot(*position.tolist()) > MAX_TARGET_DISTANCE_M:
        return None, Rejection.OUT_OF_WORKSPACE
    try:
        rotation = quaternion_to_matrix(quaternion)
    except ValueError:
        return None, Rejection.BAD_QUATERNION
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = position
    return T, None


@dataclass(frozen=True)
class Sample:
    """An accepted input: ``value`` (4x4 pose, (3,) point, (7,) joints), sender stamp, arrival."""

    value: NDArray[np.float64]
    stamp_ns: int
    received_ns: int


@dataclass
class PreparedTarget:
    """A validated target (:meth:`IKCore.prepare_target`), solved ahead of its use or not yet.

    ``goal`` is the clamped solution once :meth:`IKCore.solve_ahead` has run (None before, or if
    the solve failed); ``elbow_version`` counts the elbow targets the core had received when it
    was solved.
    """

    sample: Sample
    goal: NDArray[np.float64] | None = None
    reachable: bool = True
    elbow_version: int = -1


@dataclass(frozen=True)
class Command:
    """One joint command to publish.

    Attributes
    ----------
    q : (7,) DH joint positions [rad], inside limits minus margin.
    stamp_ns : stamp of the target it was solved for (end-to-end latency).
    solved : True if a new target was solved in this step (False: continuing toward the goal).
    rate_limited : at least one joint was limited to its velocity limit in this step.
    reachable : the last solve converged within the tolerances (False: moving to the best pose).
    reseeded : the step started from the measured joints instead of the previous command.
    """

    q: NDArray[np.float64]
    stamp_ns: int
    solved: bool
    rate_limited: bool
    reachable: bool
    reseeded: bool


class RunningStats:
    """Thread-safe window of solve times [s] and iterations since the last :meth:`reset`."""

    def __init__(self, capacity: int = 4096) -> None:
        self._times = np.zeros(capacity)
        self._iterations = np.zeros(capacity, dtype=np.int64)
        self._count = 0
        self._lock = threading.Lock()

    def add(self, solve_time_s: float, iterations: int) -> None:
        """Add one solve to the window (the oldest is overwritten when it is full)."""
        with self._lock:
            index = self._count % self._times.size
            self._times[index] = solve_time_s
            self._iterations[index] = iterations
            self._count += 1

    def summary_and_reset(self) -> dict[str, float]:
        """Return the count, median / p99 / max solve time [s] and mean / max iterations; empty."""
        with self._lock:
            n = min(self._count, self._times.size)
            times = self._times[:n].copy()
            iterations = self._iterations[:n].copy()
            count = self._count
            self._count = 0
        if n == 0:
            return {"solves": 0}
        return {
            "solves": count,
            "solve_time_median_s": float(np.median(times)),
            "solve_time_p99_s": float(np.percentile(times, 99)),
            "solve_time_max_s": float(times.max()),
            "iterations_mean": float(iterations.mean()),
            "iterations_max": int(iterations.max()),
        }


SolveFunction = Callable[
    [IKConfig, NDArray[np.float64], NDArray[np.float64], "NDArray[np.float64] | None"],
    solvers.IKResult,
]


def solve_with_config(
    config: IKConfig,
    T_target: NDArray[np.float64],
    q_seed: NDArray[np.float64],
    elbow: NDArray[np.float64] | None,
) -> solvers.IKResult:
    """Default solve of :class:`IKCore`: ``config.solver`` (method, tolerances, weights, model)."""
    return config.solver.solve(T_target, q_seed, elbow)


def _joint_vector(q: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
    """``q`` as 7 finite float64 joint values, or None if it is not that."""
    if q is None:
        return None
    q = np.asarray(q, dtype=np.float64)
    return q if q.shape == (N_JOINTS,) and bool(np.all(np.isfinite(q))) else None


class CommandWindow:
    """The commands of a recent time window: a robot that follows late is at one of them.

    ``add`` keeps at most ``capacity`` commands (the oldest go first); ``follows`` looks at those
    issued at or after a time, and always at the newest.
    """

    def __init__(self, capacity: int = 2048) -> None:
        self._q = np.empty((capacity, N_JOINTS))
        self._ns = np.empty(capacity, dtype=np.int64)
        self._size = 0
        self._next = 0

    def clear(self) -> None:
        """Forget every command."""
        self._size = self._next = 0

    def add(self, q: NDArray[np.float64], now_ns: int) -> None:
        """Keep command ``q`` issued at ``now_ns``."""
        self._q[self._next] = q
        self._ns[self._next] = now_ns
        self._next = (self._next + 1) % len(self._ns)
        self._size = min(self._size + 1, len(self._ns))

    def follows(self, q: NDArray[np.float64], since_ns: int, tolerance: float) -> bool:
        """Whether ``q`` is within ``tolerance`` [rad] (every joint) of one kept command.

        The commands looked at are the newest and those issued from ``since_ns`` on; True with no
        command kept.
        """
        if self._size == 0:
            return True
        # the common case, at 1 kHz: the robot is at the newest command, no window search
        if self._near(self._next - 1, q, tolerance):
            return True
        recent = self._ns[: self._size] >= since_ns
        kept = self._q[: self._size][recent]
        return bool(np.any(np.all(np.abs(kept - q) <= tolerance, axis=1)))

    def issued_after(
        self, q: NDArray[np.float64], since_ns: int, tolerance: float = 1e-9
    ) -> NDArray[np.float64]:
        """Return the commands issued after the newest one within ``tolerance`` of ``q``.

        Oldest first, shape (n, 7); if none issued from ``since_ns`` on is, all of those.
        """
        newer = 0  # commands newer than the match, counted from the newest
        while newer < self._size:
            index = self._next - 1 - newer
            if self._ns[index % len(self._ns)] < since_ns or self._near(index, q, tolerance):
                break
            newer += 1
        return self._q[(self._next - newer + np.arange(newer)) % len(self._ns)]

    def _near(self, index: int, q: NDArray[np.float64], tolerance: float) -> bool:
        """Whether kept command ``index`` (mod capacity) is within ``tolerance`` of ``q``."""
        # plain floats: for 7 values faster than a numpy reduction, and this runs every sample
        return max(map(abs, (self._q[index % len(self._ns)] - q).tolist())) <= tolerance


class IKCore:
    """Warm-started, rate-limited IK from the newest target to a safe joint command.

    Single writer: ``on_*`` and :meth:`step` are called from one thread (the node's command loop);
    :attr:`config` may be swapped from another thread at any time (one atomic reference
    assignment; each step reads it once). ``counters`` and :meth:`diagnostics` are safe to read
    from any thread.

    Parameters
    ----------
    config : IKConfig
    solve : ``solve(config, T_target, q_seed, elbow) -> IKResult``; :func:`solve_with_config` by
        default (injectable, e.g. to test that solver exceptions are contained).
    """

    def __init__(self, config: IKConfig, solve: SolveFunction = solve_with_config) -> None:
        self.config = config
        self._solve = solve
        self.counters: Counter[str] = Counter()
        self.solve_stats = RunningStats()
        self.status = Status.WAITING_FOR_TARGET
        self.last_error = ""
        self._target: Sample | None = None
        self._elbow: Sample | None = None
        self._measured: Sample | None = None
        self._robot_reference: Sample | None = None  # the joint position the robot last applied
        self._new_target = False
        self._q_command: NDArray[np.float64] | None = None
        self._command_ns = 0
        # the goal of the current target (clamped solution)
        self._q_goal: NDArray[np.float64] | None = None
        # the newest solution (clamped): the next seed
        self._last_solution: NDArray[np.float64] | None = None
        # the current target's solution, made before its use
        self._solved_ahead: PreparedTarget | None = None
        self._elbow_version = 0
        self._reachable = True
        self._divergent_samples = 0
        self._resume_from_measurement = False  # after a hold, start again from where the robot is
        # the commands of the last follow_lag_s (newest last): a lagging robot is at one of them
        self._recent_commands = CommandWindow()

    # ---------------------------------------------------------------- inputs
    def prepare_target(
        self,
        position_m: NDArray[np.float64],
        quaternion_xyzw: NDArray[np.float64],
        frame_id: str,
        stamp_ns: int,
        now_ns: int,
        clock_ns: int | None = None,
    ) -> PreparedTarget | Rejection:
        """Validate a desired end-effector pose: prepared for :meth:`use_target`, or the rejection.

        ``now_ns`` is the arrival time on the core's monotonic clock (staleness, rate limit);
        ``clock_ns`` the node clock the stamps are compared with (default ``now_ns``). A node that
        answers robot cycles validates a target for a later cycle when it arrives (and may solve it
        ahead, :meth:`solve_ahead`) and uses it when that cycle comes.
        """
        self.counters["targets_received"] += 1
        T, rejection = validate_pose(
            position_m,
            quaternion_xyzw,
            frame_id,
            stamp_ns,
            now_ns if clock_ns is None else clock_ns,
            self.config,
        )
        if rejection is not None:
            return self._reject("target", rejection)
        return PreparedTarget(Sample(T, int(stamp_ns), int(now_ns)))

    def solve_ahead(self, prepared: PreparedTarget, now_ns: int) -> None:
        """Solve a prepared target now, warm-started from the newest solution.

        The step that uses it then does not solve. With nothing to start from yet (no solution, no
        command), or if the solve fails, the step solves.
        """
        if prepared.goal is not None:
            return
        seed = self._last_solution if self._last_solution is not None else self._q_command
        if seed is None:
            return
        config = self.config
        elbow = self._fresh_elbow(config, now_ns)
        solution = self._solve_pose(prepared.sample.value, seed, elbow, config)
        if solution is not None:
            prepared.goal, prepared.reachable = solution
            prepared.elbow_version = self._elbow_version

    def use_target(self, prepared: PreparedTarget) -> None:
        """Make a prepared target the newest target; the next :meth:`step` moves toward it.

        It uses the solution made ahead, unless the elbow target changed since.
        """
        self._target = prepared.sample
        if prepared.goal is not None and prepared.elbow_version == self._elbow_version:
            self._solved_ahead, self._new_target = prepared, False
        else:
            self._solved_ahead, self._new_target = None, True

    def on_elbow_target(
        self,
        point_m: NDArray[np.float64],
        frame_id: str,
        stamp_ns: int,
        now_ns: int,
        clock_ns: int | None = None,
    ) -> Rejection | None:
        """Validate and keep a desired elbow point [m, base frame]; returns a rejection or None."""
        self.counters["elbow_targets_received"] += 1
        point = np.asarray(point_m, dtype=np.float64)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            return self._reject("elbow_target", Rejection.NON_FINITE)
        rejection = validate_header(
            frame_id, stamp_ns, now_ns if clock_ns is None else clock_ns, self.config
        )
        if rejection is not None:
            return self._reject("elbow_target", rejection)
        if math.hypot(*point.tolist()) > MAX_TARGET_DISTANCE_M:
            return self._reject("elbow_target", Rejection.OUT_OF_WORKSPACE)
        self._elbow = Sample(point, int(stamp_ns), int(now_ns))
        self._elbow_version += 1  # targets solved ahead with the previous elbow are solved again
        self._new_target = self._target is not None  # re-solve the current target for it
        self._solved_ahead = None
        return None

    def on_measurement(
        self, q_measured: NDArray[np.float64] | None, now_ns: int
    ) -> Rejection | None:
        """Keep the measured DH joint positions [rad] (None: the message could not be parsed).

        Each sample also updates the divergence count: consecutive samples that differ by more
        than ``reseed_threshold_rad`` from every command of the last ``follow_lag_s`` (a robot
        that follows late is at one of them).
        """
        q = _joint_vector(q_measured)
        if q is None:
            return self._reject("joint_state", Rejection.BAD_JOINT_STATE)
        self._measured = Sample(q, 0, int(now_ns))
        config = self.config
        diverged = self._q_command is not None and not self._recent_commands.follows(
            q, now_ns - int(config.follow_lag_s * 1e9), config.reseed_threshold_rad
        )
        self._divergent_samples = self._divergent_samples + 1 if diverged else 0
        return None

    def on_robot_reference(self, q_applied: NDArray[np.float64] | None, now_ns: int) -> None:
        """Keep the DH joint position [rad] the robot reports it has applied.

        That is the robot's commanded joint position; None or malformed: ignored (the step is then
        bounded against the previous command only).
        """
        q = _joint_vector(q_applied)
        if q is not None:
            self._robot_reference = Sample(q, 0, int(now_ns))

    def _within_robot_guard(
        self,
        q: NDArray[np.float64],
        max_step: NDArray[np.float64],
        config: IKConfig,
        now_ns: int,
    ) -> NDArray[np.float64]:
        """Move ``q`` within one period's guard step of what the robot may hold (module notes).

        That is the robot's reported position and every command issued after it; the result stays
        within ``max_step`` of the previous command.
        """
        reference = self._robot_reference
        timeout_ns = config.measurement_timeout_s * 1e9
        if reference is None or now_ns - reference.received_ns > timeout_ns:
            return q
        pending = self._recent_commands.issued_after(
            reference.value, now_ns - int(config.follow_lag_s * 1e9)
        )
        held = np.vstack((reference.value, pending))  # what the robot may hold when it takes q
        highest, lowest = held.max(axis=0), held.min(axis=0)
        reach = config.model.v_max * config.command_period_s
        middle = 0.5 * (highest + lowest)
        # where they span more than two reaches no command is within reach of all: the middle
        low, high = np.minimum(highest - reach, middle), np.maximum(lowest + reach, middle)
        bounded = np.clip(q, low, high)
        if float(np.max(np.abs(bounded - q))) > 1e-12:  # more than the round-off at the reach
            self.counters["robot_guard_limited_steps"] += 1
        previous = self._q_command
        return np.clip(bounded, previous - max_step, previous + max_step)

    def _reject(self, kind: str, rejection: Rejection) -> Rejection:
        self.counters[f"{kind}_rejected_{rejection.value}"] += 1
        self.counters["inputs_rejected"] += 1
        return rejection

    # ---------------------------------------------------------------- command step
    def step(self, now_ns: int, clock: Callable[[], int] | None = None) -> Command | None:
        """Return the next command at ``now_ns`` [ns, monotonic], or None if nothing is to be sent.

        Solves the newest target if one arrived since the last step (warm-started from the
        previous solution), clamps the solution into limits minus margin and moves the command
        toward it by at most ``v_max * scale * min(dt, command_period_s)`` per joint, ``dt`` being
        the time since the last command (read from ``clock`` after the solve, if given). Without a
        new target it keeps moving toward the last goal while the target is fresh; a stale target
        holds the last command (returns None).

        The command starts from the measured joints (a re-seed) for the first command, after a
        stale hold, and when ``reseed_confirmations`` consecutive fresh joint states differ from
        the command by more than ``reseed_threshold_rad``; while fewer have, it holds. A re-seed
        bounds the step relative to the measured position instead of the previous command, and
        solves the target again warm-started from the measured joints.
        """
        config = self.config  # read once: a parameter change swaps it between steps
        model = config.model
        target = self._target
        if target is None:
            self.status = Status.WAITING_FOR_TARGET
            return None
        if now_ns - target.received_ns > config.stale_timeout_s * 1e9:
            if self.status is not Status.HOLDING_STALE:
                self.counters["stale_holds"] += 1
            self.status = Status.HOLDING_STALE
            self._new_target = False
            self._solved_ahead = None
            self._resume_from_measurement = True
            return None

        measured = self._measured
        measured_fresh = (
            measured is not None
            and now_ns - measured.received_ns <= config.measurement_timeout_s * 1e9
        )
        diverged = measured_fresh and self._divergent_samples > 0
        if (
            diverged
            and self._divergent_samples < config.reseed_confirmations
            and self._q_command is not None
        ):
            # one odd sample must not move the command: hold until the next ones confirm it
            if self.status is not Status.DIVERGED:
                self.counters["divergence_holds"] += 1
            self.status = Status.DIVERGED
            return None
        reseeded = False
        if self._q_command is None or self._resume_from_measurement or diverged:
            # Start from where the robot is: the first command, after a hold, or it did not follow.
            if not measured_fresh:
                self.status = Status.WAITING_FOR_JOINT_STATE
                return None
            if not model.within_limits(measured.value, slack=1e-9):
                # Any command would jump relative to the robot: refuse until it is moved inside.
                if self.status is not Status.MEASURED_OUTSIDE_LIMITS:
                    self.counters["measured_outside_limits"] += 1
                self.status = Status.MEASURED_OUTSIDE_LIMITS
                return None
            if self._q_command is not None:
                self.counters["reseeds"] += 1
            reseeded = True
            self._resume_from_measurement = False
            self._divergent_samples = 0
            self._q_command = np.clip(measured.value, model.q_min, model.q_max)
            self._command_ns = now_ns - int(config.command_period_s * 1e9)
            self._recent_commands.clear()
            # Solve the target again from where the robot is: a solution warm-started from the
            # abandoned command may lie elsewhere in the null space, and the command would drift
            # off a robot that stands at the target until it re-seeds again (a cycle).
            self._last_solution = self._q_command.copy()
            self._new_target, self._solved_ahead = True, None

        solved = False
        if self._new_target:
            self._new_target = False
            solved = self._solve_target(target, config, now_ns)
        elif self._solved_ahead is not None:
            self._q_goal, self._reachable = self._solved_ahead.goal, self._solved_ahead.reachable
            self._solved_ahead = None
            solved = True
            self.counters["steps_solved_ahead"] += 1
        if self._q_goal is None:
            return None  # no usable solution yet (first solve failed)
        if not solved and not reseeded and np.array_equal(self._q_goal, self._q_command):
            return None  # at the goal and nothing new: the driver holds the last command

        # Rate limit toward the goal; dt capped at the period so a stalled loop cannot jump, and
        # read after the solve so that a long solve does not shorten the time to the next command.
        if clock is not None:
            now_ns = max(now_ns, clock())
        dt_s = min(max(now_ns - self._command_ns, 0) * 1e-9, config.command_period_s)
        max_step = model.v_max * (config.velocity_limit_scale * dt_s)
        wanted = self._q_goal - self._q_command
        # Scale the whole step by the most limited joint: the arm keeps its direction in joint
        # space (clipping joint by joint would bend the path: leave the pose in an elbow swing).
        if dt_s > 0.0:  # then every max_step > 0 (v_max > 0, scale > 0)
            ratio = float(np.max(np.abs(wanted) / max_step))
        else:  # no time has passed: no joint may move
            ratio = math.inf if wanted.any() else 0.0
        rate_limited = ratio > 1.0
        # Land exactly on the goal when within reach (a + (b - a) need not equal b in floats).
        q = self._q_command + wanted / ratio if rate_limited else self._q_goal.copy()
        q = self._within_robot_guard(q, max_step, config, now_ns)
        # The clip is a safety net: command and goal both lie inside, so the segment does too.
        q = np.clip(q, model.q_min, model.q_max)
        self._q_command = q
        self._command_ns = now_ns
        self._recent_commands.add(q, now_ns)
        self.status = Status.TRACKING
        self.counters["commands"] += 1
        if rate_limited:
            self.counters["rate_limited_steps"] += 1
        return Command(q.copy(), target.stamp_ns, solved, rate_limited, self._reachable, reseeded)

    def _solve_target(self, target: Sample, config: IKConfig, now_ns: int) -> bool:
        """Solve ``target`` warm-started; sets the goal. False if the solver failed outright."""
        seed = self._last_solution if self._last_solution is not None else self._q_command
        solution = self._solve_pose(target.value, seed, self._fresh_elbow(config, now_ns), config)
        if solution is None:
            return False
        self._q_goal, self._reachable = solution
        return True

    def _fresh_elbow(self, config: IKConfig, now_ns: int) -> Sample | None:
        elbow = self._elbow
        return (
            elbow
            if elbow is not None and now_ns - elbow.received_ns <= config.stale_timeout_s * 1e9
            else None
        )

    def _solve_pose(
        self,
        T_target: NDArray[np.float64],
        seed: NDArray[np.float64],
        elbow: Sample | None,
        config: IKConfig,
    ) -> tuple[NDArray[np.float64], bool] | None:
        """Solve once, warm-started: ``(clamped solution, converged)``; it becomes the next seed.

        None if the solver failed outright (counted, the error kept).
        """
        started = time.perf_counter()
        try:
            result = self._solve(config, T_target, seed, None if elbow is None else elbow.value)
            q = np.asarray(result.q, dtype=np.float64)
            if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
                raise ValueError(f"solver returned a non-finite or misshaped q: {q!r}")
        except Exception as err:  # noqa: BLE001 - any solver failure must not stop the command loop
            self.counters["solver_errors"] += 1
            self.last_error = f"{type(err).__name__}: {err}"
            return None
        self.solve_stats.add(time.perf_counter() - started, int(result.iterations))
        self.counters["solves"] += 1
        if not result.success:
            # moving to the best reachable pose: rate limiting prevents a jump
            self.counters["solve_failures"] += 1
            self.last_error = f"not converged: {result.reason}"
        goal = np.clip(q, config.model.q_min, config.model.q_max)
        if not np.array_equal(goal, q):
            self.counters["goals_clamped"] += 1
        self._last_solution = goal
        return goal, bool(result.success)

    def repeat_last_command(self) -> Command | None:
        """Return the last command again (same position, stamp) if tracking or holding, else None.

        Holding means holding a stale target. The answer of a node that must answer every robot
        cycle (command_trigger joint_state) when nothing moved: a robot driven FRI style stops on
        its command timeout when a cycle goes unanswered, so a stale target holds the robot by
        repeating the last command (it ends no
        trial); when a fresh target comes, the command starts again from the measured joints.
        """
        if (
            self.status not in (Status.TRACKING, Status.HOLDING_STALE)
            or self._q_command is None
            or self._target is None
        ):
            return None
        self.counters["repeated_commands"] += 1
        return Command(
            self._q_command.copy(), self._target.stamp_ns, False, False, self._reachable, False
        )

    # ---------------------------------------------------------------- diagnostics
    @property
    def q_command(self) -> NDArray[np.float64] | None:
        """The last command (DH, rad), None before the first."""
        return None if self._q_command is None else self._q_command.copy()

    def diagnostics(self) -> tuple[str, str, dict[str, float | int | str]]:
        """``(level, message, values)`` for a diagnostics report; level is 'OK', 'WARN' or 'ERROR'.

        Values are the cumulative counters plus the solve-time window since the previous call.
        """
        values: dict[str, float | int | str] = dict(sorted(self.counters.items()))
        values.update(self.solve_stats.summary_and_reset())
        values["status"] = self.status.value
        values["method"] = self.config.method
        values["reachable"] = str(self._reachable)
        if self.last_error:
            values["last_error"] = self.last_error
        if self.status is Status.MEASURED_OUTSIDE_LIMITS:
            level = "ERROR"
        elif (
            self.status in (Status.WAITING_FOR_JOINT_STATE, Status.HOLDING_STALE)
            or not self._reachable
            or self.counters["solver_errors"]
        ):
            level = "WARN"
        else:
            level = "OK"
        return level, self.status.value, values
