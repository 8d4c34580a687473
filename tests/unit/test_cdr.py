"""iiwa_common.cdr against rosbags' own CDR serializer and deserializer (no rclpy).

Every message type of the ROS 2 Jazzy typestore is filled with random values (strings of every
length modulo 8, empty and non-empty sequences) and must serialize to rosbags' bytes and decode
from rosbags' bytes in both byte orders; the numeric fields must sit where the layout says. The
in-place readers and the batch decoder are checked on rosbags' bytes with every alignment of the
frame_id, uninitialised padding, trailing bytes, big-endian messages and garbage.
"""

from __future__ import annotations

import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from cdr_cases import (
    FALLBACK_CASES,
    FRAME_IDS,
    JOINT_NAMES,
    NAME_SETS,
    check_positions,
    check_read_in_place,
)
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore

from iiwa_common import cdr

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
_INTEGER_RANGES = {
    "byte": (0, 127),  # rosbags reads a byte as int8, rosidl (and cdr) as an octet: same bytes
    "char": (0, 255),
    "uint8": (0, 255),
    "int8": (-128, 127),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
}


# ------------------------------------------------------------------------------ random messages
def random_string(rng) -> str:
    alphabet = "aZ_0ä€"  # 1, 2 and 3 bytes in UTF-8
    return "".join(rng.choice(list(alphabet), size=int(rng.integers(0, 9))))


def random_scalar(typename: str, rng):
    if typename == "string":
        return random_string(rng)
    if typename == "bool":
        return bool(rng.integers(0, 2))
    if typename == "float64":
        return float(rng.standard_normal() * 1e3)
    if typename == "float32":
        return float(np.float32(rng.standard_normal()))
    low, high = _INTEGER_RANGES[typename]
    return int(rng.integers(low, high, endpoint=True, dtype=np.uint64 if low == 0 else np.int64))


def numpy_dtype(typename: str):
    return {"bool": np.bool_, "float32": np.float32, "float64": np.float64}.get(
        typename, {"byte": np.uint8, "char": np.uint8}.get(typename, typename)
    )


def random_field(description, rng):
    kind, detail = description
    if kind == Nodetype.BASE:
        return random_scalar(detail[0], rng)
    if kind == Nodetype.NAME:
        return random_message(detail, rng)
    element, bound = detail
    length = bound if kind == Nodetype.ARRAY else int(rng.integers(0, 4))
    if element[0] == Nodetype.BASE and element[1][0] != "string":
        values = [random_scalar(element[1][0], rng) for _ in range(length)]
        return np.array(values, dtype=numpy_dtype(element[1][0]))
    return [random_field(element, rng) for _ in range(length)]


def random_message(msgtype: str, rng):
    _, fields = TS.fielddefs[msgtype]
    return T[msgtype](**{name: random_field(desc, rng) for name, desc in fields})


