"""stiffness_node.spectral: scipy.signal.csd as the oracle of the cross-spectral matrix, the
conjugation convention (sign of the viscous part), H1 / reference estimates of a cross-coupled
limb simulated in tests/stiffness_synthetic.py."""

import numpy as np
import pytest
import scipy.signal
from stiffness_synthetic import B_TRUE, I_TRUE, K_TRUE, synthetic_trial

from stiffness_node import spectral

FS = 500.0


def true_impedance(f_hz):
    w = 2 * np.pi * f_hz[:, None, None]
    return K_TRUE - w**2 * I_TRUE + 1j * w * B_TRUE


@pytest.mark.parametrize(
    "window, nperseg, noverlap, detrend",
    [
        ("hann", 256, None, "constant"),
        ("hamming", 300, 100, "linear"),
        ("boxcar", 128, 0, "none"),
        ("blackman", 257, 128, "constant"),
    ],
)
def test_cross_spectral_matrix_equals_scipy_csd(window, nperseg, noverlap, detrend):
    rng = np.random.default_rng(1)
    u = rng.standard_normal((5000, 4)).cumsum(axis=0) * 0.1 + rng.standard_normal((5000, 4))
    f, g = spectral.cross_spectral_matrix(
        u, FS, nperseg=nperseg, noverlap=noverlap, window=window, detrend=detrend
    )
    for i in range(4):
        for j in range(4):
            f_ref, p_ref = scipy.signal.csd(
                u[:, i],
                u[:, j],
                FS,
                window=window,
                nperseg=nperseg,
                noverlap=noverlap,
                detrend=detrend if detrend != "none" else False,
            )
            np.testing.assert_allclose(f, f_ref)
            np.testing.assert_allclose(
                g[:, i, j], p_ref, rtol=1e-10, atol=1e-12 * np.abs(p_ref).max()
            )
    np.testing.assert_allclose(g, np.conj(np.swapaxes(g, 1, 2)))  # Hermitian


def test_convention_sign_of_viscous_part_on_a_damper():
    """y = B v: the imaginary part of Z must be +w B (MATLAB's cpsd convention gives -w B)."""
    rng = np.random.default_rng(2)
    n = 40000
    f = np.fft.rfftfreq(n, 1 / FS)
    spec = (rng.standard_normal((f.size, 3)) + 1j * rng.standard_normal((f.size, 3))) * (
        (f > 0.5) & (f < 30)
    )[:, None]
    x = np.fft.irfft(spec, n=n, axis=0)
    v = np.fft.irfft(spec * 2j * np.pi * f[:, None], n=n, axis=0)
    damping = np.diag([10.0, 20.0, 30.0])
    force = -v @ damping.T
    est = spectral.estimate_impedance(
        x, force, FS, spectral.WelchSettings(1000, 500), leakage_correction=False
    )
    band = (est.f_hz > 2) & (est.f_hz < 25)
    w = 2 * np.pi * est.f_hz[band]
    diag = np.einsum("kii->ki", est.impedance[band])
    np.testing.assert_allclose(
        diag.imag / w[:, None], np.broadcast_to([10, 20, 30], diag.shape), rtol=0.05
    )
    assert np.all(np.abs(diag.real) < 0.1 * diag.imag)


def test_h1_without_correction_is_gxx_inverse_gxy_transposed():
    x, force, _ = synthetic_trial(0, duration_s=20)
    settings = spectral.WelchSettings(500, 250)
    est = spectral.estimate_impedance(x, force, FS, settings, leakage_correction=False)
    f, g = spectral.cross_spectral_matrix(np.hstack([x, -force]), FS, nperseg=500, noverlap=250)
    z_ref = np.swapaxes(np.linalg.solve(g[1:, :3, :3], g[1:, :3, 3:]), 1, 2)
    np.testing.assert_allclose(est.impedance, z_ref, rtol=1e-9)


