"""Band-limited stochastic 3-D displacement for endpoint-impedance measurement (rclpy-free).

:func:`perturbation_signal` makes the offsets; :class:`PerturbationSchedule` says, for the
node's cyclic loop, which sample (or which phase: pre-roll, perturbation, hold, done) belongs to
an elapsed time.

Signal
------
Gaussian white noise per axis, low-passed with a zero-phase FFT brick wall: the rFFT bins above
``cutoff_hz`` and the DC bin are zeroed, then the inverse FFT. Why a brick wall rather than
``sosfiltfilt`` of a Butterworth: the excitation is flat in expectation right up to the cutoff and
nothing is spent above it (where the robot cannot follow and the fit gains nothing); a Butterworth
run forwards and backwards is -6 dB at its cutoff and needs order >= 4 to be 20 dB down an octave
above. The zeroed DC bin makes each axis zero-mean: the arm is perturbed about the nominal pose,
not shifted. A raised-cosine fade of ``fade_s`` at both ends then starts and ends the signal at
exactly zero with zero slope (no step to the robot).

Scaling: with ``peak_m = 0`` (default) each perturbed axis is scaled so that its RMS over the
full-amplitude part (between the fades) is exactly ``rms_m``; with ``peak_m > 0`` so that its
largest ``|offset|`` is ``peak_m`` (``rms_m`` is then not used).

Reproducibility: axis ``i`` (x, y, z) draws from child ``i`` of
``numpy.random.SeedSequence(seed)``, so the axes are independent streams and disabling one axis
does not change the others.

Default cutoff, 10 Hz (the thesis's example used 5 Hz at 50 Hz; ``cutoff_hz=5`` remains
available): for the fit of H(f) = I s^2 + B s + K the band must reach well past where inertia
takes over, |K| = (2 pi f)^2 |I|, about 2-2.8 Hz for K = 150-300 N/m and I ~ 1 kg; at 10 Hz the
inertial term is ~13-25 x the elastic one. The ceiling is the robot: 1.5 mm RMS flat to f_c asks
for x_rms 2 pi f_c / sqrt 3 of velocity per axis: at the experiment's pose (sim_bridge's initial
joints) the joint speeds q' = J^+ x' of a 10 Hz signal stay within the iiwa 14's velocity limits,
those of a 15 Hz, 1.5 mm one do not.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import NDArray

from iiwa_common.kinematics import (
    BASE_FRAME,
    RobotModel,
    geometric_jacobian,
    iiwa14_flange_model,
    quaternion_to_matrix,
)
from iiwa_common.parameters import (
    check_joint_names,
    check_parameters,
    check_range,
    joint_names_param,
    param,
    realtime_priority_param,
    tool_length_param,
)

__all__ = [
    "AXES",
    "PerturbationSpec",
    "perturbation_signal",
    "joint_velocity_demand",
    "following_bandwidth",
    "fade_envelope",
    "full_amplitude_mask",
    "Phase",
    "PerturbationSchedule",
    "DEFAULT_CUTOFF_HZ",
    "NominalSource",
    "EndAction",
    "PerturbationNodeConfig",
]

AXES = ("x", "y", "z")
DEFAULT_CUTOFF_HZ = 10.0
# Bins in the band: fewer and the "band-limited white noise" is a handful of sines.
MIN_BAND_BINS = 10


@dataclass(frozen=True)
class PerturbationSpec:
    """Validated, immutable description of a perturbation; fields are the node's ROS parameters.

    An invalid value raises ``ValueError`` naming it. Derived: ``n_samples``, ``axis_indices``.
    """

    cutoff_hz: float = param(
        DEFAULT_CUTOFF_HZ,
        "Low-pass cutoff of the perturbation [Hz] (brick wall; the thesis example used 5).",
        gt=0.0,
    )
    sample_rate_hz: float = param(
        500.0,
        "Sample (and publish) rate of the perturbation [Hz]; the FRI rate.",
        ge=1.0,
        le=100_000.0,
    )
    rms_m: float = param(
        1.5e-3,
        "RMS displacement per perturbed axis over the full-amplitude part [m] (used when "
        "peak_m is 0).",
        gt=0.0,
        le=0.1,
    )
    peak_m: float = param(
        0.0,
        "If > 0: scale each perturbed axis to this largest |offset| [m] instead of rms_m.",
        ge=0.0,
        le=0.1,
    )
    duration_s: float = param(
        45.0, "Length of the perturbation including both fades [s].", gt=0.0, le=24 * 3600.0
    )
    fade_s: float = param(1.0, "Raised-cosine fade-in and fade-out time at each end [s].", ge=0.0)
    axes: tuple[str, ...] = param(
        AXES, "Perturbed axes of the base frame, any of x, y, z (the others stay at 0)."
    )
    seed: int = param(0, "Seed of the random streams (one independent stream per axis).", ge=0)

    n_samples: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_parameters(self)
        if self.cutoff_hz >= self.sample_rate_hz / 2:
            raise ValueError(
                f"cutoff_hz={self.cutoff_hz!r} must be below the Nyquist frequency "
                f"{self.sample_rate_hz / 2:g} Hz of sample_rate_hz={self.sample_rate_hz!r}"
            )
        check_range("fade_s", self.fade_s, ge=0.0, le=self.duration_s)
        axes = self.axes
        if not axes or any(a not in AXES for a in axes) or len(set(axes)) != len(axes):
            raise ValueError(
                f"axes={self.axes!r} must be distinct names out of {AXES}, at least one"
            )
        n_samples = round(self.duration_s * self.sample_rate_hz)
        object.__setattr__(self, "n_samples", n_samples)
        if 2 * self.fade_s * self.sample_rate_hz > n_samples - 2:
            raise ValueError(
                f"fade_s={self.fade_s!r} leaves no full-amplitude part of "
                f"duration_s={self.duration_s!r}"
            )
        if self.cutoff_hz * self.duration_s < MIN_BAND_BINS:
            raise ValueError(
                f"cutoff_hz={self.cutoff_hz!r} x duration_s={self.duration_s!r} must be "
                f">= {MIN_BAND_BINS} (frequency bins in the band)"
            )

    @property
    def axis_indices(self) -> tuple[int, ...]:
        """Indices (0 x, 1 y, 2 z) of the perturbed axes."""
        return tuple(AXES.index(a) for a in self.axes)

    @property
    def period_ns(self) -> int:
        """Sample period [ns] (rounded)."""
        return round(1e9 / self.sample_rate_hz)

    @classmethod
    def spec_fields(cls) -> tuple[str, ...]:
        """Names of the fields of the spec (also those of subclasses that add node parameters)."""
        return tuple(f.name for f in fields(PerturbationSpec) if f.init)


def fade_envelope(n_samples: int, sample_rate_hz: float, fade_s: float) -> NDArray[np.float64]:
    """Raised-cosine envelope (n,): 0 at the first and last sample, 1 between the fades."""
    t_s = np.arange(n_samples) / sample_rate_hz
    to_end_s = t_s[-1] - t_s
    envelope = np.ones(n_samples)
    if fade_s > 0:
        for distance_s in (t_s, to_end_s):
            fading = distance_s < fade_s
            envelope[fading] *= 0.5 * (1.0 - np.cos(np.pi * distance_s[fading] / fade_s))
    return envelope


def full_amplitude_mask(spec: PerturbationSpec) -> NDArray[np.bool_]:
    """(n,) True on the samples between the fades (where the RMS is set)."""
    return fade_envelope(spec.n_samples, spec.sample_rate_hz, spec.fade_s) == 1.0


def perturbation_signal(spec: PerturbationSpec) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Compute the perturbation of ``spec``: ``(t_s (N,), offset_m (N, 3))``.

    ``t_s[k] = k / sample_rate_hz`` from 0; ``offset_m`` in the base frame [m], zero on the axes
    not perturbed, zero at the first and last sample when ``fade_s > 0``. See the module notes
    for the filter, the scaling and the seeding.
    """
    n = spec.n_samples
    t_s = np.arange(n) / spec.sample_rate_hz
    frequencies_hz = np.fft.rfftfreq(n, 1.0 / spec.sample_rate_hz)
    stop = (frequencies_hz > spec.cutoff_hz) | (frequencies_hz == 0.0)
    envelope = fade_envelope(n, spec.sample_rate_hz, spec.fade_s)
    full = envelope == 1.0
    streams = np.random.SeedSequence(spec.seed).spawn(len(AXES))
    offset_m = np.zeros((n, len(AXES)))
    for axis in spec.axis_indices:
        spectrum = np.fft.rfft(np.random.default_rng(streams[axis]).standard_normal(n))
        spectrum[stop] = 0.0
        x = np.fft.irfft(spectrum, n) * envelope
        if spec.peak_m > 0:
            x *= spec.peak_m / np.max(np.abs(x))
        else:
            x *= spec.rms_m / math.sqrt(float(np.mean(x[full] ** 2)))
        offset_m[:, axis] = x
    return t_s, offset_m


