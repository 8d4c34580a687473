"""Parametric endpoint impedance Z(s) = I s^2 + B s + K fitted to a nonparametric estimate.

Imports no rclpy. Conventions as in :mod:`stiffness_node.spectral` (``-F = Z X``, s = j 2 pi f,
rows of every matrix are force axes, columns displacement axes).

Linear fit
----------
Z is linear in the 27 (or, symmetric, 18) parameters theta = (K, B, I):
``vec Z(w) = A(w) theta`` with ``A = [E, j w E, -w^2 E]`` (E: identity, or the map from the
6 upper-triangular entries to the 9 entries of a symmetric matrix). The fit minimises over the
bins of the band ``sum_k r_k^H W_k r_k``, r_k = vec(Z_hat_k) - A_k theta, as one real
least-squares problem (normal equations ``N theta = b``, ``N = sum Re(A^H W A)``,
``b = sum Re(A^H W vec Z_hat)``).

Weights ("coherence"): ``W_k = C_k^-1``, the inverse random-error covariance of the bin
(:meth:`ImpedanceEstimate.row_covariance`, built from the residual spectrum, i.e. from the
coherence: for one channel it is ``2 n gamma2 / ((1 - gamma2) |Z|^2)`` up to the factor 2, the
Bendat & Piersol bound). Bins with low coherence (drift at low f, no input power past the
perturbation band) weigh little. "uniform": W = identity (for comparison).

Error bars
----------
Delete-a-group jackknife over groups of consecutive Welch segments (:func:`jackknife_covariance`,
default 20 groups): every replicate reruns spectra -> Z -> weights -> fit without one group, so
the correlation of neighbouring bins (a Hann window correlates adjacent FFT bins by 2/3), of
overlapping segments and the randomness of the estimated weights are all in the bars, rather
than modelled. ``chi2_per_dof`` of the weighted residuals is reported as a model check: well
above 1 means the I-B-K model misses something (delay, resonance), which no error bar from noise
can cover. ``benchmarks/stiffness_accuracy.py`` checks the coverage over seeds.

Refinement (optional)
---------------------
Nelder-Mead (scipy.optimize) from the linear solution on the output-error criterion with an
unknown noise spectrum per bin, ``J = sum_k n log det Gee_k(theta)``,
``Gee = Gyy - conj(Z) Gxy - Gyx Z^T + conj(Z) Gxx Z^T`` (the residual spectrum of y - Z(theta) x,
with the leakage correction after regressing out the transient channels; Whittle likelihood
concentrated over the noise): it no longer needs the nonparametric Z_hat
nor its noise estimate as weights. H1 assumptions only (noise-free displacement).

Time-domain prediction (VAF)
----------------------------
``-F_pred = I a + B v + K x`` computed as ``irfft(Z(f) X(f))`` over the whole record (spectral
derivatives; x linearly detrended first), low-passed with a raised-cosine taper from
``lowpass_hz`` to 1.25 ``lowpass_hz``; the measured force gets the same detrend and low-pass.
Spectral derivatives are exact for band-limited data except near the record ends (the record is
not periodic), so ``trim_s`` is dropped at each end before the VAF is computed.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import scipy.optimize
import scipy.signal
from numpy.typing import NDArray

from .spectral import Estimator, ImpedanceEstimate, impedance_from_spectra, row_covariance

MATRIX_NAMES = ("stiffness", "viscosity", "inertia")
_UPPER = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


class Weighting(str, enum.Enum):
    """Weights of the bins in the linear fit (module docstring)."""

    COHERENCE = "coherence"  # inverse random-error covariance per bin
    UNIFORM = "uniform"


def _basis(symmetric: bool) -> NDArray[np.float64]:
    """E (9, p): vec(M) = E m for the free entries m of a 3x3 matrix."""
    if not symmetric:
        return np.eye(9)
    basis = np.zeros((9, 6))
    for col, (i, j) in enumerate(_UPPER):
        basis[3 * i + j, col] = basis[3 * j + i, col] = 1.0
    return basis


def design_matrix(f_hz: NDArray[np.float64], symmetric: bool) -> NDArray[np.complex128]:
    """Return A (nf, 9, 3p) with vec Z(f) = A theta, theta the free entries of (K, B, I)."""
    basis = _basis(symmetric)
    w = 2.0 * np.pi * np.asarray(f_hz, dtype=np.float64)
    factors = np.stack([np.ones_like(w), 1j * w, -(w**2)], axis=1)  # (nf, 3) for K, B, I
    return (factors[:, None, :, None] * basis[None, :, None, :]).reshape(w.size, 9, -1)


def _unpack(theta: NDArray[np.float64], symmetric: bool) -> tuple[NDArray[np.float64], ...]:
    basis = _basis(symmetric)
    p = basis.shape[1]
    return tuple((basis @ theta[k * p : (k + 1) * p]).reshape(3, 3) for k in range(3))


@dataclass(frozen=True)
class RefinementResult:
    """Outcome of the Nelder-Mead refinement (scipy's ``OptimizeResult`` fields) and its costs."""

    success: bool
    message: str
    nit: int
    nfev: int
    cost_initial: float
    cost_final: float


@dataclass(frozen=True)
class ImpedanceFit:
    """Fitted I-B-K model: the parameters theta = (K, B, I) and their covariance.

    The matrices (3x3, rows force axes, base frame) are derived from ``theta``: ``stiffness``
    K [N/m], ``viscosity`` B [N s/m], ``inertia`` I [kg], and their standard errors
    ``*_std`` from the diagonal of ``covariance``.
    """

    theta: NDArray[np.float64]  # free entries of K, B, I (9 each, or 6 each when symmetric)
    covariance: NDArray[np.float64]  # of theta, by the jackknife
    band_hz: tuple[float, float]
    n_bins: int
    symmetric: bool
    weighting: Weighting
    chi2_per_dof: float  # weighted residual / dof (about 1 for a right model)
    jackknife_groups: int
    refinement: RefinementResult | None = None
    notes: tuple[str, ...] = field(default=())

    stiffness = property(lambda self: self.matrices()["stiffness"], doc="K [N/m].")
    viscosity = property(lambda self: self.matrices()["viscosity"], doc="B [N s/m].")
    inertia = property(lambda self: self.matrices()["inertia"], doc="I [kg].")
    stiffness_std = property(lambda self: self.standard_errors()["stiffness"], doc="Of K.")
    viscosity_std = property(lambda self: self.standard_errors()["viscosity"], doc="Of B.")
    inertia_std = property(lambda self: self.standard_errors()["inertia"], doc="Of I.")

    def impedance(self, f_hz: NDArray[np.float64]) -> NDArray[np.complex128]:
        """Return Z(f) (nf, 3, 3) of the fitted model."""
        w = 2.0 * np.pi * np.asarray(f_hz, dtype=np.float64)[:, None, None]
        return self.stiffness - w**2 * self.inertia + 1j * w * self.viscosity

    def matrices(self) -> dict[str, NDArray[np.float64]]:
        """Return K, B and I by :data:`MATRIX_NAMES`."""
        return dict(zip(MATRIX_NAMES, _unpack(self.theta, self.symmetric), strict=True))

    def standard_errors(self) -> dict[str, NDArray[np.float64]]:
        """Return the standard errors of K, B and I by :data:`MATRIX_NAMES`."""
        std = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        return {
            name: np.abs(m)
            for name, m in zip(MATRIX_NAMES, _unpack(std, self.symmetric), strict=True)
        }

    def theta_for(self, stiffness, viscosity, inertia) -> NDArray[np.float64]:
        """Return the theta of given K, B and I (e.g. to test a truth against ``covariance``)."""
        basis = _basis(self.symmetric)
        pinv = np.linalg.pinv(basis)
        return np.concatenate(
            [
                pinv @ np.asarray(m, dtype=np.float64).reshape(9)
                for m in (stiffness, viscosity, inertia)
            ]
        )


def band_mask(f_hz: NDArray[np.float64], band_hz: tuple[float, float]) -> NDArray[np.bool_]:
    """Return the bins of ``f_hz`` within ``band_hz`` (inclusive), ``0 <= fmin < fmax``.

    Raises
    ------
    ValueError
        For a band that is empty or starts below 0.
    """
    fmin, fmax = band_hz
    if not 0 <= fmin < fmax:
        raise ValueError(f"{band_hz=} must satisfy 0 <= fmin < fmax")
    return (f_hz >= fmin) & (f_hz <= fmax)


def _output_error_spectrum(
    estimate: ImpedanceEstimate, z: NDArray[np.complex128], mask: NDArray[np.bool_]
) -> NDArray[np.complex128]:
    """Residual spectrum of u = y - Z x, after regressing out the transient channels if any."""
    g = estimate.spectra[mask]
    p = estimate.n_regressors
    x, nuisance, y = slice(0, 3), slice(3, p), slice(p, p + 3)
    zt, zc = np.swapaxes(z, 1, 2), np.conj(z)
    guu = g[:, y, y] - zc @ g[:, x, y] - g[:, y, x] @ zt + zc @ g[:, x, x] @ zt
    if p == 3:
        return guu
    gun = g[:, y, nuisance] - zc @ g[:, x, nuisance]
    return guu - gun @ np.linalg.solve(g[:, nuisance, nuisance], np.conj(np.swapaxes(gun, 1, 2)))


def _linear_fit(
    design: NDArray[np.complex128],
    z_vec: NDArray[np.complex128],
    cov: NDArray[np.complex128],
    weighting: Weighting,
) -> tuple[NDArray[np.float64], float]:
    """Theta and chi2 of the weighted complex least-squares problem (module docstring)."""
    if weighting is Weighting.COHERENCE:
        # the Hermitian pseudo-inverse tolerates bins whose noise estimate is (numerically) zero
        weights = np.linalg.pinv(cov, hermitian=True)
    else:
        weights = np.broadcast_to(np.eye(9), cov.shape)
    design_h = np.conj(np.swapaxes(design, 1, 2))
    weighted_design_h = design_h @ weights
    normal = np.real(np.sum(weighted_design_h @ design, axis=0))
    rhs = np.real(np.sum(weighted_design_h @ z_vec[:, :, None], axis=0))[:, 0]
    # scale columns: K, B and I columns differ by w and w^2 (factors of 1e4 at 20 Hz)
    col_scale = 1.0 / np.sqrt(np.diag(normal))
    theta = col_scale * np.linalg.solve(
        normal * col_scale[:, None] * col_scale[None, :], col_scale * rhs
    )
    residual = z_vec - np.einsum("kiq,q->ki", design, theta)
    cov_inv = weights if weighting is Weighting.COHERENCE else np.linalg.pinv(cov, hermitian=True)
    chi2 = float(np.real(np.einsum("ki,kij,kj->", np.conj(residual), cov_inv, residual)))
    return theta, chi2


def jackknife_covariance(
    estimate: ImpedanceEstimate,
    mask: NDArray[np.bool_],
    symmetric: bool,
    weighting: Weighting,
    n_groups: int,
) -> tuple[NDArray[np.float64], int]:
    """Delete-a-group jackknife of theta over groups of consecutive Welch segments.

    Each replicate repeats the whole chain (averaged spectra without the group, per-bin Z and its
    noise, weights, fit), so correlations between bins, between overlapping segments and from the
    estimated weights are in the result rather than modelled. Returns (covariance, groups used).
    """
    segments = estimate.segment_spectra[:, mask]  # (n_seg, nb, C)
    n_seg = segments.shape[0]
    outer = np.conj(segments)[..., :, None] * segments[..., None, :]
    total = outer.sum(axis=0)
    design = design_matrix(estimate.f_hz[mask], symmetric)
    groups = np.array_split(np.arange(n_seg), min(n_groups, n_seg))
    replicates = []
    for group in groups:
        kept = n_seg - group.size
        g = (total - outer[group].sum(axis=0)) / kept
        z, noise, inv_info, _ = impedance_from_spectra(
            g, kept, estimate.n_regressors, estimate.estimator
        )
        cov = row_covariance(noise, inv_info, kept / estimate.overlap_factor)
        replicates.append(_linear_fit(design, z.reshape(-1, 9), cov, weighting)[0])
    replicates = np.asarray(replicates)
    deviation = replicates - replicates.mean(axis=0)
    n = len(groups)
    return (n - 1) / n * deviation.T @ deviation, n


def fit_impedance(
    estimate: ImpedanceEstimate,
    *,
    band_hz: tuple[float, float] = (1.0, 20.0),
    symmetric: bool = False,
    weighting: Weighting = Weighting.COHERENCE,
    refine: bool = False,
    jackknife_groups: int = 20,
    refine_max_evaluations: int | None = None,
) -> ImpedanceFit:
    """Fit K, B, I to ``estimate`` over ``band_hz`` (inclusive) [Hz]. See the module docstring."""
    weighting = Weighting(weighting)
    mask = band_mask(estimate.f_hz, band_hz)
    n_bins = int(mask.sum())
    n_params = 27 if not symmetric else 18
    if n_bins * 18 < 2 * n_params:
        raise ValueError(
            f"{band_hz=} holds {n_bins} bins of {estimate.frequency_resolution_hz:.3g} Hz; "
            f"need at least {int(np.ceil(2 * n_params / 18))} for {n_params} parameters"
        )
    if jackknife_groups < 3:
        raise ValueError(f"{jackknife_groups=} must be >= 3")
    design = design_matrix(estimate.f_hz[mask], symmetric)  # (nb, 9, q)
    z_vec = estimate.impedance[mask].reshape(n_bins, 9)
    theta, chi2 = _linear_fit(design, z_vec, estimate.row_covariance()[mask], weighting)
    chi2_per_dof = chi2 / (9 * n_bins - n_params / 2.0)
    covariance, n_groups = jackknife_covariance(
        estimate, mask, symmetric, weighting, jackknife_groups
    )

    refinement = None
    notes: list[str] = []
    if refine:
        if estimate.estimator is not Estimator.H1:
            raise ValueError("refine uses the output-error criterion and needs the h1 estimator")
        theta, refinement = _refine(
            estimate,
            mask,
            estimate.f_hz[mask],
            symmetric,
            theta,
            covariance,
            refine_max_evaluations,
        )
        notes.append("parameters refined by Nelder-Mead; error bars from the linear fit")

    band = (float(band_hz[0]), float(band_hz[1]))
    return ImpedanceFit(
        theta,
        covariance,
        band,
        n_bins,
        symmetric,
        weighting,
        chi2_per_dof,
        n_groups,
        refinement,
        tuple(notes),
    )


def _refine(
    estimate: ImpedanceEstimate,
    mask: NDArray[np.bool_],
    f: NDArray[np.float64],
    symmetric: bool,
    theta0: NDArray[np.float64],
    covariance: NDArray[np.float64],
    max_evaluations: int | None,
) -> tuple[NDArray[np.float64], RefinementResult]:
    design = design_matrix(f, symmetric)
    p = estimate.n_regressors
    gyy = estimate.spectra[mask][:, p : p + 3, p : p + 3]
    # keeps log det finite for noise-free data
    floor = 1e-12 * np.real(np.trace(gyy, axis1=1, axis2=2))[:, None, None] / 3.0 * np.eye(3)
    step = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    step = np.where(step > 0, step, 1e-6 * np.maximum(np.abs(theta0), 1.0))

    def cost(z_scaled: NDArray[np.float64]) -> float:
        theta = theta0 + step * z_scaled
        z = (design @ theta).reshape(-1, 3, 3)
        gee = _output_error_spectrum(estimate, z, mask) + floor
        sign, logdet = np.linalg.slogdet(gee)
        return (
            float(estimate.n_effective * np.sum(logdet)) if np.all(np.real(sign) > 0) else np.inf
        )

    n = theta0.size
    cost0 = cost(np.zeros(n))
    result = scipy.optimize.minimize(
        cost,
        np.zeros(n),
        method="Nelder-Mead",
        options={
            "maxfev": max_evaluations or 400 * n,
            "xatol": 1e-3,
            "fatol": 1e-6,
            "initial_simplex": np.vstack([np.zeros(n), np.eye(n)]),
            "adaptive": True,
        },
    )
    theta = theta0 + step * result.x if result.fun <= cost0 else theta0
    return theta, RefinementResult(
        bool(result.success),
        str(result.message),
        int(result.nit),
        int(result.nfev),
        cost0,
        float(min(result.fun, cost0)),
    )


# --------------------------------------------------------------------------------------------
# time domain


def _lowpass_taper(f_hz: NDArray[np.float64], lowpass_hz: float) -> NDArray[np.float64]:
    """1 below lowpass_hz, raised-cosine roll-off to 0 at 1.25 lowpass_hz."""
    edge = 1.25 * lowpass_hz
    ramp = np.clip((f_hz - lowpass_hz) / (edge - lowpass_hz), 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * ramp))


