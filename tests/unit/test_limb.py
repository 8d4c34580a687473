"""The hand (sim_bridge.limb): the impedance force against its analytic frequency response.

K - w^2 I + j w B (all nine entries), defaults, drift and noise statistics, seeding, ground truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal

from sim_bridge.limb import CONVENTION, DEFAULT_LIMB, HumanLimb, LimbImpedance, ground_truth

ISSUE_K = np.array([[300, -60, 20], [-60, 150, 15], [20, 15, 200]], dtype=float)
ISSUE_I = np.array([[1.5, -0.4, 0.05], [-0.4, 1.2, 0], [0.05, 0, 1.0]])


def test_defaults_are_the_issues_cross_coupled_values():
    np.testing.assert_array_equal(DEFAULT_LIMB.stiffness, ISSUE_K)
    np.testing.assert_array_equal(DEFAULT_LIMB.inertia, ISSUE_I)
    np.testing.assert_allclose(DEFAULT_LIMB.viscosity, 0.05 * ISSUE_K + 2 * np.eye(3), atol=1e-15)
    with pytest.raises(ValueError):
        DEFAULT_LIMB.stiffness[0, 0] = 1.0  # frozen, arrays included


@pytest.mark.parametrize("frequency_hz", [0.3, 2.0, 7.0, 20.0])
@pytest.mark.parametrize("axis", range(3))
def test_force_on_a_sinusoid_has_the_amplitude_and_phase_of_the_dynamic_stiffness(
    frequency_hz, axis
):
    amplitude_m = 0.004
    w = 2 * np.pi * frequency_hz
    t = np.arange(0, 4.0 / frequency_hz, 1e-4 / frequency_hz)  # four whole cycles
    direction = np.eye(3)[axis]
    x = amplitude_m * np.sin(w * t)[:, None] * direction
    v = amplitude_m * w * np.cos(w * t)[:, None] * direction
    a = -amplitude_m * w**2 * np.sin(w * t)[:, None] * direction
    force = DEFAULT_LIMB.force(x, v, a)
    # F_i = Re(c_i e^{jwt}) fitted by least squares on cos / sin: an independent phasor estimate
    basis = np.column_stack([np.cos(w * t), -np.sin(w * t)])
    coefficients, *_ = np.linalg.lstsq(basis, force, rcond=None)
    phasor = coefficients[0] + 1j * coefficients[1]
    # x = Re(-j A e^{jwt}) and F = -Z x: F = Re(j A Z e^{jwt})
    expected = 1j * amplitude_m * DEFAULT_LIMB.dynamic_stiffness(frequency_hz)[:, axis]
    Z = (
        ISSUE_K[:, axis]
        - w**2 * ISSUE_I[:, axis]
        + 1j * w * (0.05 * ISSUE_K + 2 * np.eye(3))[:, axis]
    )
    np.testing.assert_allclose(
        expected, 1j * amplitude_m * Z, rtol=1e-12
    )  # K - w^2 I + j w B by hand
    np.testing.assert_allclose(np.abs(phasor), np.abs(expected), rtol=1e-9, atol=1e-12)
    nonzero = np.abs(expected) > 1e-9
    np.testing.assert_allclose(np.angle(phasor[nonzero] / expected[nonzero]), 0.0, atol=1e-9)


def test_static_force_opposes_the_displacement_with_the_cross_coupling():
    x = np.array([0.01, 0.0, 0.0])
    force = DEFAULT_LIMB.force(x, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(
        force, [-3.0, 0.6, -0.2]
    )  # -K[:, 0] * 0.01: y is pulled the other way
    assert force @ x < 0  # a restoring force


def test_force_broadcasts_over_leading_axes():
    rng = np.random.default_rng(0)
    x, v, a = rng.normal(size=(3, 5, 4, 3))
    force = DEFAULT_LIMB.force(x, v, a)
    assert force.shape == (5, 4, 3)
    np.testing.assert_allclose(
        force[2, 1], -(ISSUE_I @ a[2, 1] + DEFAULT_LIMB.viscosity @ v[2, 1] + ISSUE_K @ x[2, 1])
    )


def test_impedance_takes_flat_row_major_lists_and_refuses_bad_matrices():
    flat = LimbImpedance(ISSUE_I.ravel().tolist(), np.eye(3), ISSUE_K.ravel().tolist())
    np.testing.assert_array_equal(flat.stiffness, ISSUE_K)
    for bad in (np.eye(2), [1.0] * 8, [[np.nan, 0, 0], [0, 1, 0], [0, 0, 1]]):
        with pytest.raises(ValueError, match="stiffness"):
            LimbImpedance(ISSUE_I, np.eye(3), bad)


def run(limb: HumanLimb, n: int, position=None):
    zeros = np.zeros(3)
    position = zeros if position is None else position
    forces = [limb.step(position, zeros, zeros) for _ in range(n)]
    return (
        np.array([getattr(f, name) for f in forces]) for name in ("impedance", "true", "measured")
    )


def test_before_start_only_drift_and_noise_after_start_the_spring_from_the_rest_position():
    limb = HumanLimb(period_s=0.002, force_noise_std_n=0.5, force_drift_rms_n=0.3, seed=3)
    impedance, true, measured = run(limb, 10, position=np.array([0.6, 0.1, 0.4]))
    np.testing.assert_array_equal(impedance, 0.0)
    assert np.all(true != 0.0) and np.all(measured != true)
    limb.start([0.6, 0.0, 0.4])
    forces = limb.step([0.6, 0.1, 0.4], np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(forces.impedance, -ISSUE_K[:, 1] * 0.1)
    np.testing.assert_allclose(forces.true, forces.impedance + limb.drift)


def test_noise_is_white_with_its_std_and_drift_is_band_limited_with_its_rms():
    period_s, cutoff_hz = 0.001, 5.0
    limb = HumanLimb(
        period_s=period_s,
        force_noise_std_n=0.5,
        force_drift_rms_n=0.3,
        drift_bandwidth_hz=cutoff_hz,
        seed=1,
    )
    _, true, measured = run(limb, 60_000)
    noise, drift = measured - true, true
    assert np.std(noise, axis=0) == pytest.approx([0.5] * 3, rel=0.02)
    assert np.sqrt(np.mean(drift**2, axis=0)) == pytest.approx([0.3] * 3, rel=0.1)
    f, noise_psd = scipy.signal.welch(noise[:, 0], fs=1 / period_s, nperseg=1024)
    _, drift_psd = scipy.signal.welch(drift[:, 0], fs=1 / period_s, nperseg=4096)
    assert np.max(noise_psd) / np.min(noise_psd[1:]) < 3  # flat (white)
    f_drift = np.fft.rfftfreq(4096, period_s)
    # second-order low-pass: the power above ten times the cut-off is a tiny share
    assert drift_psd[f_drift > 10 * cutoff_hz].sum() < 1e-3 * drift_psd.sum()
    np.testing.assert_allclose(np.corrcoef(noise.T), np.eye(3), atol=0.03)  # independent axes


def test_streams_are_seeded_and_independent_of_each_others_level():
    a = HumanLimb(force_noise_std_n=0.5, force_drift_rms_n=0.3, seed=7)
    b = HumanLimb(force_noise_std_n=0.5, force_drift_rms_n=0.3, seed=7)
    quiet = HumanLimb(force_noise_std_n=0.0, force_drift_rms_n=0.3, seed=7)
    other = HumanLimb(force_noise_std_n=0.5, force_drift_rms_n=0.3, seed=8)
    (_, true_a, measured_a), (_, _, measured_b) = run(a, 2000), run(b, 2000)
    _, true_quiet, measured_quiet = run(quiet, 2000)
    _, _, measured_other = run(other, 2000)
    np.testing.assert_array_equal(measured_a, measured_b)
    np.testing.assert_array_equal(
        true_a, true_quiet
    )  # the drift does not depend on the noise level
    np.testing.assert_array_equal(measured_quiet, true_quiet)
    assert not np.allclose(measured_a, measured_other)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(force_noise_std_n=-1.0), "force_noise_std_n"),
        (dict(force_drift_rms_n=np.inf), "force_drift_rms_n"),
        (dict(drift_bandwidth_hz=0.0), "drift_bandwidth_hz"),
        (dict(period_s=0.0), "period_s"),
    ],
)
def test_invalid_limb_parameters_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HumanLimb(**kwargs)


def test_ground_truth_has_the_contract_keys_and_is_json():
    limb = HumanLimb(period_s=0.002, force_noise_std_n=0.5, force_drift_rms_n=0.3)
    truth = json.loads(json.dumps(ground_truth(limb, 0.0, 0, 0.002)))
    assert truth["convention"] == CONVENTION and truth["rest_position"] is None
    assert truth["stiffness"] == ISSUE_K.tolist() and truth["inertia"] == ISSUE_I.tolist()
    np.testing.assert_allclose(truth["viscosity"], DEFAULT_LIMB.viscosity)
    assert (
        truth["force_noise_std"],
        truth["force_drift_std"],
        truth["position_noise_std"],
        truth["seed"],
        truth["period_s"],
    ) == (0.5, 0.3, 0.0, 0, 0.002)
    limb.start([0.6, 0.0, 0.45])
    assert ground_truth(limb, 0.0, 0, 0.002, extra_key=1)["rest_position"] == [0.6, 0.0, 0.45]
