"""Human-limb model on the robot's handle: endpoint impedance, voluntary drift, force noise.

Notes
-----
* Base frame of the robot (``iiwa_link_0``), SI units.
* ``F`` is the force of the HAND ON THE ROBOT: ``F = -(I a + B v + K x)`` with ``x`` the
  end-effector position minus the rest position, ``v``, ``a`` its velocity and acceleration.
* In the frequency domain, ``X(w) -> F(w) = -Z(w) X(w)`` with the dynamic stiffness
  ``Z(w) = K - w^2 I + j w B`` (:meth:`LimbImpedance.dynamic_stiffness`); a sinusoid
  ``x = Re(X e^{jwt})`` gives ``F = Re(-Z X e^{jwt})``.
* ``HumanLimb`` adds a slow voluntary force (band-limited Gaussian noise: white noise through a
  second-order Butterworth low-pass, scaled to ``force_drift_rms_n`` RMS per axis, started
  stationary) to the true force, and white noise of ``force_noise_std_n`` per axis to the
  measured force. Drift and sensor noise come from separate seeded streams, so changing one level
  does not change the other's samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numba
import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

CONVENTION = "F_hand_on_robot = -(I a + B v + K x), x = ee position - rest position, base frame"
#: Random numbers are drawn in blocks of this many samples (one call per block, not per period).
_NOISE_BLOCK = 1024
_ZERO3 = np.zeros(3)  # stands in for a vector that is absent (no rest position, no noise)


@numba.njit(cache=True)
def _force_kernel(inertia, viscosity, stiffness, x, v, a, out):
    """Write ``out = -(I a + B v + K x)`` for one sample (3,): the per-period path, no numpy."""
    for r in range(3):
        total = 0.0
        for c in range(3):
            total += inertia[r, c] * a[c] + viscosity[r, c] * v[c] + stiffness[r, c] * x[c]
        out[r] = -total


@numba.njit(cache=True)
def _limb_forces_kernel(
    inertia,
    viscosity,
    stiffness,
    engaged,
    rest_position,
    position,
    velocity,
    acceleration,
    drift,
    noise,
    noise_std,
    forces,
):
    """Write one sample of :class:`LimbForces` into ``forces`` (3, 3): impedance, true, measured.

    The impedance force is zero until the hand is ``engaged`` (a rest position is set);
    ``noise`` (3,) standard normal samples are scaled by ``noise_std``.
    """
    x = np.empty(3)
    for r in range(3):
        x[r] = position[r] - rest_position[r]
    if engaged:
        _force_kernel(inertia, viscosity, stiffness, x, velocity, acceleration, forces[0])
    else:
        forces[0, :] = 0.0
    for r in range(3):
        forces[1, r] = forces[0, r] + drift[r]
        forces[2, r] = forces[1, r] + noise[r] * noise_std


def _matrix3(name: str, values: ArrayLike) -> NDArray[np.float64]:
    matrix = np.array(values, dtype=np.float64)
    if matrix.size == 9 and matrix.ndim == 1:  # a flat row-major 9-list (ROS parameters)
        matrix = matrix.reshape(3, 3)
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
        raise ValueError(
            f"{name} must be a finite 3x3 matrix (or 9 values, row-major), got {values!r}"
        )
    matrix.flags.writeable = False
    return matrix


@dataclass(frozen=True, eq=False)
class LimbImpedance:
    """Endpoint impedance of the arm, base frame: ``F = -(I a + B v + K x)``.

    Attributes
    ----------
    inertia : (3, 3) I [kg]
    viscosity : (3, 3) B [N s/m]
    stiffness : (3, 3) K [N/m]

    Each takes a 3x3 array or 9 values row-major; they must be finite (no symmetry required).
    """

    inertia: NDArray[np.float64]
    viscosity: NDArray[np.float64]
    stiffness: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("inertia", "viscosity", "stiffness"):
            object.__setattr__(self, name, _matrix3(name, getattr(self, name)))

    def force(self, x: ArrayLike, v: ArrayLike, a: ArrayLike) -> NDArray[np.float64]:
        """Return ``F = -(I a + B v + K x)`` [N] for x, v, a of shape (..., 3) [m, m/s, m/s^2]."""
        x, v, a = (np.asarray(value, dtype=np.float64) for value in (x, v, a))
        return -(a @ self.inertia.T + v @ self.viscosity.T + x @ self.stiffness.T)

    def dynamic_stiffness(self, frequency_hz: ArrayLike) -> NDArray[np.complex128]:
        """Return ``Z(w) = K - w^2 I + j w B`` [N/m], (..., 3, 3), at frequencies [Hz] (...)."""
        w = 2.0 * np.pi * np.asarray(frequency_hz, dtype=np.float64)[..., None, None]
        return self.stiffness - w**2 * self.inertia + 1j * w * self.viscosity

    def to_dict(self) -> dict[str, list[list[float]]]:
        """Return ``{'inertia': I, 'viscosity': B, 'stiffness': K}`` as nested lists (JSON)."""
        return {
            name: getattr(self, name).tolist() for name in ("inertia", "viscosity", "stiffness")
        }


_DEFAULT_STIFFNESS = np.array([[300.0, -60.0, 20.0], [-60.0, 150.0, 15.0], [20.0, 15.0, 200.0]])
#: The issue's cross-coupled defaults: K as above, B = 0.05 K + 2 I3, I with small couplings.
DEFAULT_LIMB = LimbImpedance(
    inertia=np.array([[1.5, -0.4, 0.05], [-0.4, 1.2, 0.0], [0.05, 0.0, 1.0]]),
    viscosity=0.05 * _DEFAULT_STIFFNESS + 2.0 * np.eye(3),
    stiffness=_DEFAULT_STIFFNESS,
)


class LimbForces(NamedTuple):
    """Forces of the hand on the robot [N], base frame, (3,) each."""

    impedance: NDArray[np.float64]  #: -(I a + B v + K x) alone
    true: NDArray[np.float64]  #: impedance + voluntary drift: what acts on the robot
    measured: NDArray[np.float64]  #: true + sensor noise: what the force sensor reports


class _BlockNoise:
    """Standard normal (3,) samples from a seeded generator, drawn in blocks."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._block = np.empty((0, 3))
        self._index = 0

    def next(self) -> NDArray[np.float64]:
        """Return the next (3,) sample (a view into the block)."""
        if self._index == len(self._block):
            self._block = self._rng.standard_normal((_NOISE_BLOCK, 3))
            self._index = 0
        self._index += 1
        return self._block[self._index - 1]