def predict_force(
    fit: ImpedanceFit, displacement_m: NDArray[np.float64], fs_hz: float, *, lowpass_hz: float
) -> NDArray[np.float64]:
    """Return the force of the hand on the robot that the fit predicts from x (N, 3) [m].

    ``F = -(I a + B v + K x)`` (module docstring), low-passed at ``lowpass_hz``.
    """
    x = scipy.signal.detrend(np.asarray(displacement_m, dtype=np.float64), axis=0, type="linear")
    n = x.shape[0]
    f = np.fft.rfftfreq(n, 1.0 / fs_hz)
    spectrum = np.fft.rfft(x, axis=0)
    y = (
        np.einsum("kji,ki->kj", fit.impedance(f), spectrum)
        * _lowpass_taper(f, lowpass_hz)[:, None]
    )
    return -np.fft.irfft(y, n=n, axis=0)


def lowpass_force(
    force_n: NDArray[np.float64], fs_hz: float, *, lowpass_hz: float
) -> NDArray[np.float64]:
    """Return the measured force with the detrend and low-pass of :func:`predict_force`."""
    force = scipy.signal.detrend(np.asarray(force_n, dtype=np.float64), axis=0, type="linear")
    n = force.shape[0]
    f = np.fft.rfftfreq(n, 1.0 / fs_hz)
    return np.fft.irfft(
        np.fft.rfft(force, axis=0) * _lowpass_taper(f, lowpass_hz)[:, None], n=n, axis=0
    )


