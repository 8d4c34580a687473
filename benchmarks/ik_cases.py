"""Deterministic IK benchmark cases for the KUKA LBR iiwa 14 R820 (thesis DH model).

The case definitions follow the shared IK peer harness (``ik_peers/targets.py``), adapted here so
that the project is self-contained; the random streams are the same, so for the same seed the
cases are the same as the harness's:

* cold  -- ``q_true ~ U(limits)``, ``q0 = clip(q_true + U(-45, 45) deg)`` per joint,
           target ``FK(q_true)`` (rng stream ``[seed, 1]``). This is also the thesis's experiment
           (ch. 5: random targets within the limits, +-45 deg initial error).
* warm  -- teleoperation at 1 kHz (rng stream ``[seed, 2]``): ``q_start`` uniform 10 deg inside
           the limits, then ``n`` targets ``T_k = (p_start + dp_k, Exp(dw_k) R_start)`` where
           ``(dp, dw)`` is Gaussian noise band-limited to 0.5-10 Hz, started at zero and scaled to
           1.5 mm RMS (and 1.5 mrad RMS). A reference damped-least-squares tracker must be able to
           follow the path inside the limits (1e-3 rad margin); otherwise it is drawn again, so a
           failure on the path is the solver's fault.
* arbitrary seeds -- the cold targets with ``q0 ~ U(limits)`` unrelated to the solution
           (rng stream ``[seed, 4]``).

The reference model here is plain numpy (:class:`NumpyKinematics`), independent of the compiled
FK in :mod:`iiwa_common.kinematics`: the targets are made with it and the benchmark checks that
both FKs agree. It is also the "pure numpy" baseline of the *Why numba* measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

N_JOINTS = 7
DH_A = np.zeros(N_JOINTS)
DH_ALPHA = np.deg2rad([90.0, -90.0, -90.0, 90.0, 90.0, -90.0, 0.0])
DH_D = np.array([0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.1199])
Q_HI = np.deg2rad([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])  # thesis Table 5.1
Q_LO = -Q_HI

# shared success criterion
POS_TOL = 1e-6  # m
ROT_TOL = 1e-6  # rad (geodesic angle)
LIMIT_SLACK = 1e-9  # rad of round-off slack when checking the joint limits
JUMP_RAD = 0.1  # a warm step moving any joint by more than this is a branch jump


class NumpyKinematics:
    """Pure-numpy FK / geometric Jacobian of the DH chain ``Rz(q) Tz(d) Tx(a) Rx(alpha)``."""

    def __init__(self, ee_length: float = 0.0):
        self.a = DH_A.copy()
        self.alpha = DH_ALPHA.copy()
        self.d = DH_D.copy()
        self.d[-1] += ee_length
        self.ca, self.sa = np.cos(self.alpha), np.sin(self.alpha)
        self.lo, self.hi = Q_LO.copy(), Q_HI.copy()

    def links(self, q) -> np.ndarray:
        ct, st = np.cos(q), np.sin(q)
        L = np.zeros((N_JOINTS, 4, 4))
        L[:, 0, 0], L[:, 0, 1], L[:, 0, 2], L[:, 0, 3] = (
            ct,
            -st * self.ca,
            st * self.sa,
            self.a * ct,
        )
        L[:, 1, 0], L[:, 1, 1], L[:, 1, 2], L[:, 1, 3] = (
            st,
            ct * self.ca,
            -ct * self.sa,
            self.a * st,
        )
        L[:, 2, 1], L[:, 2, 2], L[:, 2, 3] = self.sa, self.ca, self.d
        L[:, 3, 3] = 1.0
        return L

    def fk_frames(self, q) -> np.ndarray:
        L = self.links(np.asarray(q, dtype=float))
        F = np.empty((N_JOINTS + 1, 4, 4))
        F[0] = np.eye(4)
        for i in range(N_JOINTS):
            F[i + 1] = F[i] @ L[i]
        return F

    def fk(self, q) -> np.ndarray:
        L = self.links(np.asarray(q, dtype=float))
        T = L[0]
        for i in range(1, N_JOINTS):
            T = T @ L[i]
        return T

    @staticmethod
    def cross_T(Z, v) -> np.ndarray:
        """(3, 7): column i is Z[i] x v (v (3,) or (7, 3))."""
        out = np.empty((3, Z.shape[0]))
        out[0] = Z[:, 1] * v[..., 2] - Z[:, 2] * v[..., 1]
        out[1] = Z[:, 2] * v[..., 0] - Z[:, 0] * v[..., 2]
        out[2] = Z[:, 0] * v[..., 1] - Z[:, 1] * v[..., 0]
        return out

    def jacobian(self, q):
        """(T, J): frame-7 pose and its 6x7 geometric Jacobian (rows v, w) in the base frame."""
        F = self.fk_frames(q)
        T = F[-1]
        Z, origins = F[:N_JOINTS, :3, 2], F[:N_JOINTS, :3, 3]
        J = np.empty((6, N_JOINTS))
        J[:3] = self.cross_T(Z, T[:3, 3] - origins)
        J[3:] = Z.T
        return T, J


# ----------------------------------------------------------------------------------------------
# Pose helpers
# ----------------------------------------------------------------------------------------------
def rot_angle(R: np.ndarray) -> float:
    s = 0.5 * math.sqrt(
        (R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2 + (R[1, 0] - R[0, 1]) ** 2
    )
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    return math.atan2(s, c)


def pose_error(T: np.ndarray, T_target: np.ndarray):
    return float(np.linalg.norm(T[:3, 3] - T_target[:3, 3])), rot_angle(
        T_target[:3, :3].T @ T[:3, :3]
    )


def so3_exp(w) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    th = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1.0 - math.cos(th)) / th**2 * (K @ K)


def so3_log(R) -> np.ndarray:
    th = rot_angle(R)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * v
    if th > math.pi - 1e-6:
        B = 0.5 * (R + np.eye(3))
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
        if np.dot(axis, v) < 0:
            axis = -axis
        return th * axis / np.linalg.norm(axis)
    return th / (2.0 * math.sin(th)) * v


# ----------------------------------------------------------------------------------------------
# Cases
# ----------------------------------------------------------------------------------------------
@dataclass
class ColdCase:
    q_true: np.ndarray
    q0: np.ndarray
    T: np.ndarray


@dataclass
class WarmPath:
    q_start: np.ndarray
    targets: np.ndarray  # (n, 4, 4)
    q_ref: np.ndarray  # (n, 7) the certifying tracker's solution
    params: dict = field(default_factory=dict)


def make_cold_cases(
    seed: int, n: int, kin: NumpyKinematics | None = None, perturb_deg: float = 45.0
):
    kin = kin or NumpyKinematics()
    rng = np.random.default_rng([int(seed), 1])
    cases = []
    for _ in range(n):
        q_true = rng.uniform(kin.lo, kin.hi)
        q0 = np.clip(
            q_true + np.deg2rad(rng.uniform(-perturb_deg, perturb_deg, N_JOINTS)), kin.lo, kin.hi
        )
        cases.append(ColdCase(q_true=q_true, q0=q0, T=kin.fk(q_true)))
    return cases


def make_arbitrary_seeds(seed: int, n: int, kin: NumpyKinematics | None = None) -> np.ndarray:
    """(n, 7) initial guesses uniform within the limits, unrelated to the solutions."""
    kin = kin or NumpyKinematics()
    return np.random.default_rng([int(seed), 4]).uniform(kin.lo, kin.hi, size=(n, N_JOINTS))


def random_configurations(seed: int, n: int, kin: NumpyKinematics | None = None) -> np.ndarray:
    """Configurations for the FK agreement checks."""
    kin = kin or NumpyKinematics()
    return np.random.default_rng([int(seed), 3]).uniform(kin.lo, kin.hi, size=(n, N_JOINTS))


def band_limited_noise(rng, n: int, dim: int, rate_hz: float, band_hz, pad: int = 4) -> np.ndarray:
    """Gaussian noise (n, dim) band-limited to ``band_hz`` (FFT bins zeroed); unit RMS per axis."""
    m = max(pad * n, int(math.ceil(8.0 * rate_hz / max(band_hz[0], 0.05))))
    x = rng.standard_normal((m, dim))
    X = np.fft.rfft(x, axis=0)
    f = np.fft.rfftfreq(m, d=1.0 / rate_hz)
    X[(f < band_hz[0]) | (f > band_hz[1])] = 0.0
    y = np.fft.irfft(X, n=m, axis=0)[:n]
    rms = np.sqrt(np.mean(y**2, axis=0, keepdims=True))
    if not np.all(rms > 0):
        raise ValueError(f"pass band {band_hz} Hz is empty at {rate_hz} Hz")
    return y / rms


def _scale_rms_norm(v: np.ndarray, amp: float) -> np.ndarray:
    rms = math.sqrt(float(np.mean(np.sum(v**2, axis=1))))
    return v * (amp / rms) if rms > 0 else v


def reference_dls(kin: NumpyKinematics, T_target, q0, tol=1e-12, iters=50, lam=1e-6):
    """Damped least-squares Newton with joint clamping; only certifies that a path is reachable."""
    q = np.array(q0, dtype=float)
    for _ in range(iters):
        T, J = kin.jacobian(q)
        e = np.concatenate([T_target[:3, 3] - T[:3, 3], so3_log(T_target[:3, :3] @ T[:3, :3].T)])
        if np.linalg.norm(e[:3]) < tol and np.linalg.norm(e[3:]) < tol:
            return q, True
        dq = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
        q = np.clip(q + dq, kin.lo, kin.hi)
    dp, dr = pose_error(kin.fk(q), T_target)
    return q, bool(dp < tol * 10 and dr < tol * 10)


def make_warm_path(
    seed: int,
    n: int = 1000,
    kin: NumpyKinematics | None = None,
    amp_mm: float = 1.5,
    rot_mrad: float = 1.5,
    band_hz=(0.5, 10.0),
    rate_hz: float = 1000.0,
    margin_deg: float = 10.0,
    max_tries: int = 100,
) -> WarmPath:
    """The teleoperation path (offset mode of the peer harness); deterministic in ``seed``."""
    kin = kin or NumpyKinematics()
    rng = np.random.default_rng([int(seed), 2])
    margin = np.deg2rad(margin_deg)
    for attempt in range(max_tries):
        q_start = rng.uniform(kin.lo + margin, kin.hi - margin)
        s = band_limited_noise(rng, n + 1, 6, rate_hz, band_hz)
        dp, dw = s[:, :3], s[:, 3:]
        dp, dw = (dp - dp[0])[1:], (dw - dw[0])[1:]  # offsets about the start pose, from zero
        dp = _scale_rms_norm(dp, amp_mm * 1e-3)
        dw = _scale_rms_norm(dw, rot_mrad * 1e-3) if rot_mrad > 0 else np.zeros_like(dw)
        T0 = kin.fk(q_start)
        targets = np.empty((n, 4, 4))
        q_ref = np.empty((n, N_JOINTS))
        q = q_start.copy()
        ok = True
        for k in range(n):
            T = np.eye(4)
            T[:3, :3] = so3_exp(dw[k]) @ T0[:3, :3]
            T[:3, 3] = T0[:3, 3] + dp[k]
            targets[k] = T
            q, good = reference_dls(kin, T, q)
            if not good or np.any(q < kin.lo + 1e-3) or np.any(q > kin.hi - 1e-3):
                ok = False
                break
            q_ref[k] = q
        if ok:
            steps = np.linalg.norm(
                np.diff(np.concatenate([T0[None, :3, 3], targets[:, :3, 3]]), axis=0), axis=1
            )
            params = dict(
                mode="offset",
                amp_mm=amp_mm,
                rot_mrad=rot_mrad,
                band_hz=list(band_hz),
                rate_hz=rate_hz,
                attempts=attempt + 1,
                step_mm_rms=float(np.sqrt(np.mean(steps**2)) * 1e3),
                step_mm_max=float(steps.max() * 1e3),
                excursion_mm_max=float(
                    np.linalg.norm(targets[:, :3, 3] - T0[:3, 3], axis=1).max() * 1e3
                ),
                ref_joint_step_max_rad=float(
                    np.abs(np.diff(np.vstack([q_start, q_ref]), axis=0)).max()
                ),
            )
            return WarmPath(q_start=q_start, targets=targets, q_ref=q_ref, params=params)
    raise RuntimeError("could not draw a reachable teleoperation path; try another seed")
