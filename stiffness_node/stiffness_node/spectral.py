r"""Welch cross-spectral matrices and the 3x3 endpoint impedance Z(f) of a limb.

Imports no rclpy.

Conventions
-----------
* Cross-spectral matrix of channels ``u`` (columns of an (N, C) array)::

      G[k, i, j] = scale_k * mean_over_segments( conj(U_i(f_k)) * U_j(f_k) )

  i.e. ``G = E[conj(u) u^T]``, Hermitian in (i, j). This is ``scipy.signal.csd(u_i, u_j)``
  for the same window / nperseg / noverlap / detrend (one-sided density, [unit^2 / Hz]).
  MATLAB's ``cpsd(x, y)`` is the complex conjugate of this (it conjugates the second
  argument): its ``Gxx \ Gxy`` gives conj(Z), the viscous part with the wrong sign.
* Limb model (the sim_bridge ground truth): the force of the hand on the robot is
  ``F = -(I a + B v + K x)``. Here the output is ``y = -F`` and the impedance is defined by
  ``Y(f) = Z(f) X(f)``, ``Z(s) = I s^2 + B s + K``, ``s = j 2 pi f`` (time factor e^{+j 2 pi f t},
  numpy's FFT sign), so ``Re Z = K - w^2 I`` and ``Im Z = w B``: K positive definite and a
  positive imaginary part for a stable, dissipative limb. Rows of Z are force axes, columns
  displacement axes.
* H1 estimate: from ``G_xy = G_xx Z^T``, ``Z^T = G_xx^-1 G_xy``. (The thesis's H = G_xx^-1 G_xy is
  Z^T in this convention; for a symmetric Z the two agree.)
* Reference (instrumental-variable) estimate with the commanded offset r: noise on x (a
  compliant robot moved by the hand's own force, displacement measurement noise) is
  uncorrelated with r, so ``G_ry = G_rx Z^T`` holds without bias and ``Z^T = G_rx^-1 G_ry``.
* Only bins with f > 0 are returned (after detrending the DC bin carries no information).

Leakage correction (default on)
-------------------------------
Welch's H1 is biased and noisy at low f even without noise: a windowed segment of y = Z x is not
Z times the windowed x, because ``d/dt (w x) = w v + w' x``. For Z(s) = I s^2 + B s + K,
integration by parts over a segment whose window vanishes at both ends gives exactly::

    FFT(w y) = Z(jw) FFT(w x) - (B + 2 jw I) FFT(w' x) + I FFT(w'' x)

so the per-bin regression of Y_w on the 9 inputs [X_w, FFT(w' x), FFT(w'' x)], with free complex
coefficients for the two transient blocks, returns Z without leakage error (error-free for
noise-free data; approximately for any impedance smooth in f). This is still an H1 (least-squares,
x noise-free) estimate; with ``leakage_correction=False`` it is the textbook Gxx^-1 Gxy that
``tests/unit/test_spectral.py`` checks against scipy.signal.csd. The reference estimator uses
[R_w, FFT(w' r), FFT(w'' r)] as the 9 instruments. The correction needs a window that vanishes
smoothly at the segment ends (hann, blackman, ...), more than 9 segments, and a detrend that
leaves ``y_d - Z x_d`` a constant ("constant" or "none"; a constant only touches bins 0 and 1 of
a Hann window, so the band should start at bin 2 or above).

Random errors
-------------
For each output (force axis) j, the multiple coherence is ``gamma2_j = 1 - Gnn_jj / Gyy_jj`` with
the H1 residual spectrum ``Gnn = Gyy - Gya Gaa^-1 Gay`` (a: the regressors, x alone or x and its
transient channels with the leakage correction). Bendat & Piersol (Random Data, 4th ed.,
eq. 9.90) give the normalised random error of |Z| per bin as
``sqrt((1 - gamma2) / (2 gamma2 n))``; ``n`` here is the effective number of averages, the
number of segments divided by Welch's overlap factor ``1 + 2 sum_k (1 - k/n_d) rho_k^2``
(``rho_k``: window overlap correlation at lag k segments; 1.056 for Hann at 50 %).
The full covariance of a row of Z is ``Cov(Z_j., Z_l.) = Gnn[l, j] P / n`` with
``P = Gxx^-1`` (H1) or ``P = G_rx^-1 G_rr G_rx^-H`` (reference; with the correction the
leading 3x3 block of the same expression in the 9 regressors / instruments); ``Gnn`` is then the
residual spectrum of y - Z x for the estimate used. Neighbouring bins of a tapered window are
correlated (Hann: FFT coefficients of adjacent bins correlate by 2/3), so a fit that pools many
bins must multiply the variance it computes as if bins were independent by a bin factor (1.94
for Hann); see :func:`window_correlation_factors`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import NDArray

DETRENDS = ("constant", "linear", "none")


class Estimator(str, enum.Enum):
    """Which cross-spectra give Z: H1 (displacement as input) or the commanded reference."""

    H1 = "h1"
    REFERENCE = "reference"


@dataclass(frozen=True)
class WelchSettings:
    """Welch options; every one explicit. ``noverlap`` in samples."""

    nperseg: int
    noverlap: int
    window: str = "hann"
    detrend: str = "constant"

    def __post_init__(self) -> None:
        if not isinstance(self.nperseg, (int, np.integer)) or self.nperseg < 8:
            raise ValueError(f"nperseg={self.nperseg!r} must be an integer >= 8")
        if not 0 <= self.noverlap < self.nperseg:
            raise ValueError(f"noverlap={self.noverlap!r} must be in [0, nperseg={self.nperseg})")
        if self.detrend not in DETRENDS:
            raise ValueError(f"detrend={self.detrend!r} must be one of {DETRENDS}")
        scipy.signal.get_window(self.window, self.nperseg)  # raises ValueError for unknown windows

    @classmethod
    def from_overlap(
        cls, nperseg: int, overlap: float = 0.5, window: str = "hann", detrend: str = "constant"
    ) -> "WelchSettings":
        """Return the settings whose ``noverlap`` is the fraction ``overlap`` of ``nperseg``."""
        if not 0.0 <= overlap < 1.0:
            raise ValueError(f"{overlap=} must be in [0, 1)")
        return cls(int(nperseg), int(round(overlap * nperseg)), window, detrend)

    def n_segments(self, n_samples: int) -> int:
        """Return how many whole segments ``n_samples`` samples hold."""
        return (
            0
            if n_samples < self.nperseg
            else (n_samples - self.noverlap) // (self.nperseg - self.noverlap)
        )


def segment_spectra(
    u: NDArray[np.float64],
    fs_hz: float,
    settings: WelchSettings,
) -> tuple[NDArray[np.float64], NDArray[np.complex128]]:
    """Scaled FFTs of all Welch segments of all channels, computed once.

    Returns ``f_hz`` (nf,) and ``U`` (n_segments, nf, C), scaled so that
    ``mean_s conj(U[s, k, i]) U[s, k, j]`` is the one-sided cross-spectral density (scipy's csd
    scaling: ``2 / (fs sum(w^2))``, not doubled at DC and at Nyquist for even nperseg).
    """
    u = np.asarray(u, dtype=np.float64)
    if u.ndim != 2:
        raise ValueError(f"u.shape={u.shape} must be (N, channels)")
    segments = _detrended_segments(u, settings)
    window = scipy.signal.get_window(settings.window, settings.nperseg)
    spectra = np.fft.rfft(segments * window, axis=-1)  # (n_seg, C, nf)
    f_hz = np.fft.rfftfreq(settings.nperseg, 1.0 / fs_hz)
    return f_hz, np.swapaxes(spectra, 1, 2) * np.sqrt(_density_scale(window, fs_hz))[:, None]


def _density_scale(window: NDArray[np.float64], fs_hz: float) -> NDArray[np.float64]:
    """Per-bin factor of |FFT|^2 to a one-sided density (not doubled at DC and even Nyquist)."""
    n_bins = window.size // 2 + 1
    scale = np.full(n_bins, 2.0 / (fs_hz * np.sum(window**2)))
    scale[0] /= 2.0
    if window.size % 2 == 0:
        scale[-1] /= 2.0
    return scale


def cross_spectral_matrix(
    u: NDArray[np.float64],
    fs_hz: float,
    *,
    nperseg: int,
    noverlap: int | None = None,
    window: str = "hann",
    detrend: str = "constant",
) -> tuple[NDArray[np.float64], NDArray[np.complex128]]:
    """All cross-spectral densities of the channels of ``u`` (N, C) in one pass.

    ``G[k, i, j] == scipy.signal.csd(u[:, i], u[:, j], fs_hz, window, nperseg, noverlap,
    detrend=detrend)[1][k]`` (defaults as scipy's; ``noverlap=None`` means nperseg // 2).
    """
    settings = WelchSettings(
        nperseg, nperseg // 2 if noverlap is None else noverlap, window, detrend
    )
    f_hz, spectra = segment_spectra(u, fs_hz, settings)
    return f_hz, _average_cross(spectra)


def _average_cross(spectra: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """mean_s conj(U_s) U_s^T per bin: (n_seg, nf, C) -> (nf, C, C)."""
    by_bin = np.moveaxis(spectra, 0, 1)  # (nf, n_seg, C)
    return np.conj(np.swapaxes(by_bin, 1, 2)) @ by_bin / spectra.shape[0]


def window_correlation_factors(settings: WelchSettings, n_segments: int) -> tuple[float, float]:
    """Variance inflation factors of averaged cross-spectra: (overlap_factor, bin_factor).

    ``overlap_factor = 1 + 2 sum_k (1 - k / n_d) rho_k^2``, ``rho_k`` the correlation of the window
    with itself shifted by k segment steps (Welch 1967): the variance of an average of n_d
    overlapping segments is ``overlap_factor / n_d`` of one segment's.

    ``bin_factor = 1 + 2 sum_l rho_l^2``, ``rho_l = |DFT(w^2)[l]| / sum(w^2)``: windowed FFT
    coefficients of white noise l bins apart correlate by rho_l, products of two such (a
    cross-spectrum) by rho_l^2. A fit of few parameters over many bins pools neighbouring bins,
    so its variance computed as if bins were independent must be multiplied by this factor
    (1.94 for Hann, 1 for a rectangular window).
    """
    window = scipy.signal.get_window(settings.window, settings.nperseg)
    energy = np.sum(window**2)
    step = settings.nperseg - settings.noverlap
    overlap_factor = 1.0
    for k in range(1, n_segments):
        shift = k * step
        if shift >= settings.nperseg:
            break
        rho = np.dot(window[:-shift], window[shift:]) / energy
        overlap_factor += 2.0 * (1.0 - k / n_segments) * rho**2
    rho_bins = np.abs(np.fft.rfft(window**2))[1:] / energy
    bin_factor = 1.0 + 2.0 * float(np.sum(rho_bins**2))
    return float(overlap_factor), bin_factor


@dataclass(frozen=True)
class ImpedanceEstimate:
    """Nonparametric impedance and its random errors at the bins f > 0 (see module docstring).

    ``spectra`` is the cross-spectral matrix of the channels [regressors (``n_regressors``: x, and
    with the leakage correction its two transient blocks), y = -F (3), instruments (the reference
    estimator only)], so that later stages (fit refinement) can use any block.
    """

    f_hz: NDArray[np.float64]  # (nf,)
    impedance: NDArray[np.complex128]  # (nf, 3, 3) Z, rows force axes [N/m]
    impedance_std: NDArray[np.float64]  # (nf, 3, 3) std of each Z element [N/m]
    coherence: NDArray[np.float64]  # (nf, 3) multiple coherence per force axis
    relative_random_error: NDArray[np.float64]  # (nf, 3) Bendat & Piersol bound per force axis
    noise_spectrum: NDArray[np.complex128]  # (nf, 3, 3) Gnn of the residual (dof-corrected for H1)
    input_inverse_information: NDArray[np.complex128]  # (nf, 3, 3) P of the covariance formula
    spectra: NDArray[np.complex128]  # (nf, C, C)
    segment_spectra: NDArray[np.complex128]  # (n_seg, nf, C) scaled segment FFTs of those channels
    n_regressors: int
    n_averages: int
    overlap_factor: float
    bin_factor: float
    estimator: Estimator
    leakage_correction: bool
    settings: WelchSettings
    fs_hz: float

    @property
    def n_effective(self) -> float:
        """Effective number of averages, ``n_averages / overlap_factor``."""
        return self.n_averages / self.overlap_factor

    @property
    def frequency_resolution_hz(self) -> float:
        """Bin spacing fs / nperseg [Hz]."""
        return self.fs_hz / self.settings.nperseg

    def row_covariance(self) -> NDArray[np.complex128]:
        """(nf, 9, 9) covariance of vec(Z) (row-major: index 3 j + i for Z[j, i])."""
        return row_covariance(
            self.noise_spectrum, self.input_inverse_information, self.n_effective
        )


def row_covariance(
    noise: NDArray[np.complex128], inv_info: NDArray[np.complex128], n_effective: float
) -> NDArray[np.complex128]:
    """Cov(vec Z) = kron(Gnn^T, P) / n per bin (module docstring)."""
    gnn_t = np.swapaxes(noise, 1, 2)
    kron = gnn_t[:, :, None, :, None] * inv_info[:, None, :, None, :]
    return kron.reshape(-1, 9, 9) / n_effective


def _solve(a: NDArray[np.complex128], b: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """a^-1 b per bin; singular bins (no input power) fall back to least squares."""
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        pairs = zip(a, b, strict=True)
        return np.stack([np.linalg.lstsq(ak, bk, rcond=None)[0] for ak, bk in pairs])


def window_derivatives(
    window: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return w' and w'' [per sample] of a periodic window by spectral differentiation.

    Exact for windows that are sums of cosines (hann, blackman).
    """
    n = window.size
    jk = 2j * np.pi * np.fft.rfftfreq(n)
    spectrum = np.fft.rfft(window)
    if n % 2 == 0:
        spectrum[-1] = 0.0  # the Nyquist term has no odd derivative
    return np.fft.irfft(spectrum * jk, n=n), np.fft.irfft(spectrum * jk**2, n=n)


def _detrended_segments(u: NDArray[np.float64], settings: WelchSettings) -> NDArray[np.float64]:
    """(n_seg, C, nperseg) detrended Welch segments."""
    n_seg = settings.n_segments(u.shape[0])
    if n_seg < 1:
        raise ValueError(f"{u.shape[0]} samples are fewer than nperseg={settings.nperseg}")
    step = settings.nperseg - settings.noverlap
    segments = np.lib.stride_tricks.sliding_window_view(u, settings.nperseg, axis=0)[::step][
        :n_seg
    ]
    if settings.detrend != "none":
        segments = scipy.signal.detrend(segments, axis=-1, type=settings.detrend)
    return segments


def impedance_from_spectra(
    g: NDArray[np.complex128],
    n_seg: int,
    p: int,
    estimator: Estimator,
) -> tuple[
    NDArray[np.complex128], NDArray[np.complex128], NDArray[np.complex128], NDArray[np.float64]
]:
    """Return Z (nf, 3, 3), the residual spectrum, P and the multiple coherence.

    ``g`` are the averaged spectra of the channels [regressors (p), y (3), instruments (p,
    reference only)] of ``n_seg`` segments.
    """
    a_idx, y_blk = slice(0, p), slice(p, p + 3)
    gaa, gay, gyy, gya = (
        g[:, a_idx, a_idx],
        g[:, a_idx, y_blk],
        g[:, y_blk, y_blk],
        g[:, y_blk, a_idx],
    )
    zaug_t_h1 = _solve(gaa, gay)  # (nf, p, 3)
    gnn_h1 = gyy - gya @ zaug_t_h1
    gyy_diag = np.real(np.einsum("kjj->kj", gyy))
    coherence = np.clip(1.0 - np.real(np.einsum("kjj->kj", gnn_h1)) / gyy_diag, 0.0, 1.0)
    if estimator is Estimator.H1:
        zaug_t = zaug_t_h1
        # the residual of a p-input least-squares fit per bin has n_d - p degrees of freedom
        noise = gnn_h1 * (n_seg / (n_seg - p))
        inv_info = np.linalg.pinv(gaa, hermitian=True)[:, :3, :3]
    else:
        q_idx = slice(p + 3, 2 * p + 3)
        gqa, gqq, gqy = g[:, q_idx, a_idx], g[:, q_idx, q_idx], g[:, q_idx, y_blk]
        zaug_t = _solve(gqa, gqy)
        zc = np.conj(np.swapaxes(zaug_t, 1, 2))  # conj(Zaug) (nf, 3, p)
        noise = gyy - zc @ gay - gya @ zaug_t + zc @ gaa @ zaug_t
        gqa_inv = np.linalg.pinv(gqa)
        inv_info = (gqa_inv @ gqq @ np.conj(np.swapaxes(gqa_inv, 1, 2)))[:, :3, :3]
    return np.swapaxes(zaug_t[:, :3, :], 1, 2), noise, inv_info, coherence


def estimate_impedance(
    displacement_m: NDArray[np.float64],
    force_n: NDArray[np.float64],
    fs_hz: float,
    settings: WelchSettings,
    *,
    reference_m: NDArray[np.float64] | None = None,
    estimator: Estimator = Estimator.H1,
    leakage_correction: bool = True,
) -> ImpedanceEstimate:
    """Z(f) from displacement x (N, 3) [m] and the force of the hand on the robot F (N, 3) [N].

    ``estimator=Estimator.REFERENCE`` needs ``reference_m`` (N, 3), the commanded offset.
    ``leakage_correction`` adds the window-transient regressors (module docstring).
    """
    estimator = Estimator(estimator)
    x = np.asarray(displacement_m, dtype=np.float64)
    y = -np.asarray(force_n, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"displacement {x.shape} and force {y.shape} must both be (N, 3)")
    channels = [x, y]
    if estimator is Estimator.REFERENCE:
        if reference_m is None:
            raise ValueError("estimator='reference' needs reference_m")
        r = np.asarray(reference_m, dtype=np.float64)
        if r.shape != x.shape:
            raise ValueError(f"reference {r.shape} must match displacement {x.shape}")
        channels.append(r)
    window = scipy.signal.get_window(settings.window, settings.nperseg)
    if leakage_correction:
        if settings.detrend == "linear":
            raise ValueError(
                "leakage_correction needs detrend='constant' or 'none' (a linear "
                "detrend of y is not Z times the detrended x)"
            )
        if not window[0] <= 1e-3 * window.max():
            raise ValueError(
                f"leakage_correction needs a window that vanishes at the segment ends; "
                f"window={settings.window!r} does not (use hann)"
            )
    segments = _detrended_segments(np.hstack(channels), settings)  # (n_seg, 6 or 9, nperseg)
    n_seg = segments.shape[0]
    n_regressors = 9 if leakage_correction else 3
    if n_seg < n_regressors + 2:
        raise ValueError(
            f"only {n_seg} Welch segments of nperseg={settings.nperseg}; need >= "
            f"{n_regressors + 2} (use a shorter nperseg or a longer trial)"
        )
    f_all = np.fft.rfftfreq(settings.nperseg, 1.0 / fs_hz)
    scale = _density_scale(window, fs_hz)

    def tapered(idx: slice, taper: NDArray[np.float64]) -> NDArray[np.complex128]:
        return np.swapaxes(np.fft.rfft(segments[:, idx] * taper, axis=-1), 1, 2)

    x_idx, y_idx, r_idx = slice(0, 3), slice(3, 6), slice(6, 9)
    tapers = [window, *window_derivatives(window)] if leakage_correction else [window]
    blocks = [tapered(x_idx, t) for t in tapers] + [tapered(y_idx, window)]
    if estimator is Estimator.REFERENCE:
        blocks += [tapered(r_idx, t) for t in tapers]
    spectra_segments = np.concatenate(blocks, axis=2)[:, 1:] * np.sqrt(scale[1:])[:, None]
    g = _average_cross(spectra_segments)
    f_hz = f_all[1:]
    p = n_regressors
    overlap_factor, bin_factor = window_correlation_factors(settings, n_seg)
    n_eff = n_seg / overlap_factor

    impedance, noise, inv_info, coherence = impedance_from_spectra(g, n_seg, p, estimator)
    noise_diag = np.real(np.einsum("kjj->kj", noise))
    info_diag = np.real(np.einsum("kii->ki", inv_info))
    impedance_std = np.sqrt(
        np.clip(noise_diag[:, :, None] * info_diag[:, None, :], 0.0, None) / n_eff
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_err = np.sqrt((1.0 - coherence) / (2.0 * coherence * n_eff))
    return ImpedanceEstimate(
        f_hz=f_hz,
        impedance=impedance,
        impedance_std=impedance_std,
        coherence=coherence,
        relative_random_error=np.where(np.isfinite(rel_err), rel_err, np.inf),
        noise_spectrum=noise,
        input_inverse_information=inv_info,
        spectra=g,
        segment_spectra=spectra_segments,
        n_regressors=p,
        n_averages=n_seg,
        overlap_factor=overlap_factor,
        bin_factor=bin_factor,
        estimator=estimator,
        leakage_correction=leakage_correction,
        settings=settings,
        fs_hz=float(fs_hz),
    )


__all__ = [
    "Estimator",
    "ImpedanceEstimate",
    "WelchSettings",
    "cross_spectral_matrix",
    "estimate_impedance",
    "impedance_from_spectra",
    "row_covariance",
    "segment_spectra",
    "window_correlation_factors",
    "window_derivatives",
]