@dataclass(frozen=True)
class VarianceAccountedFor:
    """VAF of the measured force by the fit's prediction (:func:`variance_accounted_for`)."""

    per_axis: NDArray[np.float64]  # (3,) VAF of each force axis, 1 = perfect
    total: float  # over all three axes together
    lowpass_hz: float
    trim_s: float


def variance_accounted_for(
    fit: ImpedanceFit,
    displacement_m: NDArray[np.float64],
    force_n: NDArray[np.float64],
    fs_hz: float,
    *,
    lowpass_hz: float | None = None,
    trim_s: float = 0.5,
) -> VarianceAccountedFor:
    """Return VAF = 1 - var(F - F_pred) / var(F), both forces low-passed (module docstring).

    ``lowpass_hz`` defaults to the top of the fit band; ``trim_s`` is dropped at each end (less
    for short records).
    """
    lowpass_hz = fit.band_hz[1] if lowpass_hz is None else lowpass_hz
    measured = lowpass_force(force_n, fs_hz, lowpass_hz=lowpass_hz)
    predicted = predict_force(fit, displacement_m, fs_hz, lowpass_hz=lowpass_hz)
    trim = int(round(trim_s * fs_hz))
    if measured.shape[0] <= 4 * trim:
        trim = measured.shape[0] // 8
    keep = slice(trim, measured.shape[0] - trim)
    error = measured[keep] - predicted[keep]
    centred = measured[keep] - measured[keep].mean(axis=0)
    per_axis = 1.0 - np.var(error, axis=0) / np.var(centred, axis=0)
    total = 1.0 - float(np.sum(np.var(error, axis=0)) / np.sum(np.var(centred, axis=0)))
    return VarianceAccountedFor(per_axis, total, float(lowpass_hz), float(trim_s))