def joint_velocity_demand(
    offset_m: NDArray[np.float64],
    sample_rate_hz: float,
    q_dh: NDArray[np.float64],
    model: RobotModel,
) -> NDArray[np.float64]:
    """Return the peak joint speed (7,) the offsets ask for at joints ``q_dh``, over ``v_max``.

    The offsets' velocity (central differences at ``sample_rate_hz``) with the orientation held,
    mapped to the least-norm joint velocity ``pinv(J) [v; 0]`` of the end effector of ``model``
    at ``q_dh`` (the posture does not change over millimetres); per joint, the peak of its
    absolute value over ``model.v_max``. 1 is the robot's velocity limit.
    """
    velocity = np.gradient(np.asarray(offset_m, dtype=np.float64), 1.0 / sample_rate_hz, axis=0)
    twist = np.zeros((6, velocity.shape[0]))
    twist[:3] = velocity.T
    qdot = np.linalg.pinv(geometric_jacobian(np.asarray(q_dh, dtype=np.float64), model)) @ twist
    return np.max(np.abs(qdot), axis=1) / model.v_max


#: the gain below which the robot no longer follows the commanded offset (-3 dB)
FOLLOWING_GAIN = 1.0 / math.sqrt(2.0)


def following_bandwidth(
    commanded_m: NDArray[np.float64],
    measured_m: NDArray[np.float64],
    sample_rate_hz: float,
    cutoff_hz: float,
    segment_s: float = 1.0,
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Return how far in frequency the measured motion follows the commanded offset.

    ``commanded_m``, ``measured_m``: (n, 3) on one uniform grid at ``sample_rate_hz``. Per axis
    the gain ``|H1| = |G_cm| / G_cc`` (Welch, ``segment_s`` segments, means removed), averaged
    over the perturbed axes (those the command moves). Returns ``(bandwidth_hz, f_hz, gain)``:
    the highest frequency up to ``cutoff_hz`` below which the gain stays at least
    :data:`FOLLOWING_GAIN` (0 when it starts below), and the gain over ``0 < f <= cutoff_hz``.
    """
    from scipy import signal

    nperseg = max(8, int(round(segment_s * sample_rate_hz)))
    commanded = np.asarray(commanded_m, dtype=np.float64)
    measured = np.asarray(measured_m, dtype=np.float64)
    axes = [a for a in range(commanded.shape[1]) if np.ptp(commanded[:, a]) > 0]
    gains = []
    for axis in axes:
        f_hz, g_cc = signal.welch(commanded[:, axis], sample_rate_hz, nperseg=nperseg)
        _, g_cm = signal.csd(
            commanded[:, axis], measured[:, axis], sample_rate_hz, nperseg=nperseg
        )
        gains.append(np.abs(g_cm) / g_cc)
    band = (f_hz > 0) & (f_hz <= cutoff_hz)
    gain = np.mean(gains, axis=0)[band]
    f_band = f_hz[band]
    below = np.flatnonzero(gain < FOLLOWING_GAIN)
    bandwidth = float(cutoff_hz if below.size == 0 else (f_band[below[0] - 1] if below[0] else 0))
    return bandwidth, f_band, gain


class Phase(enum.Enum):
    """Phase of a trial on the perturbation node."""

    PRE_ROLL = "pre-roll: holding the nominal pose"
    PERTURBING = "perturbing"
    HOLDING = "holding the nominal pose after the perturbation"
    DONE = "done"


class PerturbationSchedule:
    """Streaming form: the sample (or phase) at an elapsed time, for a cyclic loop.

    Timeline from the start: ``start_delay_s`` of pre-roll, then sample ``k`` of the signal at
    ``k / sample_rate_hz``, then ``hold_s`` of holding; after that :attr:`Phase.DONE`.

    Parameters
    ----------
    spec : the perturbation; the signal is computed once here (45 s x 500 Hz x 3 is 0.5 MB).
    start_delay_s, hold_s : pre-roll and hold durations [s], >= 0.
    """

    def __init__(
        self, spec: PerturbationSpec, start_delay_s: float = 0.0, hold_s: float = 0.0
    ) -> None:
        check_range("start_delay_s", start_delay_s, ge=0.0)
        check_range("hold_s", hold_s, ge=0.0)
        self.spec = spec
        self.t_s, self.offset_m = perturbation_signal(spec)
        self._period_ns = spec.period_ns
        self._start_ns = round(start_delay_s * 1e9)
        self._end_ns = self._start_ns + len(self.t_s) * self._period_ns
        self._done_ns = self._end_ns + round(hold_s * 1e9)

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def total_s(self) -> float:
        """Pre-roll + perturbation + hold [s]."""
        return self._done_ns * 1e-9

    def at(self, elapsed_ns: int) -> tuple[Phase, int]:
        """Return ``(phase, sample index)`` at ``elapsed_ns`` since the start.

        The index is -1 outside the perturbation (offset zero).
        """
        if elapsed_ns < self._start_ns:
            return Phase.PRE_ROLL, -1
        if elapsed_ns < self._end_ns:
            return Phase.PERTURBING, (elapsed_ns - self._start_ns) // self._period_ns
        if elapsed_ns < self._done_ns:
            return Phase.HOLDING, -1
        return Phase.DONE, -1

    def offset(self, index: int) -> NDArray[np.float64]:
        """(3,) offset [m] of sample ``index`` (zeros for -1)."""
        return self.offset_m[index] if index >= 0 else np.zeros(len(AXES))

    def tick_ns(self, elapsed_ns: int) -> int:
        """Return the elapsed time [ns] of the next sample tick after ``elapsed_ns`` (the pace)."""
        return (elapsed_ns // self._period_ns + 1) * self._period_ns


class NominalSource(enum.Enum):
    """Where the perturbation node takes the nominal pose from."""

    MEASURED = "measured"  # the first /iiwa/ee_pose after the start
    PARAMETER = "parameter"  # nominal_position and nominal_orientation


class ClockSource(enum.Enum):
    """What paces the perturbation node's samples."""

    ROBOT = "robot"  # one target per measured robot sample, stamped with its stamp
    MONOTONIC = "monotonic"  # its own loop on the monotonic clock at sample_rate_hz


class MeasuredSource(enum.Enum):
    """What the robot's measured samples are (the nominal pose, the robot clock)."""

    EE_POSE = "ee_pose"  # geometry_msgs/PoseStamped of the end effector on iiwa/ee_pose
    # sensor_msgs/JointState on joint_states (KUKA convention, by name): the pose by FK of the
    # flange plus tool_length_m, as a robot driven by lbr_fri_ros2_stack gives no pose topic
    JOINT_STATES = "joint_states"


class EndAction(enum.Enum):
    """What the perturbation node does after the hold."""

    EXIT = "exit"  # stop publishing; main() returns 0
    HOLD = "hold"  # keep publishing the nominal pose until shut down


@dataclass(frozen=True)
class PerturbationNodeConfig(PerturbationSpec):
    """Parameters of the perturbation node: the spec's fields, the nominal pose, timing and QoS.

    ``spec`` is the :class:`PerturbationSpec` part; ``T_nominal`` the 4x4 pose of the parameters
    (used with ``nominal_source='parameter'``).
    """

    nominal_source: str = param(
        NominalSource.MEASURED.value,
        "Nominal pose: measured (the first measured robot sample after the start) or parameter "
        "(nominal_position, nominal_orientation).",
        choices=[e.value for e in NominalSource],
    )
    measured_source: str = param(
        MeasuredSource.EE_POSE.value,
        "The robot's measured samples: ee_pose (PoseStamped on iiwa/ee_pose) or joint_states "
        "(JointState on joint_states, KUKA convention: the pose by forward kinematics of the "
        "flange plus tool_length_m).",
        choices=[e.value for e in MeasuredSource],
    )
    joint_names: tuple[str, ...] = joint_names_param()
    tool_length_m: float = tool_length_param()
    nominal_position: tuple[float, ...] = param(
        (0.5, 0.0, 0.5),
        "Nominal end-effector position x, y, z in frame_id [m] (nominal_source parameter).",
    )
    nominal_orientation: tuple[float, ...] = param(
        (0.0, 1.0, 0.0, 0.0),
        "Nominal orientation quaternion x, y, z, w (normalised; nominal_source parameter).",
    )
    clock_source: str = param(
        ClockSource.ROBOT.value,
        "What paces the samples: robot (one target per measured robot sample, stamped with "
        "its stamp: locked to the robot's period, as an FRI client answers each state) or "
        "monotonic (its own loop at sample_rate_hz, stamped with the node clock).",
        choices=[e.value for e in ClockSource],
    )
    robot_lead_periods: int = param(
        1,
        "With clock_source robot: the target answering a robot sample is for the "
        "sample this many periods (1 / sample_rate_hz) later, and stamped with its "
        "time, so it is at the IK node before that sample is (0: the same sample).",
        ge=0,
        le=100,
    )
    robot_timeout_s: float = param(
        2.0,
        "With clock_source robot: end the trial (exit 1) when no measured robot sample came "
        "for this long [s].",
        gt=0.0,
    )
    wait_for_subscribers: int = param(
        0,
        "Before starting, wait until the target and offset topics each have this "
        "many subscriptions (e.g. 2: iiwa_ik and the recorder).",
        ge=0,
        le=100,
    )
    start_timeout_s: float = param(
        15.0,
        "Give up (exit 1) if the subscribers or, with nominal_source measured, "
        "a measured robot sample have not come within this time [s].",
        gt=0.0,
    )
    frame_id: str = param(
        BASE_FRAME, "Frame of the targets and offsets (and of the measured pose)."
    )
    start_delay_s: float = param(
        1.0,
        "Publish the nominal pose this long before the perturbation starts [s].",
        ge=0.0,
        le=3600.0,
    )
    hold_s: float = param(
        1.0,
        "Publish the nominal pose this long after the perturbation ends [s].",
        ge=0.0,
        le=3600.0,
    )
    end_action: str = param(
        EndAction.EXIT.value,
        "After the hold: exit (stop, exit code 0) or hold (keep "
        "publishing the nominal pose until shut down).",
        choices=[e.value for e in EndAction],
    )
    qos_depth: int = param(
        100,
        "History depth of the reliable target and offset publishers (covers a burst of "
        "caught-up ticks, so that a reliable recorder loses none).",
        ge=1,
        le=10_000,
    )
    realtime_priority: int = realtime_priority_param()
    diagnostics_rate_hz: float = param(
        2.0, "Rate of /perturbation/diagnostics (progress) [Hz], 0.1 to 10.", ge=0.1, le=10.0
    )

    T_nominal: NDArray[np.float64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        super().__post_init__()  # checks every parameter, these too
        for name, size in (("nominal_position", 3), ("nominal_orientation", 4)):
            if len(getattr(self, name)) != size:
                raise ValueError(f"{name}={getattr(self, name)!r} must be {size} finite numbers")
        try:
            rotation = quaternion_to_matrix(np.array(self.nominal_orientation))
        except ValueError as err:
            raise ValueError(f"nominal_orientation={self.nominal_orientation!r}: {err}") from err
        if not self.frame_id:
            raise ValueError("frame_id must not be empty")
        check_joint_names(self.joint_names)
        T = np.eye(4)
        T[:3, :3] = rotation
        T[:3, 3] = self.nominal_position
        object.__setattr__(self, "T_nominal", T)

    @property
    def model(self) -> RobotModel:
        """The robot model whose end effector the measured joints give (flange plus tool)."""
        return iiwa14_flange_model(self.tool_length_m)

    @property
    def spec(self) -> PerturbationSpec:
        """The perturbation part."""
        return PerturbationSpec(
            **{name: getattr(self, name) for name in PerturbationSpec.spec_fields()}
        )

    def schedule(self) -> PerturbationSchedule:
        """Return the schedule of this trial (computes the signal)."""
        return PerturbationSchedule(self.spec, self.start_delay_s, self.hold_s)
