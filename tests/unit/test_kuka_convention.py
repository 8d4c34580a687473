"""The project's DH kinematics against KUKA's own convention, with a URDF as an independent oracle.

``tests/data/iiwa14.urdf`` is a KUKA LBR iiwa 14 R820 description from a PyPI package (pybullet
3.2.7, ``pybullet_data/kuka_iiwa/model.urdf``, BSD 2-clause; provenance and edits in its header).
URDF joint angles are in KUKA's convention (the controller's, FRI's and ROS's): q = 0 is the arm
straight up, positive A2 / A6 tilt the arm towards +x of the base, positive A4 towards -x.

The oracle below parses the URDF with ``xml.etree`` and chains joint origins (xyz, rpy) and axis
rotations itself; it shares no code with ``iiwa_common.kinematics``. Found (and pinned here):

* ``q_dh = KUKA_JOINT_SIGN * q_kuka`` with ``KUKA_JOINT_SIGN = [1, -1, 1, -1, 1, -1, 1]``, no
  offsets;
* base ``iiwa_link_0`` = DH frame 0 (identity);
* ``iiwa_link_ee`` (the flange) in DH frame 7 = pure translation of 0.126 - 0.1199 = 0.0061 m
  along z (no rotation): ``T_FLANGE_DH_TO_URDF``.
"""

from __future__ import annotations

import importlib
import math

import numpy as np
import pytest

kin = importlib.import_module("iiwa_common.kinematics")

from urdf_oracle import BASE_LINK, EE_LINK, URDF  # noqa: E402

SEED = 20240611
N_RANDOM = 200
ATOL = 1e-12

