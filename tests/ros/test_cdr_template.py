"""iiwa_common.cdr against rclpy: templates, in-place readers and decoding of rclpy's messages.

Oracles: rclpy's serialize_message / deserialize_message (Fast CDR from the rosidl definitions,
independent of the typestore cdr takes its layouts from), rosbags' CDR serializer (writes zero
padding, exact sizes) and strict deserializer, and a subscriber in another process.
"""

from __future__ import annotations

import array
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from cdr_cases import (
    FALLBACK_CASES,
    FRAME_IDS,
    NAME_SETS,
    check_positions,
    check_read_in_place,
)
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point32, Polygon, PolygonStamped, PoseStamped, WrenchStamped
from rclpy.context import Context
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import BatteryState, ChannelFloat32, Image, Imu, JointState, PointCloud
from std_msgs.msg import ByteMultiArray, Char, Empty, String

from iiwa_common import cdr, direct_take, ros_io
from iiwa_common.kinematics import JOINT_NAMES

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def ros_type_name(msg) -> str:
    return f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"


def to_message(template: cdr.CdrTemplate, msg_type):
    """The template's bytes as rclpy decodes them."""
    return deserialize_message(template.to_bytes(), msg_type)


def as_plain(value):
    """A rclpy message or a cdr.deserialize result as nested dicts of plain Python values."""
    if hasattr(value, "get_fields_and_field_types"):
        return {
            name: as_plain(getattr(value, name)) for name in value.get_fields_and_field_types()
        }
    if isinstance(value, dict):
        return {
            name: as_plain(item)
            for name, item in value.items()
            if name != "structure_needs_at_least_one_member"
        }
    if isinstance(value, bytes):  # rclpy's byte fields
        return list(value) if len(value) != 1 else value[0]
    if isinstance(value, (list, tuple, np.ndarray)) or type(value).__name__ == "array":
        return [as_plain(item) for item in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def rosbags_bytes(msg) -> bytes:
    """The message serialized by rosbags, from values (not from Fast CDR's bytes)."""
    name = ros_type_name(msg)
    definition = TYPESTORE.get_msgdef(name)
    # decode leniently (rclpy's bytes may carry junk at the end), re-encode with rosbags
    decoded, _ = definition.deserialize_cdr_le(
        serialize_message(msg)[4:], 0, definition.cls, TYPESTORE
    )
    return bytes(TYPESTORE.serialize_cdr(decoded, name))


def joint_state_position_only() -> JointState:
    """The case where rclpy's serialize_message appends junk bytes (8 here)."""
    return JointState(name=["a", "bb", "ccc"], position=[1.0, 2.0, 3.0])


def joint_state_full() -> JointState:
    msg = JointState(
        name=list(JOINT_NAMES),
        position=np.arange(7.0).tolist(),
        velocity=[0.5] * 7,
        effort=[-1.0] * 7,
    )
    msg.header.frame_id = "odd"  # a 4-byte string: the sequence length after it needs no padding
    return msg


def diagnostics() -> DiagnosticArray:
    return ros_io.diagnostic_array(
        123, "fri", "iiwa", "WARN", "stopped", {"a": 1, "reason": "jump"}
    )


def battery() -> BatteryState:  # float32 scalars and sequence, uint8, bool, strings
    return BatteryState(
        voltage=24.5,
        cell_voltage=[3.5, 3.6, 3.7],
        present=True,
        location="x",
        power_supply_status=2,
    )


def imu() -> Imu:  # fixed float64[9] arrays
    msg = Imu()
    msg.orientation_covariance = np.arange(9.0)
    return msg


MESSAGES = {
    "JointState full": joint_state_full,
    "JointState position only": joint_state_position_only,
    "PoseStamped": PoseStamped,
    "WrenchStamped": WrenchStamped,
    "DiagnosticArray": diagnostics,
    "BatteryState": battery,
    "Imu": imu,
    "Empty": Empty,
    "String": lambda: String(data="abc"),
    "PolygonStamped": lambda: PolygonStamped(
        polygon=Polygon(points=[Point32(x=1.0), Point32(y=2.0)])
    ),
    "ByteMultiArray": lambda: ByteMultiArray(data=[b"\x01", b"\xff", b"\x80"]),  # byte[]
    "Char": lambda: Char(data=200),
    "Image": lambda: Image(height=1, width=3, encoding="mono8", data=b"\x00\x7f\xff"),
}


@pytest.mark.parametrize("make", MESSAGES.values(), ids=MESSAGES.keys())
def test_template_bytes_equal_what_rosbags_writes(make):
    msg = make()
    template = cdr.CdrTemplate(msg)
    expected = rosbags_bytes(msg)
    assert len(template) == len(expected)  # true size, no junk at the end
    assert template.to_bytes() == expected  # same layout, padding zeroed
    assert to_message(template, type(msg)) == msg
    assert cdr.serialize(msg) == expected and template.msgtype == ros_type_name(msg)


@pytest.mark.parametrize("make", MESSAGES.values(), ids=MESSAGES.keys())
def test_what_rclpy_serializes_is_decoded_to_its_values(make):
    msg = make()
    decoded = cdr.deserialize(serialize_message(msg), ros_type_name(msg))
    assert as_plain(decoded) == as_plain(msg)


def test_the_junk_case_is_real():
    """rclpy's own bytes are longer than the message for this type: the template must cut them."""
    msg = joint_state_position_only()
    assert len(serialize_message(msg)) > len(cdr.CdrTemplate(msg))


def test_each_name_has_one_home():
    """CDR in cdr, executor-free takes in direct_take, and ros_io holds neither."""
    for name in ("CdrTemplate", "joint_state_template", "JointStateCdrReader", "cdr_layout"):
        assert hasattr(cdr, name) and not hasattr(ros_io, name)
    for name in ("take_all", "take_newest", "SubscriptionWaiter", "DirectTakeCallbackGroup"):
        assert hasattr(direct_take, name) and not hasattr(ros_io, name)


def patched_messages(rng):
    """(template, expected message) pairs, random values and stamps written through the views."""
    stamp_ns = 1_700_000_123_456_789
    cases = []
    template = cdr.joint_state_template(JOINT_NAMES, frame_id="base")
    expected = JointState(name=list(JOINT_NAMES))
    expected.header.frame_id = "base"
    for name in ("position", "velocity", "effort"):
        values = rng.normal(size=7)
        template.view(name)[:] = values
        setattr(expected, name, array.array("d", values.tobytes()))
    cases.append((template, expected))

    template = cdr.CdrTemplate(PoseStamped())
    pose = rng.normal(size=7)
    template.view("pose")[:] = pose
    expected = PoseStamped()
    p, o = expected.pose.position, expected.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = pose.tolist()
    cases.append((template, expected))

    template = cdr.CdrTemplate(WrenchStamped())
    force, torque = rng.normal(size=3), rng.normal(size=3)
    template.view("wrench.force")[:] = force
    template.view("wrench.torque")[:] = torque
    expected = WrenchStamped()
    w = expected.wrench
    w.force.x, w.force.y, w.force.z = force.tolist()
    w.torque.x, w.torque.y, w.torque.z = torque.tolist()
    cases.append((template, expected))

    for template, expected in cases:
        template.set_stamp(stamp_ns)
        expected.header.stamp = ros_io.ns_to_stamp(stamp_ns)
    return cases


def test_patched_bytes_deserialize_to_the_intended_messages():
    for template, expected in patched_messages(np.random.default_rng(1)):
        raw = template.to_bytes()
        assert deserialize_message(raw, type(expected)) == expected
        # rosbags (strict: the size must match) decodes the same values
        decoded = TYPESTORE.deserialize_cdr(raw, ros_type_name(expected))
        assert bytes(TYPESTORE.serialize_cdr(decoded, ros_type_name(expected))) == raw
        assert decoded.header.stamp.sec == expected.header.stamp.sec
        assert decoded.header.stamp.nanosec == expected.header.stamp.nanosec


def test_views_write_into_the_bytes_and_later_writes_show():
    template = cdr.joint_state_template(["j1", "j2"], arrays=("position",))
    assert template.view("velocity").size == 0 and template.view("position").size == 2
    template.view("position")[:] = [1.5, -2.5]
    first = template.to_bytes()
    template.view("position")[1] = 7.0  # a fresh view of the same bytes
    assert list(to_message(template, JointState).position) == [1.5, 7.0]
    assert list(deserialize_message(first, JointState).position) == [
        1.5,
        -2.5,
    ]  # a copy


def test_a_sequence_of_messages_of_one_type_is_one_view():
    template = cdr.CdrTemplate(
        PolygonStamped(polygon=Polygon(points=[Point32(x=1.0), Point32(y=2.0)]))
    )
    points = template.view("polygon.points")
    assert points.dtype == np.float32 and points.tolist() == [1.0, 0.0, 0.0, 0.0, 2.0, 0.0]
    points[5] = 3.0
    assert to_message(template, PolygonStamped).polygon.points[1].z == 3.0


def test_stamp_round_trips_at_the_edges():
    template = cdr.CdrTemplate(PoseStamped())
    for t_ns in (0, 999_999_999, 1_000_000_000, 2**31 * 1_000_000_000 - 1):
        template.set_stamp(t_ns)
        assert ros_io.stamp_to_ns(to_message(template, PoseStamped).header.stamp) == t_ns


def test_misuse_is_refused():
    template = cdr.CdrTemplate(PoseStamped())
    with pytest.raises(KeyError, match="no numeric field 'pose.velocity'"):
        template.view("pose.velocity")
    with pytest.raises(ValueError, match="contiguous"):
        template.view("header.stamp")  # int32 and uint32
    channels = PointCloud(
        channels=[ChannelFloat32(name="a", values=[1.0]), ChannelFloat32(name="b", values=[2.0])]
    )
    with pytest.raises(ValueError, match="contiguous"):
        cdr.CdrTemplate(channels).view("channels")  # float32 runs with the names between them
    with pytest.raises(ValueError, match="no header.stamp"):
        cdr.CdrTemplate(String()).set_stamp(5)
    with pytest.raises(ValueError, match="not JointState arrays"):
        cdr.joint_state_template(JOINT_NAMES, arrays=("positions",))


SUBSCRIBER = r"""
import json, sys, time
import rclpy
from rclpy.context import Context
from sensor_msgs.msg import JointState
from iiwa_common import direct_take, ros_io
topic, count = sys.argv[1], int(sys.argv[2])
ctx = Context(); rclpy.init(context=ctx)
node = rclpy.create_node("cdr_subscriber", context=ctx)
sub = node.create_subscription(JointState, topic, lambda m: None, ros_io.RECORDER_QOS,
                               callback_group=direct_take.DirectTakeCallbackGroup())
print("ready", flush=True)
received, deadline = [], time.monotonic() + 20.0
while len(received) < count and time.monotonic() < deadline:
    time.sleep(0.005)
    received += [{"stamp": ros_io.stamp_to_ns(m.header.stamp), "name": list(m.name),
                  "position": list(m.position), "velocity": list(m.velocity),
                  "effort": list(m.effort)} for m, _ in direct_take.take_all(sub)]
print(json.dumps(received), flush=True)
node.destroy_node(); ctx.try_shutdown()
"""


def test_a_subscriber_in_another_process_receives_the_raw_messages():
    topic, count = f"/cdr_template_test_{os.getpid()}", 20
    child = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, topic, str(count)],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
    )
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("cdr_publisher", context=ctx)
    try:
        assert child.stdout.readline().strip() == "ready"
        pub = node.create_publisher(JointState, topic, ros_io.RECORDER_QOS)
        deadline = time.monotonic() + 20.0
        while pub.get_subscription_count() < 1:
            assert time.monotonic() < deadline, "the subscriber never matched"
            time.sleep(0.01)
        template = cdr.joint_state_template(JOINT_NAMES)
        sent = []
        for k in range(count):
            values = {
                name: np.arange(7.0) * (k + 1) + i
                for i, name in enumerate(("position", "velocity", "effort"))
            }
            for name, v in values.items():
                template.view(name)[:] = v
            template.set_stamp(1_000_000_000 + k)
            pub.publish(template.to_bytes())
            sent.append(
                {
                    "stamp": 1_000_000_000 + k,
                    "name": list(JOINT_NAMES),
                    **{name: v.tolist() for name, v in values.items()},
                }
            )
            time.sleep(0.002)
        out, _ = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
        node.destroy_node()
        ctx.try_shutdown()
    assert json.loads(out) == sent


