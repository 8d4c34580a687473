"""The perturbation signal: band, stop band, amplitude, seeding, independence, checks, schedule.

Spectral checks use scipy.signal.welch (Hann, 50 % overlap) with a resolution of about cutoff/8:
one 45 s realisation of the flat-in-expectation signal then varies about +-0.5 dB between the
in-band bins (at most 1.23 dB over 30 seeds), so +-1.5 dB is the flatness bound. The band is taken
from 2 bins (window leakage of the zeroed DC bin) to 0.8 x cutoff (the window's main lobe at the
edge).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal
from scipy.spatial.transform import Rotation
from urdf_oracle import URDF

from iiwa_common.kinematics import KUKA_JOINT_SIGN, iiwa14_flange_model
from stiffness_node.perturbation import (
    PerturbationNodeConfig,
    PerturbationSchedule,
    PerturbationSpec,
    Phase,
    following_bandwidth,
    full_amplitude_mask,
    joint_velocity_demand,
    perturbation_signal,
)

FLATNESS_DB = 1.5
STOP_BAND_DB = -20.0
# (cutoff_hz, sample_rate_hz): the default, the thesis's example, a low cutoff at the FRI rate
SPECS = [
    PerturbationSpec(),
    PerturbationSpec(cutoff_hz=5.0, sample_rate_hz=50.0),
    PerturbationSpec(cutoff_hz=5.0, seed=7),
]
IDS = ["15Hz@500", "thesis_5Hz@50", "5Hz@500"]


def welch_db(spec: PerturbationSpec, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    nperseg = int(2 ** np.floor(np.log2(8 * spec.sample_rate_hz / spec.cutoff_hz)))
    f, pxx = signal.welch(x, fs=spec.sample_rate_hz, window="hann", nperseg=nperseg, axis=0)
    return f, 10 * np.log10(pxx)


@pytest.mark.parametrize("spec", SPECS, ids=IDS)
def test_spectrum_is_flat_in_the_band_and_20_db_down_an_octave_above(spec):
    _, offset = perturbation_signal(spec)
    f, psd_db = welch_db(spec, offset)
    band = (f >= 2 * f[1]) & (f <= 0.8 * spec.cutoff_hz)
    assert band.sum() >= 3
    level_db = psd_db[band].mean(axis=0)
    assert np.all(np.abs(psd_db[band] - level_db) <= FLATNESS_DB)
    assert np.all(psd_db[f >= 2 * spec.cutoff_hz] - level_db <= STOP_BAND_DB)
    # the in-band level is where the requested power is: rms^2 spread over the band [m^2/Hz]
    expected_db = 10 * np.log10(spec.rms_m**2 / spec.cutoff_hz)
    assert np.allclose(level_db, expected_db, atol=1.0)


@pytest.mark.parametrize("spec", SPECS, ids=IDS)
def test_rms_of_the_full_amplitude_part_is_the_request_per_axis(spec):
    _, offset = perturbation_signal(spec)
    rms = np.sqrt(np.mean(offset[full_amplitude_mask(spec)] ** 2, axis=0))
    assert np.allclose(rms, spec.rms_m, rtol=0.02)


def test_peak_scaling_sets_the_largest_offset_per_axis():
    spec = PerturbationSpec(peak_m=2e-3)
    _, offset = perturbation_signal(spec)
    assert np.allclose(np.abs(offset).max(axis=0), 2e-3)


def test_time_base_fades_and_zero_mean():
    spec = PerturbationSpec(duration_s=10.0, fade_s=0.5)
    t, offset = perturbation_signal(spec)
    assert t.shape == (5000,) and offset.shape == (5000, 3)
    assert np.allclose(np.diff(t), 1 / 500) and t[0] == 0.0
    assert np.all(offset[0] == 0) and np.all(offset[-1] == 0)
    # the fade ramps up: the first 50 ms are far below full amplitude
    assert np.abs(offset[:25]).max() < 0.1 * spec.rms_m
    assert np.all(np.abs(offset.mean(axis=0)) < 0.05 * spec.rms_m)


def test_the_seed_reproduces_the_signal_and_another_seed_changes_it():
    _, a = perturbation_signal(PerturbationSpec(seed=3, duration_s=10))
    _, b = perturbation_signal(PerturbationSpec(seed=3, duration_s=10))
    _, c = perturbation_signal(PerturbationSpec(seed=4, duration_s=10))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_axes_are_independent_streams():
    spec = PerturbationSpec()
    _, offset = perturbation_signal(spec)
    correlation = np.corrcoef(offset.T)
    off_diagonal = correlation[~np.eye(3, dtype=bool)]
    # N ~ 2 x cutoff x duration = 1350 independent samples: |r| ~ 0.03 for independent axes
    assert np.all(np.abs(off_diagonal) < 0.1)


def test_disabled_axes_are_zero_and_leave_the_others_unchanged():
    _, all_axes = perturbation_signal(PerturbationSpec(duration_s=10))
    _, x_and_z = perturbation_signal(PerturbationSpec(duration_s=10, axes=("z", "x")))
    assert np.all(x_and_z[:, 1] == 0)
    np.testing.assert_array_equal(x_and_z[:, [0, 2]], all_axes[:, [0, 2]])


@pytest.mark.parametrize(
    "changes, name",
    [
        ({"cutoff_hz": 0.0}, "cutoff_hz"),
        ({"cutoff_hz": 250.0}, "Nyquist"),
        ({"cutoff_hz": float("nan")}, "cutoff_hz"),
        ({"sample_rate_hz": 0.5}, "sample_rate_hz"),
        ({"rms_m": 0.0}, "rms_m"),
        ({"rms_m": 1.0}, "rms_m"),
        ({"peak_m": -1e-3}, "peak_m"),
        ({"duration_s": 0.0}, "duration_s"),
        ({"fade_s": -1.0}, "fade_s"),
        ({"fade_s": 22.5}, "fade_s"),
        ({"axes": ("x", "w")}, "axes"),
        ({"axes": ()}, "axes"),
        ({"axes": ("x", "x")}, "axes"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"seed": True}, "seed"),
        ({"duration_s": "long"}, "duration_s"),
        ({"axes": "xyz"}, "axes"),
        ({"cutoff_hz": 0.2, "duration_s": 45.0}, "bins in the band"),
    ],
)
def test_invalid_specs_are_refused_with_the_parameter_name(changes, name):
    with pytest.raises(ValueError, match=name):
        PerturbationSpec(**changes)


@pytest.mark.parametrize(
    "changes, name",
    [
        ({"nominal_source": "guess"}, "nominal_source"),
        ({"end_action": "explode"}, "end_action"),
        ({"nominal_position": (0.0, 1.0)}, "nominal_position"),
        ({"nominal_orientation": (0.0, 0.0, 0.0, 0.0)}, "nominal_orientation"),
        ({"start_delay_s": -1.0}, "start_delay_s"),
        ({"hold_s": float("inf")}, "hold_s"),
        ({"qos_depth": 0}, "qos_depth"),
        ({"start_timeout_s": 0.0}, "start_timeout_s"),
        ({"wait_for_subscribers": -1}, "wait_for_subscribers"),
        ({"frame_id": ""}, "frame_id"),
        ({"diagnostics_rate_hz": 100.0}, "diagnostics_rate_hz"),
        ({"cutoff_hz": -5.0}, "cutoff_hz"),
        ({"nominal_position": (0.0, float("nan"), 0.5)}, "nominal_position"),
        ({"robot_lead_periods": 101}, "robot_lead_periods"),
        ({"clock_source": "wall"}, "clock_source"),
    ],
)
def test_invalid_node_configs_are_refused_with_the_parameter_name(changes, name):
    with pytest.raises(ValueError, match=name):
        PerturbationNodeConfig(**changes)


def test_node_config_holds_the_spec_and_the_nominal_pose():
    config = PerturbationNodeConfig(
        cutoff_hz=5.0, nominal_position=(0.4, 0.1, 0.6), nominal_orientation=(0.0, 0.0, 0.0, 2.0)
    )
    assert config.spec == PerturbationSpec(cutoff_hz=5.0)
    np.testing.assert_allclose(
        config.T_nominal, [[1, 0, 0, 0.4], [0, 1, 0, 0.1], [0, 0, 1, 0.6], [0, 0, 0, 1]]
    )


def test_schedule_phases_and_sample_indices():
    spec = PerturbationSpec(duration_s=2.0, fade_s=0.2)
    schedule = PerturbationSchedule(spec, start_delay_s=0.5, hold_s=0.25)
    ms = 1_000_000
    assert schedule.at(0) == (Phase.PRE_ROLL, -1)
    assert schedule.at(500 * ms) == (Phase.PERTURBING, 0)
    assert schedule.at(503 * ms) == (Phase.PERTURBING, 1)  # 2 ms samples
    assert schedule.at(2499 * ms) == (Phase.PERTURBING, 999)
    assert schedule.at(2500 * ms) == (Phase.HOLDING, -1)
    assert schedule.at(2750 * ms) == (Phase.DONE, -1)
    assert schedule.total_s == pytest.approx(2.75)
    assert schedule.tick_ns(503 * ms) == 504 * ms
    np.testing.assert_array_equal(schedule.offset(-1), np.zeros(3))
    np.testing.assert_array_equal(schedule.offset(7), perturbation_signal(spec)[1][7])


def _urdf_jacobian(q_kuka: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """6x7 Jacobian of the URDF's flange by central differences (KUKA angles)."""
    columns = []
    for i in range(7):
        step = np.zeros(7)
        step[i] = h
        plus, minus = (URDF.link_poses(q_kuka + s * step)["iiwa_link_ee"] for s in (1, -1))
        linear = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
        angular = Rotation.from_matrix(plus[:3, :3] @ minus[:3, :3].T).as_rotvec() / (2 * h)
        columns.append(np.concatenate([linear, angular]))
    return np.array(columns).T