def plain(value):
    """A rosbags message or a cdr.deserialize result as nested dicts of plain Python values."""
    if hasattr(value, "__msgtype__"):  # its fields, not its constants
        value = {name: getattr(value, name) for name, _ in TS.fielddefs[value.__msgtype__][1]}
    if isinstance(value, dict):
        return {name: plain(item) for name, item in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [plain(item) for item in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def flatten(value) -> list:
    """The numbers in a plain value, in field order."""
    if isinstance(value, dict):
        return [number for item in value.values() for number in flatten(item)]
    return (
        [number for item in value for number in flatten(item)]
        if isinstance(value, list)
        else [value]
    )


def at_path(msg, path: str):
    value = msg
    for part in path.replace("[", ".").replace("]", "").split("."):
        value = value[int(part)] if part.isdigit() else getattr(value, part)
    return value


ALL_TYPES = sorted(TS.fielddefs)


@pytest.mark.parametrize("msgtype", ALL_TYPES)
def test_every_jazzy_type_serializes_and_decodes_as_rosbags_does(msgtype):
    rng = np.random.default_rng(zlib.crc32(msgtype.encode()))
    for _ in range(3):
        msg = random_message(msgtype, rng)
        little = bytes(TS.serialize_cdr(msg, msgtype, little_endian=True))
        big = bytes(TS.serialize_cdr(msg, msgtype, little_endian=False))
        assert cdr.serialize(msg) == little
        assert plain(cdr.deserialize(little, msgtype)) == plain(msg)
        assert plain(cdr.deserialize(big, msgtype)) == plain(msg)
        # the layout: every numeric field is where it says, with the message's values
        size, fields, padding = cdr.cdr_layout(msg)
        assert size == len(little)
        assert all(little[start:stop] == bytes(stop - start) for start, stop in padding)
        for path, field in fields.items():
            if path.endswith("structure_needs_at_least_one_member"):
                continue
            stored = np.frombuffer(little, field.dtype, field.count, field.offset)
            np.testing.assert_array_equal(stored, np.atleast_1d(at_path(msg, path)))


def test_a_mapping_serializes_with_defaults_for_missing_fields():
    raw = cdr.serialize(
        {"header": {"frame_id": "ab"}, "name": ["j"], "position": [1.5]},
        "sensor_msgs/msg/JointState",
    )
    decoded = TS.deserialize_cdr(raw, "sensor_msgs/msg/JointState")
    assert decoded.header.frame_id == "ab" and decoded.header.stamp.sec == 0
    assert decoded.name == ["j"] and decoded.position.tolist() == [1.5]
    assert decoded.velocity.size == 0 and decoded.effort.size == 0


@pytest.mark.parametrize(
    "raw, match",
    [
        (b"", "encapsulation"),
        (b"\x00\x02\x00\x00" + bytes(16), "encapsulation"),  # parameter-list CDR
        (b"\x00\x01\x00\x00" + bytes(6), "not a serialized"),
        (b"\x00\x01\x00\x00" + bytes(8) + b"\x05\x00\x00\x00ab", "not a serialized"),
        (b"\x00\x01\x00\x00" + bytes(8) + b"\x02\x00\x00\x00a\x01" + bytes(40), "NUL"),
        (b"\x00\x01\x00\x00" + bytes(8) + b"\x02\x00\x00\x00\xff\x00" + bytes(40), "utf-8"),
    ],
)
def test_garbage_is_refused(raw, match):
    with pytest.raises(ValueError, match=match):
        cdr.deserialize(raw, "geometry_msgs/msg/PoseStamped")


def test_unknown_types_are_refused():
    with pytest.raises(ValueError, match="not defined"):
        cdr.deserialize(cdr.CDR_HEADER + bytes(8), "my_msgs/msg/Nothing")


def test_trailing_bytes_are_ignored():
    msg = random_message("sensor_msgs/msg/JointState", np.random.default_rng(0))
    raw = bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    decoded = cdr.deserialize(raw + b"\xaa" * 8, "sensor_msgs/msg/JointState")
    assert plain(decoded) == plain(msg)


# ------------------------------------------------------------------------------ templates
def test_template_of_a_rosbags_message_writes_what_rosbags_reads():
    msg = T["geometry_msgs/msg/WrenchStamped"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="iiwa_link_0"
        ),
        wrench=T["geometry_msgs/msg/Wrench"](
            force=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            torque=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        ),
    )
    template = cdr.CdrTemplate(msg)
    template.view("wrench.force")[:] = [1.0, 2.0, 3.0]
    template.view("wrench.torque.z")[:] = 9.0
    template.set_stamp(2**31 * 1_000_000_000 - 1)
    decoded = TS.deserialize_cdr(template.to_bytes(), "geometry_msgs/msg/WrenchStamped")
    assert (decoded.wrench.force.x, decoded.wrench.force.y, decoded.wrench.force.z) == (1, 2, 3)
    assert decoded.wrench.torque.z == 9.0 and decoded.header.frame_id == "iiwa_link_0"
    assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == (2**31 - 1, 999_999_999)


@pytest.mark.parametrize("frame_id", ["", "a", "ab", "abc", "abcd", "abcde", "abcdef", "äbcdefg"])
def test_joint_state_template_equals_rosbags_bytes(frame_id):
    template = cdr.joint_state_template(JOINT_NAMES, frame_id=frame_id)
    rng = np.random.default_rng(len(frame_id))
    values = {name: rng.standard_normal(7) for name in ("position", "velocity", "effort")}
    for name, v in values.items():
        template.view(name)[:] = v
    template.set_stamp(1_700_000_000_123_456_789)
    msg = T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=123_456_789),
            frame_id=frame_id,
        ),
        name=list(JOINT_NAMES),
        **values,
    )
    assert template.to_bytes() == bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def test_template_views_refuse_what_is_not_one_run():
    template = cdr.joint_state_template(["a"], arrays=("position",))
    with pytest.raises(KeyError, match="no numeric field 'pose'"):
        template.view("pose")
    with pytest.raises(ValueError, match="contiguous"):
        template.view("header.stamp")
    with pytest.raises(ValueError, match="no header.stamp"):
        cdr.CdrTemplate(T["std_msgs/msg/String"](data="x")).set_stamp(1)


