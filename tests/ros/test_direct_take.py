"""iiwa_common.direct_take: taking messages without an executor, pinned to its rclpy version.

The pin fails loudly when rclpy changes: the installed version must be the one the module was
written for, and each rclpy internal it uses must still be there with the shape it relies on.
"""

from __future__ import annotations

import importlib.metadata
import inspect
import time

import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import CallbackGroup
from rclpy.context import Context
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

from iiwa_common import direct_take, ros_io

RECHECK = (
    "re-check iiwa_common/direct_take.py against this rclpy (executors.py _take_subscription, "
    "Subscription.handle, _rclpy.WaitSet) and then update WRITTEN_FOR_RCLPY"
)


def test_the_installed_rclpy_is_the_one_direct_take_was_written_for():
    installed = importlib.metadata.version("ros-jazzy-rclpy")
    assert installed == direct_take.WRITTEN_FOR_RCLPY, f"rclpy {installed} is installed: {RECHECK}"


@pytest.fixture
def node():
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("direct_take_test", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()
    ctx.try_shutdown()


def test_every_rclpy_internal_it_uses_is_there(node):
    node, _ = node
    sub = node.create_subscription(
        PoseStamped, "/internals", lambda m: None, 1, raw=True, callback_group=CallbackGroup()
    )
    owners = {
        "rclpy.subscription.Subscription": sub,
        "_rclpy.Subscription": sub.handle,
        "_rclpy.WaitSet": _rclpy.WaitSet,
        "rclpy.context.Context": node.context,
        "rclpy.executors.Executor": Executor,
        "rclpy.callback_groups.CallbackGroup": CallbackGroup,
    }
    for owner, attributes in direct_take.RCLPY_INTERNALS.items():
        for attribute in attributes:
            assert hasattr(owners[owner], attribute), f"{owner}.{attribute} is gone: {RECHECK}"
    assert isinstance(sub.handle, _rclpy.Subscription) and sub.msg_type is PoseStamped and sub.raw
    assert isinstance(node.context.handle, _rclpy.Context)
    # the wait set's constructor: six entity counts and the context
    assert _rclpy.WaitSet.__init__.__doc__.count("SupportsInt") == 6, RECHECK
    # executors gather only the entities whose callback group can execute
    assert "callback_group.can_execute(" in inspect.getsource(Executor.can_execute), RECHECK
    # the executor takes the way take_newest / take_all do
    assert "take_message(sub.msg_type, sub.raw)" in inspect.getsource(
        Executor._take_subscription
    ), RECHECK


def publish_and_wait(node, executor, topic, messages, timeout_s=5.0):
    """Publish ``messages`` on ``topic`` and return once a witness subscription got them all."""
    witness = []
    qos = ros_io.realtime_qos("reliable", 10)
    witness_sub = node.create_subscription(PoseStamped, topic, witness.append, qos)
    pub = node.create_publisher(PoseStamped, topic, qos)
    deadline = time.monotonic() + timeout_s
    while pub.get_subscription_count() < 2:
        assert time.monotonic() < deadline, "the subscriptions never matched"
        time.sleep(0.01)
    for msg in messages:
        pub.publish(msg)
    while len(witness) < len(messages):
        assert time.monotonic() < deadline, f"{len(witness)} of {len(messages)} delivered"
        executor.spin_once(timeout_sec=0.05)
    node.destroy_subscription(witness_sub)
    return pub


def stamped(k: int) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp = ros_io.ns_to_stamp(k)
    return msg


def direct_subscription(node, topic, callback=lambda m: None):
    return node.create_subscription(
        PoseStamped,
        topic,
        callback,
        ros_io.realtime_qos("reliable", 10),
        callback_group=direct_take.DirectTakeCallbackGroup(),
    )


def test_take_all_and_newest_without_the_executor(node):
    node, executor = node
    called = []
    sub = direct_subscription(node, "/io_test", called.append)
    assert direct_take.take_newest(sub) is None and direct_take.take_all(sub) == []
    publish_and_wait(node, executor, "/io_test", [stamped(k) for k in range(1, 6)])
    executor.spin_once(timeout_sec=0.05)  # the executor must neither take nor call back
    assert called == []
    taken = direct_take.take_all(sub, max_messages=2)
    assert [ros_io.stamp_to_ns(m.header.stamp) for m, _ in taken] == [1, 2]
    assert taken[0][1]["received_timestamp"] > 0
    msg, info = direct_take.take_newest(sub)
    assert ros_io.stamp_to_ns(msg.header.stamp) == 5
    assert direct_take.take_newest(sub) is None


def test_subscription_waiter_wakes_on_a_message_and_times_out_without(node):
    node, executor = node
    sub = direct_subscription(node, "/io_wait")
    waiter = direct_take.SubscriptionWaiter(sub, node.context)
    started = time.monotonic()
    waiter.wait(0.05)
    assert time.monotonic() - started >= 0.04  # nothing to wake it
    publish_and_wait(node, executor, "/io_wait", [stamped(7)])
    started = time.monotonic()
    waiter.wait(5.0)
    assert time.monotonic() - started < 4.0  # woken by the queued message, not the timeout
    msg, _ = direct_take.take_newest(sub)
    assert ros_io.stamp_to_ns(msg.header.stamp) == 7


def test_subscription_waiter_on_two_subscriptions_wakes_on_either(node):
    node, executor = node
    topics = ("/io_a", "/io_b")
    subs = [direct_subscription(node, topic) for topic in topics]
    waiter = direct_take.SubscriptionWaiter(subs[0], node.context, subs[1])
    started = time.monotonic()
    waiter.wait(0.05)
    assert time.monotonic() - started >= 0.04
    for k, (topic, sub) in enumerate(zip(topics, subs, strict=True)):
        publish_and_wait(node, executor, topic, [stamped(10 + k)])
        started = time.monotonic()
        waiter.wait(5.0)
        assert time.monotonic() - started < 4.0  # woken by this subscription's message
        msg, _ = direct_take.take_newest(sub)
        assert ros_io.stamp_to_ns(msg.header.stamp) == 10 + k