def test_joint_velocity_demand_is_the_least_norm_joint_speed_over_the_limit():
    """Against the URDF's Jacobian by finite differences: the peak |pinv(J) [v; 0]| / v_max."""
    spec = PerturbationSpec(duration_s=4.0, fade_s=0.5, sample_rate_hz=200.0, cutoff_hz=8.0)
    _, offset = perturbation_signal(spec)
    q_kuka = np.array([0.2, 0.6, -0.3, -1.3, 0.4, 1.1, -0.2])
    model = iiwa14_flange_model()
    demand = joint_velocity_demand(offset, spec.sample_rate_hz, KUKA_JOINT_SIGN * q_kuka, model)
    velocity = np.gradient(offset, 1.0 / spec.sample_rate_hz, axis=0)
    twist = np.hstack([velocity, np.zeros_like(velocity)]).T
    qdot = np.linalg.pinv(_urdf_jacobian(q_kuka)) @ twist
    np.testing.assert_allclose(demand, np.abs(qdot).max(axis=1) / model.v_max, rtol=1e-5)
    assert np.all(demand > 0) and np.all(demand < 1)
    # linear in the amplitude
    np.testing.assert_allclose(
        joint_velocity_demand(2 * offset, spec.sample_rate_hz, KUKA_JOINT_SIGN * q_kuka, model),
        2 * demand,
        rtol=1e-12,
    )