# ------------------------------------------------------------------------------ readers
def header(frame_id: str, sec: int = 1_765_000_000, nanosec: int = 123_456_789):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def joint_state_bytes(names, positions, frame_id="", velocity=(), little_endian=True) -> bytes:
    msg = T["sensor_msgs/msg/JointState"](
        header=header(frame_id),
        name=list(names),
        position=np.asarray(positions, dtype=np.float64),
        velocity=np.asarray(velocity, dtype=np.float64),
        effort=np.zeros(0),
    )
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/JointState", little_endian=little_endian))


def fill_padding(raw: bytes, msg_type: str) -> bytes:
    """``raw`` with its alignment padding set to 0xAA, as uninitialised Fast CDR buffers may be."""
    _, _, padding = cdr.cdr_layout(TS.deserialize_cdr(raw, msg_type))
    filled = bytearray(raw)
    for start, stop in padding:
        filled[start:stop] = b"\xaa" * (stop - start)
    return bytes(filled)


@pytest.mark.parametrize("frame_id", FRAME_IDS)
@pytest.mark.parametrize("names", NAME_SETS)
def test_joint_state_reader_reads_in_place(frame_id, names, monkeypatch):
    def serialize(names, positions, frame_id, velocity):
        raw = joint_state_bytes(names, positions, frame_id, velocity)
        return fill_padding(raw, "sensor_msgs/msg/JointState") + b"\xaa" * 8  # and junk at the end

    check_read_in_place(serialize, frame_id, names, monkeypatch)


@pytest.mark.parametrize("names, positions, expected", FALLBACK_CASES)
@pytest.mark.parametrize("little_endian", [True, False])
def test_joint_state_reader_falls_back_with_the_errors_of_joint_positions(
    names, positions, expected, little_endian
):
    raw = joint_state_bytes(names, list(positions), little_endian=little_endian)
    check_positions(cdr.JointStateCdrReader(JOINT_NAMES).positions, raw, expected)


def test_joint_state_reader_reads_a_big_endian_message_with_the_expected_names():
    raw = joint_state_bytes(JOINT_NAMES, np.arange(7.0), "base", little_endian=False)
    np.testing.assert_array_equal(cdr.JointStateCdrReader(JOINT_NAMES).positions(raw), range(7))


@pytest.mark.parametrize("raw", [b"", cdr.CDR_HEADER + bytes(12), b"garbage" * 9])
def test_joint_state_reader_refuses_garbage(raw):
    with pytest.raises(ValueError):
        cdr.JointStateCdrReader(JOINT_NAMES).positions(raw)


def pose_stamped_bytes(frame_id, values, little_endian=True) -> bytes:
    p, o = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    msg = T["geometry_msgs/msg/PoseStamped"](
        header=header(frame_id),
        pose=T["geometry_msgs/msg/Pose"](position=p(*values[:3]), orientation=o(*values[3:])),
    )
    return bytes(
        TS.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped", little_endian=little_endian)
    )


@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_pose_stamped_read_in_place(frame_id, monkeypatch):
    values = [*np.random.default_rng(len(frame_id)).standard_normal(6), np.nan]
    raw = fill_padding(pose_stamped_bytes(frame_id, values), "geometry_msgs/msg/PoseStamped")
    cdr.pose_stamped_of_cdr(raw)  # the reader is built before the full decoder is blocked
    monkeypatch.setattr(cdr, "deserialize", lambda *a: pytest.fail("decoded in full"))
    stamp_ns, read_frame, position, quaternion = cdr.pose_stamped_of_cdr(raw + b"\x01\x02\x03")
    assert stamp_ns == 1_765_000_000_123_456_789 and read_frame == frame_id
    np.testing.assert_array_equal([*position, *quaternion], values)  # NaN stays NaN
    assert cdr.stamp_ns_of_cdr(raw) == stamp_ns