def test_leakage_corrected_h1_recovers_cross_coupled_limb_without_noise():
    x, force, _ = synthetic_trial(0, duration_s=30)
    est = spectral.estimate_impedance(x, force, FS, spectral.WelchSettings(1000, 500))
    band = (est.f_hz >= 1) & (est.f_hz <= 19)
    z_true = true_impedance(est.f_hz[band])
    error = np.abs(est.impedance[band] - z_true).max(axis=(1, 2)) / np.abs(z_true).max(axis=(1, 2))
    assert error.max() < 1e-3
    # the plain H1 has leakage errors of a few percent at low frequencies: the correction matters
    plain = spectral.estimate_impedance(
        x, force, FS, spectral.WelchSettings(1000, 500), leakage_correction=False
    )
    plain_error = np.abs(plain.impedance[band] - z_true).max(axis=(1, 2)) / np.abs(z_true).max(
        axis=(1, 2)
    )
    assert plain_error.max() > 0.02
    assert est.coherence[band].min() > 0.999


def test_reference_estimate_removes_displacement_noise_bias():
    x_noisy, force, x_true = synthetic_trial(
        1, duration_s=45, force_noise_n=0.2, displacement_noise_m=1.5e-3
    )
    settings = spectral.WelchSettings(1000, 500)
    h1 = spectral.estimate_impedance(x_noisy, force, FS, settings)
    iv = spectral.estimate_impedance(
        x_noisy, force, FS, settings, reference_m=x_true, estimator=spectral.Estimator.REFERENCE
    )
    band = (h1.f_hz >= 2) & (h1.f_hz <= 19)
    z_true = true_impedance(h1.f_hz[band])

    def diag_bias(est):
        diagonal = np.einsum("kii->ki", est.impedance[band])
        return np.median(np.abs(diagonal / np.einsum("kii->ki", z_true)))

    assert diag_bias(h1) < 0.95  # H1 is attenuated by the input noise
    assert abs(diag_bias(iv) - 1) < 0.03  # the reference estimate is not


def test_random_error_bounds_follow_bendat_piersol():
    x, force, _ = synthetic_trial(2, duration_s=45, force_noise_n=2.0)
    est = spectral.estimate_impedance(x, force, FS, spectral.WelchSettings(1000, 500))
    c = est.coherence
    np.testing.assert_allclose(
        est.relative_random_error, np.sqrt((1 - c) / (2 * c * est.n_effective))
    )
    # Welch overlap factor for Hann at 50 %: 1 + 2 (1 - 1/n) (1/6)^2
    assert est.overlap_factor == pytest.approx(1 + 2 * (1 - 1 / est.n_averages) / 36, rel=1e-3)
    assert est.bin_factor == pytest.approx(1 + 2 * (4 / 9 + 1 / 36), rel=1e-6)


def test_window_derivatives_are_exact_for_hann():
    n = 64
    window = scipy.signal.get_window("hann", n)
    d1, d2 = spectral.window_derivatives(window)
    t = np.arange(n)
    np.testing.assert_allclose(d1, 0.5 * (2 * np.pi / n) * np.sin(2 * np.pi * t / n), atol=1e-12)
    np.testing.assert_allclose(
        d2, 0.5 * (2 * np.pi / n) ** 2 * np.cos(2 * np.pi * t / n), atol=1e-12
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(nperseg=4, noverlap=0), "nperseg"),
        (dict(nperseg=100, noverlap=100), "noverlap"),
        (dict(nperseg=100, noverlap=50, detrend="quadratic"), "detrend"),
        (dict(nperseg=100, noverlap=50, window="nonsense"), "nonsense"),
    ],
)
def test_settings_are_validated(kwargs, match):
    with pytest.raises(ValueError, match=match):
        spectral.WelchSettings(**kwargs)


def test_estimate_rejects_bad_input():
    x, force, _ = synthetic_trial(0, duration_s=5)
    with pytest.raises(ValueError, match="segments"):
        spectral.estimate_impedance(x, force, FS, spectral.WelchSettings(1000, 500))
    with pytest.raises(ValueError, match="vanishes"):
        spectral.estimate_impedance(x, force, FS, spectral.WelchSettings(100, 0, window="boxcar"))
    with pytest.raises(ValueError, match="reference_m"):
        spectral.estimate_impedance(
            x, force, FS, spectral.WelchSettings(100, 50), estimator="reference"
        )
