"""FRI-like session of the simulated iiwa: session states, connection quality, command guard.

No rclpy. Names follow KUKA's Fast Robot Interface (``ESessionState``, ``EConnectionQuality``).
One :meth:`FriSession.cycle` per period decides the servo reference from the newest command.

Transitions
-----------
From each state, on an event, to the next state (unchanged if none is named), and the effect:

IDLE
    ``open(q_measured)`` -> MONITORING_WAIT; the reference is the measured position (hold).
MONITORING_WAIT
    ``cycle``, ``MONITORING_WAIT_PERIODS`` periods since open and quality >= GOOD ->
    MONITORING_READY.
MONITORING_READY
    ``request_commanding()`` (service ``/iiwa/start_commanding`` or ``auto_start``) ->
    COMMANDING_WAIT; returns (True, message).
COMMANDING_WAIT
    ``cycle`` with a finite command inside the limits and within ``start_tolerance_rad`` of the
    measured position (every joint) -> COMMANDING_ACTIVE; the command is applied and the idle
    count reset. ``cycle`` with any other command: ignored, counted (``start_rejections``).
COMMANDING_ACTIVE
    ``cycle`` with a valid command: applied. Safety stops -> MONITORING_READY, by reason:

    * ``non_finite``: the command is not 7 finite values;
    * ``joint_limit``: the command is outside the joint limits;
    * ``jump``: the command is further than ``max_command_deviation_rad`` from the measured
      position (any joint);
    * ``velocity_limit``: ``|command - previous reference| > v_max * elapsed`` (any joint;
      elapsed = time since the previous applied command);
    * ``command_timeout``: no command for ``command_timeout_periods`` periods (and, with a
      clock, for that long).

    With ``FriConfig.motion_checks`` False only the first two checks run: the client guards the
    motion itself (the lbr_stack profile, :mod:`.lbr_stack`), and answers every period.
COMMANDING_WAIT, COMMANDING_ACTIVE
    ``cycle`` with ``client_stop=(reason, detail)``: the client's own command guard refused to
    send (lbr_fri_ros2_stack's, on its command and the measured joints) -> MONITORING_READY, a
    safety stop with that reason (``joint_limit``, ``measured_velocity_limit``:
    :class:`.lbr_stack.GuardReason`) and detail.
    ``request_commanding()``: unchanged; returns (True, "already commanding").
IDLE, MONITORING_WAIT
    ``request_commanding()``: unchanged; returns (False, reason).
any state
    ``close()`` -> IDLE; the reference is the measured position.

A safety stop holds the measured position at the stop (the reference jumps to it, the servo
brakes), counts ``safety_stops`` and reports ``last_stop_reason``; commands are then ignored until
a restart request, which goes through COMMANDING_WAIT. There the session waits for a command close
to where the robot is, so a commanding client must first re-seed from the measured joints: an IK
node restarts without a jump. The checks of a command run in the order of the list above (the
first failing one is the reason). Commands in other states are ignored and counted.

Connection quality is the share of "good" periods over the last ``QUALITY_WINDOW_PERIODS``: a
period is good if the loop ran on time and, while COMMANDING_ACTIVE, a new command arrived in it
(KUKA's quality measures the client's timing the same way). EXCELLENT >= 0.98, GOOD >= 0.9,
FAIR >= 0.7, else POOR. Apart from the MONITORING_WAIT -> MONITORING_READY condition it is
informational: a client that sends only when the command changes shows a low quality but is not
stopped before the timeout.

Joint angles in any one convention (the limits are symmetric); the simulator uses DH.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from iiwa_common.kinematics import IIWA14, N_JOINTS, RobotModel

MONITORING_WAIT_PERIODS = 10
QUALITY_WINDOW_PERIODS = 100
#: Relative slack of the velocity check, for round-off only.
_VELOCITY_SLACK = 1e-9


@numba.njit(cache=True)
def _guard_kernel(q_command, q_measured, reference, q_min, q_max, v_max, elapsed_s, max_deviation):
    """Return the index into ``_GUARD_REASONS`` of the first failing check, -1 if none fails."""
    n = q_command.shape[0]
    for i in range(n):
        if not math.isfinite(q_command[i]):
            return 0
    for i in range(n):
        if q_command[i] < q_min[i] or q_command[i] > q_max[i]:
            return 1
    for i in range(n):
        if abs(q_command[i] - q_measured[i]) > max_deviation:
            return 2
    for i in range(n):
        if abs(q_command[i] - reference[i]) > v_max[i] * elapsed_s:
            return 3
    return -1


class SessionState(enum.Enum):
    """FRI session states (KUKA's ``ESessionState``)."""

    IDLE = 0
    MONITORING_WAIT = 1
    MONITORING_READY = 2
    COMMANDING_WAIT = 3
    COMMANDING_ACTIVE = 4


class ConnectionQuality(enum.Enum):
    """FRI connection quality (KUKA's ``EConnectionQuality``)."""

    POOR = 0
    FAIR = 1
    GOOD = 2
    EXCELLENT = 3


_QUALITY_THRESHOLDS = (
    (0.98, ConnectionQuality.EXCELLENT),
    (0.9, ConnectionQuality.GOOD),
    (0.7, ConnectionQuality.FAIR),
)


class StopReason(enum.Enum):
    """Why the session left COMMANDING_ACTIVE."""

    NON_FINITE = "non_finite"
    JOINT_LIMIT = "joint_limit"
    JUMP = "jump"
    VELOCITY_LIMIT = "velocity_limit"
    COMMAND_TIMEOUT = "command_timeout"


_GUARD_REASONS = (
    StopReason.NON_FINITE,
    StopReason.JOINT_LIMIT,
    StopReason.JUMP,
    StopReason.VELOCITY_LIMIT,
)


@dataclass(frozen=True)
class FriConfig:
    """Limits of the command guard.

    Attributes
    ----------
    period_s : FRI period [s].
    command_timeout_periods : periods without a command after which commanding stops (>= 1).
    start_tolerance_rad : in COMMANDING_WAIT, the first command must be this close [rad] to the
        measured joints.
    max_command_deviation_rad : in COMMANDING_ACTIVE, a command this far [rad] from the measured
        joints is a jump.
    model : joint and velocity limits.
    motion_checks : False: no ``jump``, ``velocity_limit`` or ``command_timeout`` checks (a
        client that guards the motion itself and answers every period: the lbr_stack profile).
    """

    period_s: float = 0.002
    command_timeout_periods: int = 100
    start_tolerance_rad: float = 0.05
    max_command_deviation_rad: float = 0.2
    model: RobotModel = IIWA14
    motion_checks: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ValueError(f"period_s={self.period_s!r} must be > 0")
        if not (
            isinstance(self.command_timeout_periods, int) and self.command_timeout_periods >= 1
        ):
            raise ValueError(
                f"command_timeout_periods={self.command_timeout_periods!r} must be an integer >= 1"
            )
        for name in ("start_tolerance_rad", "max_command_deviation_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}={value!r} must be a finite number > 0")


class Transition(NamedTuple):
    """One change of session state, at period ``period_index``; ``reason`` '' unless a stop."""

    period_index: int
    from_state: SessionState
    to_state: SessionState
    reason: str


class FriSession:
    """The session and command guard; one :meth:`cycle` per period, single-threaded (lock outside).

    Attributes
    ----------
    state, quality : the session state and the connection quality.
    safety_stops, last_stop_reason, last_stop_detail : how many safety stops, the reason of the
        last one and what its command did.
    counters : commands applied and ignored, start rejections, late periods.
    version : incremented on every change of state or quality, so a publisher can send on change.
    history, transitions : the recent transitions and how many there were in all.

    All are read-only to callers.
    """

    def __init__(self, config: FriConfig = FriConfig()) -> None:
        self.config = config
        self.state = SessionState.IDLE
        self.quality = ConnectionQuality.POOR
        self.safety_stops = 0
        self.last_stop_reason = ""
        self.last_stop_detail = ""  # e.g. the joint and step of a velocity_limit stop
        self.version = 0
        self.history: deque[Transition] = deque(maxlen=100)
        self.transitions = 0
        self.counters = {
            "commands_applied": 0,
            "commands_ignored": 0,
            "start_rejections": 0,
            "late_periods": 0,
        }
        self.period_index = 0
        self._reference = np.zeros(N_JOINTS)
        self._periods_in_state = 0
        self._idle_periods = 0
        self._elapsed_since_applied_s = 0.0
        self._good: deque[bool] = deque(maxlen=QUALITY_WINDOW_PERIODS)
        self._good_count = 0  # running sum of _good

    @property
    def commanding(self) -> bool:
        """True in COMMANDING_ACTIVE: commands move the robot."""
        return self.state is SessionState.COMMANDING_ACTIVE

    @property
    def reference(self) -> NDArray[np.float64]:
        """The servo reference in force (a copy)."""
        return self._reference.copy()

    def _go(self, state: SessionState, reason: str = "") -> None:
        self.history.append(Transition(self.period_index, self.state, state, reason))
        self.transitions += 1
        self.state = state
        self._periods_in_state = 0
        self.version += 1

    def open(self, q_measured: NDArray[np.float64]) -> None:
        """Open the session: IDLE -> MONITORING_WAIT, holding ``q_measured``.

        Raises
        ------
        RuntimeError
            If the session is not IDLE.
        """
        if self.state is not SessionState.IDLE:
            raise RuntimeError(f"open() in {self.state.name}: the session is already open")
        self._reference = np.array(q_measured, dtype=np.float64)
        self._go(SessionState.MONITORING_WAIT)

    def close(self, q_measured: NDArray[np.float64]) -> None:
        """Close the session: any state -> IDLE, holding ``q_measured``."""
        self._reference = np.array(q_measured, dtype=np.float64)
        if self.state is not SessionState.IDLE:
            self._go(SessionState.IDLE)

    def request_commanding(self) -> tuple[bool, str]:
        """(Re)start commanding: MONITORING_READY -> COMMANDING_WAIT; return (success, message)."""
        if self.state in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE):
            return True, f"already commanding ({self.state.name})"
        if self.state is not SessionState.MONITORING_READY:
            return (
                False,
                f"cannot start commanding in {self.state.name}: "
                "the session is not MONITORING_READY",
            )
        self._go(SessionState.COMMANDING_WAIT)
        return True, (
            "COMMANDING_WAIT: waiting for a command within "
            f"{self.config.start_tolerance_rad:g} rad of the measured joints"
        )

    def _stop_detail(
        self,
        reason: StopReason,
        command: NDArray[np.float64],
        q_measured: NDArray[np.float64],
        elapsed_s: float,
    ) -> str:
        """Describe what the stopping command did, for the report (a stop is rare: plain numpy)."""
        if reason is StopReason.VELOCITY_LIMIT:
            ratio = np.abs(command - self._reference) / (self.config.model.v_max * elapsed_s)
            joint = int(np.argmax(ratio))
            step = abs(command[joint] - self._reference[joint])
            return (
                f"joint {joint + 1}: {step:.4f} rad in {elapsed_s * 1e3:.2f} ms "
                f"({ratio[joint]:.2f} x v_max)"
            )
        if reason is StopReason.JUMP:
            deviation = np.abs(command - np.asarray(q_measured))
            joint = int(np.argmax(deviation))
            return f"joint {joint + 1}: {float(deviation.max()):.4f} rad from the measured joints"
        if reason is StopReason.JOINT_LIMIT:
            model = self.config.model
            joint = int(np.argmax((command < model.q_min) | (command > model.q_max)))
            return (
                f"joint {joint + 1}: {command[joint]:.4f} rad outside "
                f"[{model.q_min[joint]:.4f}, {model.q_max[joint]:.4f}]"
            )
        if reason is StopReason.NON_FINITE and command.shape == (N_JOINTS,):
            joint = int(np.argmin(np.isfinite(command)))
            return f"joint {joint + 1}: {command[joint]}"
        return ""

    def _stop(self, reason: str, q_measured: NDArray[np.float64]) -> None:
        self._reference = np.array(q_measured, dtype=np.float64)
        self.safety_stops += 1
        self.last_stop_reason = reason
        self._go(SessionState.MONITORING_READY, reason)

    def check_command(
        self, q_command: NDArray[np.float64], q_measured: NDArray[np.float64], elapsed_s: float
    ) -> StopReason | None:
        """Return the first guard check ``q_command`` fails in COMMANDING_ACTIVE (None: none)."""
        if q_command.shape != (N_JOINTS,):
            return StopReason.NON_FINITE
        config = self.config
        model = config.model
        code = _guard_kernel(
            q_command,
            np.asarray(q_measured, dtype=np.float64),
            self._reference,
            model.q_min,
            model.q_max,
            model.v_max,
            elapsed_s * (1.0 + _VELOCITY_SLACK) if config.motion_checks else math.inf,
            config.max_command_deviation_rad if config.motion_checks else math.inf,
        )
        return None if code < 0 else _GUARD_REASONS[code]

    def cycle(
        self,
        q_command: NDArray[np.float64] | None,
        q_measured: NDArray[np.float64],
        on_time: bool = True,
        elapsed_s: float | None = None,
        client_stop: tuple[str, str] | None = None,
    ) -> NDArray[np.float64]:
        """One period: take the newest command (None if none arrived), return the servo reference.

        Parameters
        ----------
        q_command : (7,) joint command of this period, or None.
        q_measured : (7,) measured joints at the start of the period.
        on_time : False if the loop ran late this period (lowers the quality).
        elapsed_s : time since the previous applied command if known from a clock; the velocity
            check uses the larger of it and the periods counted here.
        client_stop : ``(reason, detail)`` if the client's own guard refused to send a command
            this period: in COMMANDING_WAIT or COMMANDING_ACTIVE a safety stop for that reason
            (``last_stop_reason``).
        """
        self.period_index += 1
        self._periods_in_state += 1
        self._elapsed_since_applied_s += self.config.period_s
        command = None if q_command is None else np.asarray(q_command, dtype=np.float64)
        state = self.state
        commanding = state in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
        if client_stop is not None and commanding:
            self.last_stop_detail = client_stop[1]
            self._stop(client_stop[0], q_measured)
        elif state is SessionState.COMMANDING_ACTIVE:
            if command is not None:
                elapsed = (
                    self._elapsed_since_applied_s
                    if elapsed_s is None
                    else max(elapsed_s, self._elapsed_since_applied_s)
                )
                reason = self.check_command(command, q_measured, elapsed)
                if reason is None:
                    self._apply(command)
                else:
                    self.last_stop_detail = self._stop_detail(reason, command, q_measured, elapsed)
                    self._stop(reason.value, q_measured)
            elif self.config.motion_checks:  # else the client answers every period
                self._idle_periods += 1
                # Counted periods and, when the caller knows it, the time on its clock: a loop that
                # runs late periods back to back (after a stall of its own) finds no new command in
                # them, which is not the client's silence.
                silent_s = (
                    self._idle_periods * self.config.period_s if elapsed_s is None else elapsed_s
                )
                if (
                    self._idle_periods >= self.config.command_timeout_periods
                    and silent_s >= self.config.command_timeout_periods * self.config.period_s
                ):
                    self._stop(StopReason.COMMAND_TIMEOUT.value, q_measured)
        elif state is SessionState.COMMANDING_WAIT and command is not None:
            if (
                command.shape == (N_JOINTS,)
                and np.all(np.isfinite(command))
                and self.config.model.within_limits(command)
                and float(np.max(np.abs(command - q_measured))) <= self.config.start_tolerance_rad
            ):
                self._go(SessionState.COMMANDING_ACTIVE)
                self._apply(command)
            else:
                self.counters["start_rejections"] += 1
        elif command is not None:
            self.counters["commands_ignored"] += 1
        if not on_time:
            self.counters["late_periods"] += 1
        good = on_time and (command is not None or state is not SessionState.COMMANDING_ACTIVE)
        if len(self._good) == QUALITY_WINDOW_PERIODS:
            self._good_count -= self._good[0]
        self._good.append(good)
        self._good_count += good
        self._update_quality()
        if (
            self.state is SessionState.MONITORING_WAIT
            and self._periods_in_state >= MONITORING_WAIT_PERIODS
            and self.quality.value >= ConnectionQuality.GOOD.value
        ):
            self._go(SessionState.MONITORING_READY)
        return self._reference

    def _apply(self, command: NDArray[np.float64]) -> None:
        self._reference = command.copy()
        self._idle_periods = 0
        self._elapsed_since_applied_s = 0.0
        self.counters["commands_applied"] += 1

    def _update_quality(self) -> None:
        share = self._good_count / len(self._good)
        quality = next(
            (q for threshold, q in _QUALITY_THRESHOLDS if share >= threshold),
            ConnectionQuality.POOR,
        )
        if quality is not self.quality:
            self.quality = quality
            self.version += 1

    def status(self) -> dict[str, str]:
        """Return the contract's values of ``/iiwa/fri_state`` (strings)."""
        return {
            "session_state": self.state.name,
            "connection_quality": self.quality.name,
            "commanding": "true" if self.commanding else "false",
            "safety_stops": str(self.safety_stops),
            "last_stop_reason": self.last_stop_reason,
            "last_stop_detail": self.last_stop_detail,
            "period_s": f"{self.config.period_s:g}",
        }