def test_pose_stamped_in_big_endian_is_decoded_in_full():
    raw = pose_stamped_bytes("iiwa_link_0", [0.25, 0, 0, 0, 0, 0, 1.0], little_endian=False)
    assert cdr.pose_stamped_of_cdr(raw) == (
        1_765_000_000_123_456_789,
        "iiwa_link_0",
        (0.25, 0.0, 0.0),
        (0.0, 0.0, 0.0, 1.0),
    )
    with pytest.raises(ValueError, match="little-endian"):
        cdr.stamp_ns_of_cdr(raw)


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        cdr.CDR_HEADER,
        cdr.CDR_HEADER + bytes(20),
        b"garbage" * 3,
        pose_stamped_bytes("abc", [0.0] * 7)[:-1],  # one byte short
    ],
)
def test_bytes_that_are_no_pose_stamped_are_refused(raw):
    with pytest.raises(ValueError):
        cdr.pose_stamped_of_cdr(raw)


def test_readers_need_a_header_first():
    with pytest.raises(ValueError, match="does not start with a std_msgs/msg/Header"):
        cdr.stamped_values([], "geometry_msgs/msg/Pose", "position")


# ------------------------------------------------------------------------------ batches
def stamped_messages(msgtype: str, n: int, rng):
    """``n`` random messages of ``msgtype`` with frame_ids of every length modulo 8."""
    messages = []
    for i in range(n):
        msg = random_message(msgtype, rng)
        msg.header.frame_id = "f" * (i % 11)
        messages.append(msg)
    return messages


@pytest.mark.parametrize(
    "msgtype, path",
    [
        ("geometry_msgs/msg/Vector3Stamped", "vector"),
        ("geometry_msgs/msg/PointStamped", "point"),
        ("geometry_msgs/msg/PoseStamped", "pose.position"),
        ("geometry_msgs/msg/PoseStamped", "pose"),
        ("geometry_msgs/msg/WrenchStamped", "wrench.force"),
        ("geometry_msgs/msg/WrenchStamped", "wrench.torque.y"),
        ("sensor_msgs/msg/BatteryState", "voltage"),  # sequences and strings after it
        ("geometry_msgs/msg/TransformStamped", "transform.rotation"),  # a string before it
        ("sensor_msgs/msg/Imu", "orientation_covariance"),
        ("sensor_msgs/msg/Range", "radiation_type"),
    ],
)
def test_stamped_values_equal_rosbags_decoding(msgtype, path):
    rng = np.random.default_rng(7)
    messages = stamped_messages(msgtype, 40, rng)
    raws = [
        bytes(TS.serialize_cdr(m, msgtype, little_endian=i % 5 != 4))
        for i, m in enumerate(messages)
    ]
    decoded = [TS.deserialize_cdr(raw, msgtype) for raw in raws]
    raws[3] += b"\xaa" * 5  # junk after the message
    stamps, values = cdr.stamped_values(raws, msgtype, path)
    expected_stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in decoded]
    np.testing.assert_array_equal(stamps, expected_stamps)
    expected = [flatten(plain(at_path(m, path))) for m in decoded]
    np.testing.assert_array_equal(values, np.array(expected, dtype=values.dtype))


def test_stamped_values_read_the_common_case_in_one_pass(monkeypatch):
    """Little-endian messages of the default layout need no decoding one by one."""
    msgtype = "geometry_msgs/msg/PoseStamped"
    messages = stamped_messages(msgtype, 30, np.random.default_rng(1))
    raws = [fill_padding(bytes(TS.serialize_cdr(m, msgtype)), msgtype) for m in messages]
    cdr.stamped_values(raws[:1], msgtype, "pose.position")
    monkeypatch.setattr(cdr, "deserialize", lambda *a: pytest.fail("decoded one by one"))
    stamps, values = cdr.stamped_values(raws, msgtype, "pose.position")
    np.testing.assert_array_equal(
        values, [[p.x, p.y, p.z] for p in (m.pose.position for m in messages)]
    )
    assert stamps.dtype == np.int64 and values.dtype == np.float64