# ----------------------------------------------------------------------------- JointStateCdrReader
def serialized_joint_state(names, positions, frame_id="", velocity=()) -> bytes:
    msg = JointState(
        name=list(names), position=list(map(float, positions)), velocity=list(map(float, velocity))
    )
    msg.header.frame_id = frame_id
    msg.header.stamp = ros_io.ns_to_stamp(1_234_567_891)
    return serialize_message(msg)


@pytest.mark.parametrize("frame_id", FRAME_IDS)
@pytest.mark.parametrize("names", NAME_SETS)
def test_reader_reads_fast_cdr_in_place(frame_id, names, monkeypatch):
    check_read_in_place(serialized_joint_state, frame_id, names, monkeypatch)


@pytest.mark.parametrize("names, positions, expected", FALLBACK_CASES)
def test_reader_falls_back_to_joint_positions_with_its_errors(names, positions, expected):
    raw = serialized_joint_state(names, positions)
    check_positions(cdr.JointStateCdrReader(JOINT_NAMES).positions, raw, expected)


def test_reader_ignores_whatever_is_in_the_padding(monkeypatch):
    """Fast CDR leaves the padding uninitialised: the fast path must not depend on it."""
    msg = JointState(name=list(JOINT_NAMES), position=np.arange(7.0).tolist())
    msg.header.frame_id = "ab"
    size, _, padding = cdr.cdr_layout(msg)
    raw = bytearray(serialize_message(msg)[:size])
    assert len(padding) >= len(
        JOINT_NAMES
    )  # "iiwa_joint_k" + NUL is 13 bytes: padding after every name
    for start, stop in padding:
        raw[start:stop] = b"\xaa" * (stop - start)
    monkeypatch.setattr(cdr, "deserialize", lambda *a: pytest.fail("deserialized"))
    np.testing.assert_array_equal(
        cdr.JointStateCdrReader(JOINT_NAMES).positions(bytes(raw)), np.arange(7.0)
    )


