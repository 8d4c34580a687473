"""Kinematics core: hand-computed poses, Jacobians against finite differences, elbow, model."""

import math

import numpy as np
import pytest

from iiwa_common import kinematics as K

RNG_SEED = 7
D1, D3, D5, D7 = 0.36, 0.42, 0.40, 0.1199


def random_configurations(n, seed=RNG_SEED, model=K.IIWA14):
    return np.random.default_rng(seed).uniform(model.q_min, model.q_max, size=(n, K.N_JOINTS))


def test_zero_configuration_is_the_arm_straight_up():
    T = K.forward_kinematics(np.zeros(7))
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, D1 + D3 + D5 + D7], atol=1e-15)


def test_tool_length_extends_along_the_flange_axis():
    tool = 0.05
    T = K.forward_kinematics(np.zeros(7), K.iiwa14_model(tool_length_m=tool))
    assert T[2, 3] == pytest.approx(D1 + D3 + D5 + D7 + tool, abs=1e-15)


@pytest.mark.parametrize(
    "q_deg, position, ee_z_axis",
    [
        # DH convention: +q2 tilts the whole arm about z1 = -y, towards base -x
        ([0, 90, 0, 0, 0, 0, 0], [-(D3 + D5 + D7), 0.0, D1], [-1.0, 0.0, 0.0]),
        # +q4 turns the forearm about z3 = +y: towards +x, the flange axis along +x
        ([0, 0, 0, 90, 0, 0, 0], [D5 + D7, 0.0, D1 + D3], [1.0, 0.0, 0.0]),
        # q1 = 90 deg carries the previous pose to +y
        ([90, 0, 0, 90, 0, 0, 0], [0.0, D5 + D7, D1 + D3], [0.0, 1.0, 0.0]),
        # +q6 bends the hand about z5 = -y at the wrist, towards -x
        ([0, 0, 0, 0, 0, 90, 0], [-D7, 0.0, D1 + D3 + D5], [-1.0, 0.0, 0.0]),
    ],
)
def test_hand_computed_poses(q_deg, position, ee_z_axis):
    T = K.forward_kinematics(np.deg2rad(q_deg))
    np.testing.assert_allclose(T[:3, 3], position, atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], ee_z_axis, atol=1e-12)


def test_rotations_are_orthonormal_and_q7_spins_the_flange_in_place():
    for q in random_configurations(50):
        frames = K.frame_transforms(q)
        for T in frames:
            np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
            assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
        q_spun = q.copy()
        q_spun[6] += 0.3
        T, T_spun = K.forward_kinematics(q), K.forward_kinematics(q_spun)
        np.testing.assert_allclose(T_spun[:3, 3], T[:3, 3], atol=1e-12)
        assert K.pose_error(T_spun, T)[1] == pytest.approx(0.3, abs=1e-12)


def numerical_geometric_jacobian(q, h=1e-6):
    """Central differences: linear rows from the position, angular rows from dR R^T."""
    J = np.empty((6, 7))
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        T_plus, T_minus = K.forward_kinematics(q + dq), K.forward_kinematics(q - dq)
        J[:3, i] = (T_plus[:3, 3] - T_minus[:3, 3]) / (2 * h)
        W = (T_plus[:3, :3] - T_minus[:3, :3]) / (2 * h) @ K.forward_kinematics(q)[:3, :3].T
        J[3:, i] = [W[2, 1], W[0, 2], W[1, 0]]
    return J


def test_geometric_jacobian_matches_finite_differences():
    for q in random_configurations(30):
        np.testing.assert_allclose(
            K.geometric_jacobian(q), numerical_geometric_jacobian(q), atol=1e-8
        )


def test_elbow_is_the_origin_of_frame_3_and_depends_on_q1_q2_only():
    rng = np.random.default_rng(RNG_SEED)
    for q in random_configurations(30):
        elbow = K.elbow_position(q)
        np.testing.assert_allclose(elbow, K.frame_transforms(q)[3, :3, 3])
        q_other = q.copy()
        q_other[2:] = rng.uniform(K.IIWA14.q_min[2:], K.IIWA14.q_max[2:])
        np.testing.assert_allclose(K.elbow_position(q_other), elbow, atol=1e-14)
        # DH convention: [-l2 s2 c1, -l2 s2 s1, l1 + l2 c2] (eq. 3.21 holds for KUKA's angles)
        l1, l2 = D1, D3
        expected = [
            -l2 * math.sin(q[1]) * math.cos(q[0]),
            -l2 * math.sin(q[1]) * math.sin(q[0]),
            l1 + l2 * math.cos(q[1]),
        ]
        np.testing.assert_allclose(elbow, expected, atol=1e-15)