def test_stamped_values_of_nothing_and_of_misuse():
    stamps, values = cdr.stamped_values([], "geometry_msgs/msg/WrenchStamped", "wrench.force")
    assert stamps.shape == (0,) and values.shape == (0, 3)
    with pytest.raises(KeyError, match="no numeric field 'wrench.velocity'"):
        cdr.stamped_values([], "geometry_msgs/msg/WrenchStamped", "wrench.velocity")
    with pytest.raises(ValueError, match="no fixed number"):
        cdr.stamped_values([], "sensor_msgs/msg/JointState", "position")
    with pytest.raises(ValueError, match="in the header"):
        cdr.stamped_values([], "sensor_msgs/msg/JointState", "header.stamp.sec")
    with pytest.raises(ValueError, match="not a serialized"):
        cdr.stamped_values(
            [cdr.CDR_HEADER + bytes(30)], "geometry_msgs/msg/WrenchStamped", "wrench"
        )


# ------------------------------------------------------------------------------ no rclpy
def test_cdr_imports_no_rclpy_and_no_generated_messages():
    script = (
        "import sys\n"
        "from iiwa_common import cdr\n"
        "t = cdr.joint_state_template(['a'])\n"
        "cdr.JointStateCdrReader(['a']).positions(t.to_bytes())\n"
        "cdr.stamped_values([t.to_bytes()], 'geometry_msgs/msg/PointStamped', 'point')\n"
        "cdr.pose_stamped_of_cdr(cdr.serialize({}, 'geometry_msgs/msg/PoseStamped'))\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('rclpy', 'sensor_msgs', 'geometry_msgs', 'std_msgs', 'rosidl_parser')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "[]", out.stdout


# ------------------------------------------------------------------------------ a recorded bag
SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "sample_trial"


@pytest.fixture(scope="module")
def sample_messages():
    """{topic: (msgtype, [raw CDR])} of the sample trial, as the recorder wrote it."""
    messages: dict[str, tuple[str, list[bytes]]] = {}
    with AnyReader([SAMPLE], default_typestore=TS) as reader:
        for connection, _, raw in reader.messages():
            messages.setdefault(connection.topic, (connection.msgtype, []))[1].append(bytes(raw))
    return messages


def test_a_recorded_bag_decodes_as_rosbags_decodes_it(sample_messages):
    for topic, (msgtype, raws) in sample_messages.items():
        for raw in raws[:: max(1, len(raws) // 300)]:
            decoded = cdr.deserialize(raw, msgtype)
            assert plain(decoded) == plain(TS.deserialize_cdr(raw, msgtype)), topic


def test_a_recorded_bag_is_read_in_place_as_rosbags_decodes_it(sample_messages, monkeypatch):
    every = 10  # of the messages (to keep the oracle's time short)
    sample = {
        topic: (msgtype, raws[::every]) for topic, (msgtype, raws) in sample_messages.items()
    }
    decoded = {
        topic: [TS.deserialize_cdr(raw, msgtype) for raw in raws]
        for topic, (msgtype, raws) in sample.items()
        if topic in ("/iiwa/ee_pose", "/iiwa/ee_wrench", "/perturbation/offset", "/joint_states")
    }
    reader = cdr.JointStateCdrReader(decoded["/joint_states"][0].name)
    monkeypatch.setattr(cdr, "deserialize", lambda *a: pytest.fail("decoded in full"))
    for topic, path in (
        ("/iiwa/ee_pose", "pose"),
        ("/iiwa/ee_wrench", "wrench"),
        ("/perturbation/offset", "vector"),
    ):
        msgtype, raws = sample[topic]
        stamps, values = cdr.stamped_values(raws, msgtype, path)
        expected = [flatten(plain(at_path(m, path))) for m in decoded[topic]]
        np.testing.assert_array_equal(values, expected)
        np.testing.assert_array_equal(
            stamps, [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in decoded[topic]]
        )
    _, raws = sample["/joint_states"]
    for raw, msg in zip(raws, decoded["/joint_states"], strict=True):
        np.testing.assert_array_equal(reader.positions(raw), msg.position)