# ----------------------------------------------------------------------- PoseStamped read in place
@pytest.mark.parametrize(
    "frame_id", ["", "a", "ab", "abc", "abcd", "iiwa_link_0", "world_frame_12", "bâse_ø"]
)
def test_pose_stamped_read_in_place_equals_the_deserialized_message(frame_id):
    rng = np.random.default_rng(len(frame_id))
    msg = PoseStamped()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1_765_000_000, 123_456_789
    values = [*rng.standard_normal(6), np.nan]
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = (float(v) for v in values)
    stamp_ns, read_frame, position, quaternion = cdr.pose_stamped_of_cdr(serialize_message(msg))
    assert stamp_ns == 1_765_000_000_123_456_789 and read_frame == frame_id
    np.testing.assert_array_equal(
        [*position, *quaternion], values
    )  # NaN stays NaN: validation is the caller's


def test_pose_stamped_in_big_endian_cdr_is_deserialized():
    msg = PoseStamped()
    msg.header.frame_id = "iiwa_link_0"
    msg.header.stamp.sec = 7
    msg.pose.position.x, msg.pose.orientation.w = 0.25, 1.0
    name = ros_type_name(msg)
    decoded, _ = TYPESTORE.get_msgdef(name).deserialize_cdr_le(
        serialize_message(msg)[4:], 0, TYPESTORE.get_msgdef(name).cls, TYPESTORE
    )
    big_endian = bytes(TYPESTORE.serialize_cdr(decoded, name, little_endian=False))
    assert big_endian[:4] != cdr.CDR_HEADER
    assert cdr.pose_stamped_of_cdr(big_endian) == (
        7_000_000_000,
        "iiwa_link_0",
        (0.25, 0.0, 0.0),
        (0.0, 0.0, 0.0, 1.0),
    )


@pytest.mark.parametrize(
    "raw", [b"", b"\x00\x01\x00\x00", b"\x00\x01\x00\x00" + bytes(20), b"garbage" * 3]
)
def test_bytes_that_are_no_pose_stamped_are_refused(raw):
    with pytest.raises(ValueError):
        cdr.pose_stamped_of_cdr(raw)


def test_stamp_of_serialized_messages_with_a_header():
    for msg in (
        ros_io.pose_stamped(np.eye(4), "iiwa_link_0", 1_234_567_890_123_456_789),
        ros_io.joint_state(["a", "b"], np.zeros(2), 42),
    ):
        stamp_ns = cdr.stamp_ns_of_cdr(serialize_message(msg))
        assert stamp_ns == ros_io.stamp_to_ns(msg.header.stamp)
    with pytest.raises(ValueError, match="CDR"):
        cdr.stamp_ns_of_cdr(b"\x00\x00\x00\x00" + bytes(8))