# --------------------------------------------------------------------------------------------
# stiffness ellipse


@dataclass(frozen=True)
class StiffnessEllipse:
    """Principal stiffnesses of the symmetric part of K (the elastic, conservative part).

    3-D: ``principal_n_per_m`` descending, ``axes[:, i]`` the unit direction of principal
    stiffness i (base frame). 2-D: the same for the horizontal xy block; ``orientation_rad`` is
    the angle of the major axis from x, in (-pi/2, pi/2]. The ellipse is the locus of the elastic
    force K_s u for unit displacements u (Mussa-Ivaldi et al. 1985).
    """

    principal_n_per_m: NDArray[np.float64]
    axes: NDArray[np.float64]
    planar_principal_n_per_m: NDArray[np.float64]
    planar_axes: NDArray[np.float64]
    orientation_rad: float
    positive_definite: bool
    asymmetry: float  # ||K - K^T||_F / ||K + K^T||_F

    def planar_outline(self, n_points: int = 181) -> NDArray[np.float64]:
        """(n, 2) points of the xy ellipse [N/m]."""
        angle = np.linspace(0.0, 2.0 * np.pi, n_points)
        unit = np.stack([np.cos(angle), np.sin(angle)])
        k_planar = self.planar_axes @ np.diag(self.planar_principal_n_per_m) @ self.planar_axes.T
        return (k_planar @ unit).T