EXPECTED_SIGN = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
EXPECTED_T_FLANGE = np.array(
    [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.126 - 0.1199],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


Q_MAX_URDF = np.array([jt[6] for jt in URDF.revolute])
Q_MIN_URDF = np.array([jt[5] for jt in URDF.revolute])


def _random_kuka_configs(n: int = N_RANDOM, seed: int = SEED) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(Q_MIN_URDF, Q_MAX_URDF, size=(n, 7))


def _project_ee_pose(q_kuka) -> np.ndarray:
    """The project's FK, mapped to the URDF's flange: T_base_dh7(S q) @ T_FLANGE_DH_TO_URDF."""
    return kin.forward_kinematics(kin.dh_from_kuka(q_kuka), kin.IIWA14) @ kin.T_FLANGE_DH_TO_URDF


# --------------------------------------------------------------------------- the oracle itself
def test_urdf_is_the_iiwa14_r820_chain():
    assert URDF.root_link == BASE_LINK
    assert [jt[0] for jt in URDF.revolute] == [f"iiwa_joint_{i}" for i in range(1, 8)]
    # Zero pose: the arm straight up; shoulder, elbow, wrist, flange heights of the iiwa 14 R820.
    p = URDF.link_poses(np.zeros(7))
    for link, z in (
        ("iiwa_link_2", 0.36),
        ("iiwa_link_4", 0.78),
        ("iiwa_link_6", 1.18),
        (EE_LINK, 1.306),
    ):
        np.testing.assert_allclose(p[link][:3, 3], [0.0, 0.0, z], atol=ATOL, err_msg=link)
    np.testing.assert_allclose(p[EE_LINK][:3, :3], np.eye(3), atol=ATOL)


def test_model_preconditions():
    """T_FLANGE_DH_TO_URDF is defined for the default model: no tool, d7 = 0.1199 m."""
    assert getattr(kin.IIWA14, "tool_length_m", 0.0) == 0.0
    np.testing.assert_allclose(
        kin.forward_kinematics(np.zeros(7))[:3, 3], [0, 0, 0.36 + 0.42 + 0.40 + 0.1199], atol=ATOL
    )


# --------------------------------------------------------------------------- limits and signs
def test_joint_limits_equal_the_model():
    np.testing.assert_allclose(
        Q_MAX_URDF, np.deg2rad([170, 120, 170, 120, 170, 120, 175]), atol=1e-10
    )
    np.testing.assert_allclose(np.asarray(kin.IIWA14.q_max), Q_MAX_URDF, atol=1e-10)
    q_min = np.asarray(getattr(kin.IIWA14, "q_min", -np.asarray(kin.IIWA14.q_max)))
    np.testing.assert_allclose(q_min, Q_MIN_URDF, atol=1e-10)
    # Symmetric limits: the sign flip maps KUKA's limits onto the DH limits.
    np.testing.assert_allclose(np.abs(kin.kuka_from_dh(kin.IIWA14.q_max)), Q_MAX_URDF, atol=1e-10)


def test_kuka_joint_sign_vector():
    sign = np.asarray(kin.KUKA_JOINT_SIGN, dtype=float)
    assert sign.shape == (7,)
    np.testing.assert_array_equal(sign, EXPECTED_SIGN)


def test_round_trip_is_exact():
    q = _random_kuka_configs(50, seed=SEED + 1)
    for qk in q:
        np.testing.assert_array_equal(kin.kuka_from_dh(kin.dh_from_kuka(qk)), qk)
        np.testing.assert_array_equal(kin.dh_from_kuka(kin.kuka_from_dh(qk)), qk)
        np.testing.assert_array_equal(kin.dh_from_kuka(qk), EXPECTED_SIGN * qk)


# In KUKA's convention, from the zero pose (arm straight up), a small positive motion of joint i
# moves the flange along base x by this sign: A2, A6 tilt towards +x, A4 towards -x; the
# vertical axes A1, A3, A5, A7 do not move it (they turn it about z).
FLANGE_DX_SIGN = {1: 0, 2: +1, 3: 0, 4: -1, 5: 0, 6: +1, 7: 0}


@pytest.mark.parametrize("joint", range(1, 8), ids=[f"A{i}" for i in range(1, 8)])
def test_single_joint_turns_the_same_way(joint):
    """Only joint ``joint`` moves (others at 0): a failure names the joint with a wrong sign."""
    i = joint - 1
    for angle in (-1.0, 0.3, 0.9 * Q_MAX_URDF[i]):
        qk = np.zeros(7)
        qk[i] = angle
        # Same rotation sense: URDF joint axis (positive = KUKA positive) == S_i * DH axis z_{i-1}.
        z_dh = kin.frame_transforms(kin.dh_from_kuka(qk))[i][:3, 2]
        np.testing.assert_allclose(
            URDF.joint_axes_world(qk)[i], EXPECTED_SIGN[i] * z_dh, atol=ATOL
        )
        # Same flange pose.
        np.testing.assert_allclose(_project_ee_pose(qk), URDF.link_poses(qk)[EE_LINK], atol=ATOL)
    # Physical direction at the zero pose, KUKA convention.
    step = np.zeros(7)
    step[i] = 0.3
    dx_urdf = URDF.link_poses(step)[EE_LINK][0, 3]
    dx_project = _project_ee_pose(step)[0, 3]
    for dx in (dx_urdf, dx_project):
        if FLANGE_DX_SIGN[joint] == 0:
            assert abs(dx) < ATOL
        else:
            assert np.sign(dx) == FLANGE_DX_SIGN[joint] and abs(dx) > 0.01


# --------------------------------------------------------------------------- whole chain
def test_base_frame_is_dh_frame_0():
    for qk in _random_kuka_configs(20, seed=SEED + 2):
        frames = kin.frame_transforms(kin.dh_from_kuka(qk))
        np.testing.assert_allclose(frames[0], np.eye(4), atol=ATOL)
        np.testing.assert_allclose(URDF.joint_axes_world(qk)[0], [0.0, 0.0, 1.0], atol=ATOL)
        # Shoulder (joints 2/3 intersection) is fixed at 0.36 m above the base in both.
        np.testing.assert_allclose(
            frames[1][:3, 3], URDF.link_poses(qk)["iiwa_link_2"][:3, 3], atol=ATOL
        )


def test_flange_transform_constant():
    t = np.asarray(kin.T_FLANGE_DH_TO_URDF, dtype=float)
    assert t.shape == (4, 4)
    np.testing.assert_allclose(t, EXPECTED_T_FLANGE, atol=ATOL)


def test_whole_chain_matches_urdf_on_random_configs():
    worst = 0.0
    for qk in _random_kuka_configs():
        q_dh = kin.dh_from_kuka(qk)
        urdf = URDF.link_poses(qk)
        frames = kin.frame_transforms(q_dh)
        assert frames.shape == (8, 4, 4)
        np.testing.assert_allclose(frames[7], kin.forward_kinematics(q_dh), atol=ATOL)
        diff = np.abs(frames[7] @ kin.T_FLANGE_DH_TO_URDF - urdf[EE_LINK]).max()
        worst = max(worst, diff)
        # Wrist centre (joints 5/6/7 intersection): URDF link 6 origin == DH frame 5 origin.
        np.testing.assert_allclose(frames[5][:3, 3], urdf["iiwa_link_6"][:3, 3], atol=ATOL)
    assert worst < ATOL, f"max |T_urdf - T_dh @ T_flange| = {worst:.3g}"


def test_elbow_is_urdf_joint4_origin():
    for qk in _random_kuka_configs():
        urdf = URDF.link_poses(qk)
        elbow = kin.frame_transforms(kin.dh_from_kuka(qk))[3][:3, 3]
        np.testing.assert_allclose(elbow, urdf["iiwa_link_4"][:3, 3], atol=ATOL)


# --------------------------------------------------------------------------- thesis eq. 3.21
def _thesis_elbow(q1: float, q2: float, l1: float = 0.36, l2: float = 0.42) -> np.ndarray:
    return np.array(
        [
            l2 * math.sin(q2) * math.cos(q1),
            l2 * math.sin(q2) * math.sin(q1),
            l1 + l2 * math.cos(q2),
        ]
    )


def test_thesis_elbow_equation_holds_in_kuka_convention():
    """P = [l2 s2 c1, l2 s2 s1, l1 + l2 c2] is true for KUKA's q1, q2, not for the DH table's.

    With the thesis DH table (q2_dh = -q2_kuka) the elbow is [-l2 s2 c1, -l2 s2 s1, l1 + l2 c2].
    """
    for qk in _random_kuka_configs(50, seed=SEED + 3):
        elbow_urdf = URDF.link_poses(qk)["iiwa_link_4"][:3, 3]
        q_dh = kin.dh_from_kuka(qk)
        elbow_dh = kin.frame_transforms(q_dh)[3][:3, 3]
        np.testing.assert_allclose(_thesis_elbow(qk[0], qk[1]), elbow_urdf, atol=ATOL)
        np.testing.assert_allclose(_thesis_elbow(qk[0], qk[1]), elbow_dh, atol=ATOL)
        if (
            abs(math.sin(qk[1])) > 0.05
        ):  # with DH angles the equation mirrors the elbow through the z axis
            assert np.abs(_thesis_elbow(q_dh[0], q_dh[1]) - elbow_dh).max() > 0.01
            mirrored = _thesis_elbow(q_dh[0], q_dh[1]) * np.array([-1.0, -1.0, 1.0])
            np.testing.assert_allclose(mirrored, elbow_dh, atol=ATOL)


# --------------------------------------------------------------------- the nodes' end effector
@pytest.mark.parametrize("tool_length_m", [0.0, 0.05])
def test_the_nodes_end_effector_is_the_urdf_flange_plus_the_tool(tool_length_m):
    """iiwa14_flange_model: FK at KUKA angles is the URDF's iiwa_link_ee moved along its z."""
    model = kin.iiwa14_flange_model(tool_length_m)
    tool = np.eye(4)
    tool[2, 3] = tool_length_m
    for q_kuka in _random_kuka_configs(50, seed=SEED + 7):
        expected = URDF.link_poses(q_kuka)[EE_LINK] @ tool
        np.testing.assert_allclose(
            kin.forward_kinematics(kin.dh_from_kuka(q_kuka), model), expected, atol=ATOL
        )


def test_the_thesis_frame_7_is_the_flange_model_at_its_shortest_tool():
    q = kin.dh_from_kuka(_random_kuka_configs(5, seed=SEED + 8)[0])
    shortest = kin.iiwa14_flange_model(-kin.FLANGE_OFFSET_M)
    assert shortest.tool_length_m == 0.0
    np.testing.assert_array_equal(
        kin.forward_kinematics(q, shortest), kin.forward_kinematics(q, kin.IIWA14)
    )
    with pytest.raises(ValueError, match="tool_length_m"):
        kin.iiwa14_flange_model(-kin.FLANGE_OFFSET_M - 1e-4)