def test_elbow_jacobian_matches_finite_differences():
    h = 1e-6
    for q in random_configurations(30):
        numeric = np.column_stack(
            [
                (K.elbow_position(q + h * e) - K.elbow_position(q - h * e)) / (2 * h)
                for e in np.eye(7)
            ]
        )
        J = K.elbow_jacobian(q)
        np.testing.assert_allclose(J, numeric, atol=1e-9)
        assert np.all(J[:, 2:] == 0.0)


def test_pose_error_of_known_offsets():
    T = K.forward_kinematics(np.deg2rad([10, 20, 30, 40, 50, 60, 70]))
    offset = np.eye(4)
    angle = 0.123
    offset[:3, :3] = [
        [1, 0, 0],
        [0, math.cos(angle), -math.sin(angle)],
        [0, math.sin(angle), math.cos(angle)],
    ]
    offset[:3, 3] = [0.003, -0.004, 0.0]
    position_error, rotation_error = K.pose_error(T @ offset, T)
    assert position_error == pytest.approx(0.005, abs=1e-15)
    assert rotation_error == pytest.approx(angle, abs=1e-14)
    # near pi the atan2 form stays accurate
    R_pi = np.diag([1.0, -1.0, -1.0])
    assert K.rotation_angle(R_pi) == pytest.approx(math.pi, abs=1e-15)


def test_model_table_limits_and_validation():
    model = K.IIWA14
    np.testing.assert_allclose(np.rad2deg(model.q_max), [170, 120, 170, 120, 170, 120, 175])
    np.testing.assert_allclose(model.q_min, -model.q_max)
    np.testing.assert_allclose(np.rad2deg(model.v_max), [85, 85, 100, 75, 130, 135, 135])
    margin = np.deg2rad(2.0)
    shrunk = K.iiwa14_model(limit_margin_rad=margin)
    np.testing.assert_allclose(shrunk.q_max, model.q_max - margin)
    with pytest.raises(ValueError, match="tool_length_m"):
        K.iiwa14_model(tool_length_m=-0.1)
    with pytest.raises(ValueError, match="limit_margin_rad"):
        K.iiwa14_model(limit_margin_rad=3.0)
    with pytest.raises(ValueError, match="shape"):
        K.forward_kinematics(np.zeros(6))
    with pytest.raises(ValueError):
        model.q_max[0] = 0.0  # the model's arrays are read-only
    with pytest.raises(ValueError, match="zero-offset"):
        K.RobotModel(
            a=[0, 0, 0.05, 0, 0, 0, 0],
            alpha=model.alpha,
            d=model.d,
            q_min=model.q_min,
            q_max=model.q_max,
            v_max=model.v_max,
        )


def test_clip_and_within_limits():
    model = K.IIWA14
    q = model.q_max + 0.1
    assert not model.within_limits(q)
    assert model.within_limits(model.clip(q))
    np.testing.assert_array_equal(model.clip(q), model.q_max)


def test_kuka_conversion_flips_joints_2_4_6():
    q = np.arange(1.0, 8.0) / 10
    np.testing.assert_array_equal(K.kuka_from_dh(q), q * [1, -1, 1, -1, 1, -1, 1])
    np.testing.assert_array_equal(K.dh_from_kuka(K.kuka_from_dh(q)), q)


def test_forward_kinematics_of_many_rows_is_the_kernel_row_by_row():
    rng = np.random.default_rng(11)
    model = K.iiwa14_flange_model(0.05)
    q = rng.uniform(model.q_min, model.q_max, size=(200, 7))
    rotation, origin = K.forward_kinematics_many(q, model)
    for row, R, p in zip(q, rotation, origin, strict=True):
        T = K.forward_kinematics(row, model)
        np.testing.assert_array_equal(R, T[:3, :3])
        np.testing.assert_allclose(p, T[:3, 3], atol=1e-15)
    with pytest.raises(ValueError, match=r"q must have shape \(n, 7\)"):
        K.forward_kinematics_many(q[:, :6], model)