@pytest.mark.parametrize("tau_s", [0.04, 0.01])
def test_following_bandwidth_of_the_stacks_smoothing_is_its_corner(tau_s):
    """A robot that follows its command through the stack's exponential smoothing (time constant
    tau): the gain is that filter's, and it follows to its corner, about 1 / (2 pi tau)."""
    rate_hz = 500.0
    spec = PerturbationSpec(duration_s=20.0, fade_s=0.5, sample_rate_hz=rate_hz, cutoff_hz=20.0)
    _, commanded = perturbation_signal(spec)
    alpha = 1.0 - np.exp(-1.0 / (rate_hz * tau_s))
    measured = signal.lfilter([alpha], [1.0, alpha - 1.0], commanded, axis=0)
    bandwidth, f_hz, gain = following_bandwidth(commanded, measured, rate_hz, 20.0)
    # the filter's own gain at the bins, by its transfer function
    z = np.exp(2j * np.pi * f_hz / rate_hz)
    expected = np.abs(alpha / (1.0 - (1.0 - alpha) / z))
    np.testing.assert_allclose(gain, expected, rtol=0.05)
    corner_hz = 1.0 / (2 * np.pi * tau_s)
    assert abs(bandwidth - corner_hz) <= 1.0 + 0.05 * corner_hz  # to the bin (1 Hz)
    # a robot that follows exactly follows to the cutoff; one that hardly moves, not at all
    assert following_bandwidth(commanded, commanded, rate_hz, 20.0)[0] == 20.0
    assert following_bandwidth(commanded, 0.1 * commanded, rate_hz, 20.0)[0] == 0.0
