"""stiffness_node.fit: I-B-K recovery on a cross-coupled limb (tests/stiffness_synthetic.py),
symmetric constraint, refinement, honest error bars, VAF and the stiffness ellipse."""

import numpy as np
import pytest
from stiffness_synthetic import B_TRUE, I_TRUE, K_TRUE, synthetic_trial

from stiffness_node import fit, spectral

FS = 500.0
TRUTH = {"stiffness": K_TRUE, "viscosity": B_TRUE, "inertia": I_TRUE}


def estimate_of(seed=0, duration_s=45.0, **kwargs):
    x, force, _ = synthetic_trial(seed, duration_s=duration_s, **kwargs)
    return spectral.estimate_impedance(x, force, FS, spectral.WelchSettings(1000, 500)), x, force


def errors(result):
    return {
        name: fit.relative_frobenius_error(m, TRUTH[name]) for name, m in result.matrices().items()
    }


@pytest.mark.parametrize("symmetric", [False, True])
def test_noise_free_limb_is_recovered_exactly(symmetric):
    estimate, _, _ = estimate_of(duration_s=30)
    result = fit.fit_impedance(estimate, band_hz=(1.0, 20.0), symmetric=symmetric)
    assert max(errors(result).values()) < 1e-3
    if symmetric:
        for m in result.matrices().values():
            np.testing.assert_array_equal(m, m.T)


def test_noisy_limb_within_targets_and_error_bars_hold_the_truth():
    estimate, x, force = estimate_of(seed=4, force_noise_n=0.5)
    result = fit.fit_impedance(estimate)
    e = errors(result)
    assert e["stiffness"] < 0.10 and e["viscosity"] < 0.05 and e["inertia"] < 0.05
    for name, m in result.matrices().items():
        sigma = result.standard_errors()[name]
        assert np.all(sigma > 0)
        assert np.mean(np.abs(m - TRUTH[name]) <= 3 * sigma) >= 0.85
    assert 0.8 < result.chi2_per_dof < 1.6
    assert fit.stiffness_ellipse(result.stiffness).positive_definite


def test_error_bars_are_calibrated_over_seeds():
    """z-scores (estimate - truth) / std over seeds: their std is about 1 (not 0.5, not 2)."""
    z = []
    for seed in range(8):
        estimate, _, _ = estimate_of(seed=10 + seed, duration_s=30, force_noise_n=0.5)
        result = fit.fit_impedance(estimate, jackknife_groups=15)
        z.append(
            (result.theta - result.theta_for(K_TRUE, B_TRUE, I_TRUE))
            / np.sqrt(np.diag(result.covariance))
        )
    spread = np.sqrt(np.mean(np.square(z)))
    assert 0.6 < spread < 1.4


def test_uniform_weighting_gives_wider_error_bars_than_coherence_weighting():
    estimate, _, _ = estimate_of(seed=5, force_noise_n=0.5)
    weighted = fit.fit_impedance(estimate, weighting="coherence")
    uniform = fit.fit_impedance(estimate, weighting="uniform")
    assert errors(uniform)["stiffness"] < 0.2
    # uniform weights let the large high-frequency |Z| dominate: K is less certain
    assert np.sum(uniform.stiffness_std**2) > np.sum(weighted.stiffness_std**2)


def test_refinement_lowers_its_cost_and_keeps_accuracy():
    estimate, _, _ = estimate_of(seed=6, duration_s=30, force_noise_n=0.5)
    linear = fit.fit_impedance(estimate, symmetric=True)
    refined = fit.fit_impedance(estimate, symmetric=True, refine=True, refine_max_evaluations=3000)
    assert refined.refinement is not None
    assert refined.refinement.cost_final <= refined.refinement.cost_initial
    assert errors(refined)["stiffness"] < 1.5 * errors(linear)["stiffness"] + 0.01
    with pytest.raises(ValueError, match="h1"):
        x, force, x_true = synthetic_trial(0, duration_s=30)
        iv = spectral.estimate_impedance(
            x,
            force,
            FS,
            spectral.WelchSettings(1000, 500),
            reference_m=x_true,
            estimator="reference",
        )
        fit.fit_impedance(iv, refine=True)


def test_vaf_is_one_without_noise_and_lower_with_noise():
    estimate, x, force = estimate_of(duration_s=30)
    result = fit.fit_impedance(estimate)
    vaf = fit.variance_accounted_for(result, x, force, FS)
    assert vaf.total > 0.999 and np.all(vaf.per_axis > 0.999)
    # a truncated (non-periodic) record: the trimmed ends keep the spectral derivatives honest
    cut = slice(1234, 1234 + 9000)
    assert fit.variance_accounted_for(result, x[cut], force[cut], FS).total > 0.99
    rng = np.random.default_rng(0)
    noisy = force + 20.0 * rng.standard_normal(force.shape)
    assert fit.variance_accounted_for(result, x, noisy, FS).total < 0.99


def test_predicted_force_matches_the_time_domain_model():
    estimate, x, force = estimate_of(duration_s=30)
    result = fit.fit_impedance(estimate)
    predicted = fit.predict_force(result, x, FS, lowpass_hz=40.0)
    np.testing.assert_allclose(
        predicted[500:-500], (force - force.mean(axis=0))[500:-500], atol=0.02 * force.std()
    )


def test_stiffness_ellipse_of_a_known_matrix():
    angle = np.radians(30)
    rot = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    k = rot @ np.diag([400.0, 100.0, 250.0]) @ rot.T + np.array([[0, 5, 0], [-5, 0, 0], [0, 0, 0]])
    ellipse = fit.stiffness_ellipse(k)
    np.testing.assert_allclose(ellipse.principal_n_per_m, [400, 250, 100])
    np.testing.assert_allclose(ellipse.planar_principal_n_per_m, [400, 100])
    assert ellipse.orientation_rad == pytest.approx(angle)
    assert ellipse.positive_definite and ellipse.asymmetry > 0
    outline = ellipse.planar_outline()
    np.testing.assert_allclose(np.linalg.norm(outline, axis=1).max(), 400, rtol=1e-3)
    assert not fit.stiffness_ellipse(np.diag([1.0, -1.0, 1.0])).positive_definite


def test_fit_rejects_a_band_without_bins():
    estimate, _, _ = estimate_of(duration_s=30)
    with pytest.raises(ValueError, match="bins"):
        fit.fit_impedance(estimate, band_hz=(5.0, 5.4))
    with pytest.raises(ValueError, match="fmin"):
        fit.fit_impedance(estimate, band_hz=(5.0, 1.0))
