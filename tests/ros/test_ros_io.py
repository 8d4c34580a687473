"""Tests of the message conversions and of taking messages directly from subscriptions (real rclpy)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import Pose, PoseStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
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


@pytest.fixture
def node():
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("ros_io_test", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()
    ctx.try_shutdown()


def publish_and_wait(node, pub, sub, messages, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    for msg in messages:
        pub.publish(msg)
    time.sleep(0.3)  # in-process delivery takes a few ms; the takes below must find all of them


def stamped(k: int) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp = ros_io.ns_to_stamp(k)
    return msg


def test_take_all_and_newest_without_the_executor(node):
    node, executor = node
    group = ros_io.DirectTakeCallbackGroup()
    called = []
    qos = ros_io.realtime_qos("reliable", 10)
    sub = node.create_subscription(
        PoseStamped, "/io_test", called.append, qos, callback_group=group
    )
    pub = node.create_publisher(PoseStamped, "/io_test", qos)
    assert ros_io.take_newest(sub) is None and ros_io.take_all(sub) == []
    publish_and_wait(node, pub, sub, [stamped(k) for k in range(1, 6)])
    executor.spin_once(timeout_sec=0.05)  # the executor must neither take nor call back
    assert called == []
    taken = ros_io.take_all(sub, max_messages=2)
    assert [ros_io.stamp_to_ns(m.header.stamp) for m, _ in taken] == [1, 2]
    assert taken[0][1]["received_timestamp"] > 0
    msg, info = ros_io.take_newest(sub)
    assert ros_io.stamp_to_ns(msg.header.stamp) == 5
    assert ros_io.take_newest(sub) is None


def test_subscription_waiter_wakes_on_a_message_and_times_out_without(node):
    node, _ = node
    qos = ros_io.realtime_qos("reliable", 10)
    sub = node.create_subscription(
        PoseStamped,
        "/io_wait",
        lambda m: None,
        qos,
        callback_group=ros_io.DirectTakeCallbackGroup(),
    )
    pub = node.create_publisher(PoseStamped, "/io_wait", qos)
    waiter = ros_io.SubscriptionWaiter(sub, node.context)
    started = time.monotonic()
    waiter.wait(0.05)
    assert time.monotonic() - started >= 0.04  # nothing to wake it
    publish_and_wait(node, pub, sub, [stamped(7)])
    started = time.monotonic()
    waiter.wait(5.0)
    assert time.monotonic() - started < 4.0  # woken by the queued message, not the timeout
    msg, _ = ros_io.take_newest(sub)
    assert ros_io.stamp_to_ns(msg.header.stamp) == 7


def test_joint_state_with_a_duplicate_name_is_refused():
    msg = JointState(name=["iiwa_joint_2", *JOINT_NAMES], position=[2.0, *range(7)])
    with pytest.raises(ValueError, match="twice"):
        ros_io.joint_positions(msg, JOINT_NAMES)


def test_stamp_of_serialized_messages_with_a_header():
    from rclpy.serialization import serialize_message

    for msg in (
        ros_io.pose_stamped(np.eye(4), "iiwa_link_0", 1_234_567_890_123_456_789),
        ros_io.joint_state(["a", "b"], np.zeros(2), 42),
    ):
        assert ros_io.stamp_ns_of_cdr(serialize_message(msg)) == ros_io.stamp_to_ns(
            msg.header.stamp
        )
    with pytest.raises(ValueError, match="CDR"):
        ros_io.stamp_ns_of_cdr(b"\x00\x00\x00\x00" + bytes(8))


def test_subscription_waiter_on_two_subscriptions_wakes_on_either(node):
    node, _ = node
    qos = ros_io.realtime_qos("reliable", 10)
    subs = [
        node.create_subscription(
            PoseStamped,
            topic,
            lambda m: None,
            qos,
            callback_group=ros_io.DirectTakeCallbackGroup(),
        )
        for topic in ("/io_a", "/io_b")
    ]
    pubs = [node.create_publisher(PoseStamped, topic, qos) for topic in ("/io_a", "/io_b")]
    waiter = ros_io.SubscriptionWaiter(subs[0], node.context, subs[1])
    started = time.monotonic()
    waiter.wait(0.05)
    assert time.monotonic() - started >= 0.04
    for k, (pub, sub) in enumerate(zip(pubs, subs)):
        publish_and_wait(node, pub, sub, [stamped(10 + k)])
        started = time.monotonic()
        waiter.wait(5.0)
        assert time.monotonic() - started < 4.0  # woken by this subscription's message
        msg, _ = ros_io.take_newest(sub)
        assert ros_io.stamp_to_ns(msg.header.stamp) == 10 + k