class HumanLimb:
    """A hand on the handle: impedance about a rest position, voluntary drift and sensor noise.

    Parameters
    ----------
    impedance : LimbImpedance
    period_s : sample period [s] of :meth:`step`.
    force_noise_std_n : white measurement noise per axis [N], >= 0.
    force_drift_rms_n : RMS of the voluntary drift force per axis [N], >= 0.
    drift_bandwidth_hz : cut-off of the drift (second-order Butterworth), in (0, Nyquist).
    seed : seed (int or ``numpy.random.SeedSequence``) of the drift and the noise.

    Until :meth:`start` sets the rest position the impedance force is zero (the hand rests on
    the handle); drift and noise run from the first step.
    """

    def __init__(
        self,
        impedance: LimbImpedance = DEFAULT_LIMB,
        period_s: float = 0.002,
        force_noise_std_n: float = 0.0,
        force_drift_rms_n: float = 0.0,
        drift_bandwidth_hz: float = 0.5,
        seed: int | np.random.SeedSequence = 0,
    ) -> None:
        for name, value in (
            ("period_s", period_s),
            ("force_noise_std_n", force_noise_std_n),
            ("force_drift_rms_n", force_drift_rms_n),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name}={value!r} must be a finite number >= 0")
        if period_s <= 0.0:
            raise ValueError(f"{period_s=} must be > 0")
        if not (math.isfinite(drift_bandwidth_hz) and 0.0 < drift_bandwidth_hz < 0.5 / period_s):
            raise ValueError(f"{drift_bandwidth_hz=} must be in (0, {0.5 / period_s:g}) Hz")
        self.impedance = impedance
        self.period_s = float(period_s)
        self.force_noise_std_n = float(force_noise_std_n)
        self.force_drift_rms_n = float(force_drift_rms_n)
        self.drift_bandwidth_hz = float(drift_bandwidth_hz)
        self.rest_position: NDArray[np.float64] | None = None
        sequence = (
            seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        )
        drift_seed, noise_seed = sequence.spawn(2)
        self._noise = _BlockNoise(np.random.default_rng(noise_seed))
        self._drift_rng = np.random.default_rng(drift_seed)
        # drift = Butterworth-filtered white noise whose std makes the output RMS force_drift_rms_n
        self._sos = scipy.signal.butter(2, drift_bandwidth_hz, fs=1.0 / period_s, output="sos")
        impulse = scipy.signal.sosfilt(
            self._sos, np.r_[1.0, np.zeros(int(20.0 / (drift_bandwidth_hz * period_s)))]
        )
        self._drift_input_std = self.force_drift_rms_n / math.sqrt(float(impulse @ impulse))
        # start stationary: the filter state after a run-in of ten time constants of the process
        self._drift_state = np.zeros((self._sos.shape[0], 2, 3))
        self._filtered_noise(int(10.0 / (drift_bandwidth_hz * period_s)))
        self._drift_block = np.zeros((0, 3))
        self._drift_index = 0
        self.drift = np.zeros(3)

    def _filtered_noise(self, n: int) -> NDArray[np.float64]:
        """Return the next ``n`` drift samples (n, 3), continuing the filter state."""
        white = self._drift_rng.standard_normal((n, 3)) * self._drift_input_std
        drift, self._drift_state = scipy.signal.sosfilt(
            self._sos, white, axis=0, zi=self._drift_state
        )
        return drift

    def start(self, rest_position: ArrayLike) -> None:
        """Set the rest position [m, base frame]: the end effector's as commanding starts."""
        rest = np.array(rest_position, dtype=np.float64)
        if rest.shape != (3,) or not np.all(np.isfinite(rest)):
            raise ValueError(f"rest_position={rest_position!r} must be 3 finite values")
        self.rest_position = rest

    def _next_drift(self) -> NDArray[np.float64]:
        """Return one sample of the drift [N] (filtered in blocks: one scipy call per block)."""
        if self.force_drift_rms_n == 0.0:
            return self.drift
        if self._drift_index == len(self._drift_block):
            self._drift_block = self._filtered_noise(_NOISE_BLOCK)
            self._drift_index = 0
        self.drift = self._drift_block[self._drift_index]
        self._drift_index += 1
        return self.drift

    def step(
        self, position: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike
    ) -> LimbForces:
        """Return the forces of one sample at the end-effector motion, base frame.

        ``position`` [m], ``velocity`` [m/s] and ``acceleration`` [m/s^2] are (3,) each.
        """
        drift = self._next_drift()
        # without sensor noise no sample is drawn (as before the kernel: the same streams)
        noise = self._noise.next() if self.force_noise_std_n else _ZERO3
        rest = self.rest_position
        z = self.impedance
        forces = np.empty((3, 3))  # new arrays every sample: callers may keep them
        _limb_forces_kernel(
            z.inertia,
            z.viscosity,
            z.stiffness,
            rest is not None,
            _ZERO3 if rest is None else rest,
            np.asarray(position, dtype=np.float64),
            np.asarray(velocity, dtype=np.float64),
            np.asarray(acceleration, dtype=np.float64),
            drift,
            noise,
            self.force_noise_std_n,
            forces,
        )
        return LimbForces(*forces)


def ground_truth(
    limb: HumanLimb, position_noise_std_rad: float, seed: int, period_s: float, **extra: Any
) -> dict[str, Any]:
    """Return the contract's ground-truth dict (JSON on ``/sim_bridge/ground_truth``).

    ``extra`` keys are added to it.
    """
    truth: dict[str, Any] = {"convention": CONVENTION}
    truth.update(limb.impedance.to_dict())
    truth.update(
        {
            "rest_position": None if limb.rest_position is None else limb.rest_position.tolist(),
            "force_noise_std": limb.force_noise_std_n,
            "force_drift_std": limb.force_drift_rms_n,
            "force_drift_bandwidth_hz": limb.drift_bandwidth_hz,
            "position_noise_std": float(position_noise_std_rad),
            "seed": int(seed),
            "period_s": float(period_s),
        }
    )
    truth.update(extra)
    return truth
