"""Tests of the message conversions and QoS profiles of ros_io (real rclpy messages)."""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import Pose
from rclpy.qos import ReliabilityPolicy
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState

from iiwa_common import ros_io
from iiwa_common.kinematics import JOINT_NAMES


def test_pose_matrix_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = rng.uniform(-1, 1, 3)
        msg = ros_io.pose_stamped(T, "iiwa_link_0", 1_234_567_890_123)
        assert msg.header.stamp.sec == 1234 and msg.header.stamp.nanosec == 567_890_123
        assert ros_io.stamp_to_ns(msg.header.stamp) == 1_234_567_890_123
        np.testing.assert_allclose(ros_io.pose_to_matrix(msg.pose), T, atol=1e-12)


@pytest.mark.parametrize("quaternion", [(0, 0, 0, 0), (np.nan, 0, 0, 1)])
def test_pose_to_matrix_refuses_bad_quaternions(quaternion):
    pose = Pose()
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = map(
        float, quaternion
    )
    with pytest.raises(ValueError, match="normalised"):
        ros_io.pose_to_matrix(pose)


def test_joint_state_by_names_in_any_order():
    q = np.arange(7) * 0.1
    msg = ros_io.joint_state(JOINT_NAMES, q, 5)
    np.testing.assert_array_equal(ros_io.joint_positions(msg, JOINT_NAMES), q)
    order = [3, 0, 6, 1, 5, 2, 4]
    shuffled = JointState(
        name=[JOINT_NAMES[i] for i in order] + ["gripper"], position=[*q[order], 9.0]
    )
    np.testing.assert_array_equal(ros_io.joint_positions(shuffled, JOINT_NAMES), q)
    with pytest.raises(ValueError, match="lacks"):
        ros_io.joint_positions(
            JointState(name=list(JOINT_NAMES[:6]), position=list(q[:6])), JOINT_NAMES
        )
    with pytest.raises(ValueError, match="names"):
        ros_io.joint_positions(
            JointState(name=list(JOINT_NAMES), position=list(q[:6])), JOINT_NAMES
        )


def test_float64_multi_array_and_diagnostics():
    assert list(ros_io.float64_multi_array(np.array([1.0, 2.0])).data) == [1.0, 2.0]
    msg = ros_io.diagnostic_array(7, "ik", "iiwa14", "WARN", "m", {"a": 1, "b": 0.5, "c": "x"})
    status = msg.status[0]
    assert status.level == status.WARN and {kv.key: kv.value for kv in status.values} == {
        "a": "1",
        "b": "0.5",
        "c": "x",
    }


def test_realtime_qos():
    assert (
        ros_io.REALTIME_QOS.reliability == ReliabilityPolicy.BEST_EFFORT
        and ros_io.REALTIME_QOS.depth == 1
    )
    assert ros_io.realtime_qos("reliable", 5).reliability == ReliabilityPolicy.RELIABLE
    with pytest.raises(ValueError):
        ros_io.realtime_qos("maybe")


def test_joint_state_with_a_duplicate_name_is_refused():
    msg = JointState(name=["iiwa_joint_2", *JOINT_NAMES], position=[2.0, *range(7)])
    with pytest.raises(ValueError, match="twice"):
        ros_io.joint_positions(msg, JOINT_NAMES)