def stiffness_ellipse(stiffness: NDArray[np.float64]) -> StiffnessEllipse:
    """Return the principal stiffnesses and axes of the symmetric part of K (3x3) [N/m]."""
    k = np.asarray(stiffness, dtype=np.float64)
    sym = 0.5 * (k + k.T)
    values, vectors = np.linalg.eigh(sym)
    order = np.argsort(values)[::-1]
    values, vectors = values[order], vectors[:, order]
    planar_values, planar_vectors = np.linalg.eigh(sym[:2, :2])
    planar_values, planar_vectors = planar_values[::-1], planar_vectors[:, ::-1]
    angle = float(np.arctan2(planar_vectors[1, 0], planar_vectors[0, 0]))
    if angle <= -np.pi / 2:
        angle += np.pi
    elif angle > np.pi / 2:
        angle -= np.pi
    asymmetry = float(np.linalg.norm(k - k.T) / max(np.linalg.norm(k + k.T), 1e-300))
    return StiffnessEllipse(
        values, vectors, planar_values, planar_vectors, angle, bool(values[-1] > 0), asymmetry
    )


def ground_truth_matrices(
    ground_truth: Mapping[str, Any] | None,
) -> dict[str, NDArray[np.float64]] | None:
    """Return the 3x3 K, B and I of a ground-truth dict by :data:`MATRIX_NAMES`.

    None when there is no ground truth or it lacks one of them as a 3x3 matrix.
    """
    if ground_truth is None:
        return None
    try:
        matrices = {
            name: np.asarray(ground_truth[name], dtype=np.float64) for name in MATRIX_NAMES
        }
    except (KeyError, TypeError, ValueError):
        return None
    if any(m.shape != (3, 3) for m in matrices.values()):
        return None
    return matrices


def relative_frobenius_error(estimate: NDArray[np.float64], truth: NDArray[np.float64]) -> float:
    """Return ``||estimate - truth||_F / ||truth||_F``."""
    truth = np.asarray(truth, dtype=np.float64)
    return float(np.linalg.norm(np.asarray(estimate) - truth) / np.linalg.norm(truth))


__all__ = [
    "ImpedanceFit",
    "RefinementResult",
    "StiffnessEllipse",
    "VarianceAccountedFor",
    "Weighting",
    "band_mask",
    "design_matrix",
    "fit_impedance",
    "ground_truth_matrices",
    "lowpass_force",
    "predict_force",
    "relative_frobenius_error",
    "stiffness_ellipse",
    "variance_accounted_for",
]
