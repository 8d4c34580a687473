"""Message conversions, named QoS profiles and direct (executor-free) message taking for the nodes.

Everything here converts between ROS messages and numpy arrays and holds no robot logic, so the
simulator and the recorder reuse it. Times are integer nanoseconds; poses are 4x4 ``T_frame_child``;
quaternions ``(x, y, z, w)``.

Taking messages without the executor
------------------------------------
A ``SingleThreadedExecutor`` wake-up costs about 0.5 ms of CPU here (FEASIBILITY.md, section 8),
so the 1 kHz paths run in their own threads and take messages directly, the way rclpy's executor
does internally (``executors.py``, ``_take_subscription``)::

    with sub.handle:
        msg_info = sub.handle.take_message(sub.msg_type, sub.raw)   # (msg, info) or None

``info`` is a dict with ``source_timestamp`` and ``received_timestamp`` [ns, system clock],
``publication_sequence_number`` and ``reception_sequence_number``. Subscriptions used this way are
created with a no-op callback and must not be spun by an executor as well (it would take the
messages first: put them in a :class:`DirectTakeCallbackGroup`); :func:`take_newest` and
:func:`take_all` wrap this; :class:`SubscriptionWaiter` blocks a thread until a message is there.

Publishing pre-serialized messages
----------------------------------
``Publisher.publish`` also takes ``bytes``, the serialized message (CDR), and then skips the
conversion of the Python message to C, which for a JointState of 7 joints costs more than the
DDS write itself. :class:`CdrTemplate` serializes a message of fixed layout (names, frame ids and
array lengths do not change) once and exposes its numeric fields as writable numpy views into
the bytes; a cyclic loop writes the new values and the stamp and publishes ``to_bytes()``.
The other way, :class:`JointStateCdrReader` reads joint positions straight from the bytes a
``raw=True`` subscription takes (a third of the cost of taking a JointState message).
"""

from __future__ import annotations

import array
import struct
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseStamped
from numpy.typing import NDArray
from rclpy.callback_groups import CallbackGroup
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.subscription import Subscription
from rosidl_parser.definition import (
    AbstractNestedType,
    AbstractString,
    AbstractWString,
    Array,
    BasicType,
    NamespacedType,
)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from .kinematics import matrix_to_quaternion, quaternion_to_matrix

__all__ = [
    "REALTIME_QOS",
    "RELIABLE_REALTIME_QOS",
    "RECORDER_QOS",
    "DIAGNOSTICS_QOS",
    "realtime_qos",
    "ns_to_stamp",
    "stamp_to_ns",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "pose_to_arrays",
    "pose_to_matrix",
    "matrix_to_pose",
    "pose_stamped",
    "point_to_array",
    "joint_state",
    "joint_positions",
    "float64_multi_array",
    "diagnostic_array",
    "DirectTakeCallbackGroup",
    "take_newest",
    "take_all",
    "SubscriptionWaiter",
    "stamp_ns_of_cdr",
    "pose_stamped_of_cdr",
    "CdrField",
    "CdrTemplate",
    "cdr_layout",
    "joint_state_template",
    "JointStateCdrReader",
]

# ------------------------------------------------------------------------------------------ QoS
#: Real-time streams (targets, commands, joint states): a stale sample is worthless.
REALTIME_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
#: The same stream where every sample counts (e.g. a reliable driver link).
RELIABLE_REALTIME_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: Recorder: reliable with a deep queue, taken in batches; nothing may be dropped.
RECORDER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: Diagnostics at 1-10 Hz.
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE
)

_RELIABILITY = {
    "best_effort": ReliabilityPolicy.BEST_EFFORT,
    "reliable": ReliabilityPolicy.RELIABLE,
}


def realtime_qos(reliability: str = "best_effort", depth: int = 1) -> QoSProfile:
    """Keep-last, volatile profile for a real-time stream; ``reliability`` 'best_effort' or 'reliable'."""
    if reliability not in _RELIABILITY:
        raise ValueError(f"{reliability=} must be one of {sorted(_RELIABILITY)}")
    if depth < 1:
        raise ValueError(f"{depth=} must be >= 1")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=_RELIABILITY[reliability],
        durability=DurabilityPolicy.VOLATILE,
    )


# ------------------------------------------------------------------------------------------ time
def stamp_to_ns(stamp: Time) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(t_ns: int) -> Time:
    """builtin_interfaces/Time of integer nanoseconds (>= 0)."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


# ------------------------------------------------------------------------------------------ poses
def pose_to_arrays(pose: Pose) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(position (3,) [m], quaternion (4,) (x, y, z, w))`` of a Pose, unchecked (may hold NaN)."""
    p, o = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w])


def pose_to_matrix(pose: Pose) -> NDArray[np.float64]:
    """4x4 transform of a Pose; the quaternion is normalised (``ValueError`` if it cannot be)."""
    position, quaternion = pose_to_arrays(pose)
    if not np.all(np.isfinite(position)):
        raise ValueError(f"position {position!r} is not finite")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(quaternion)
    T[:3, 3] = position
    return T


def matrix_to_pose(T: NDArray[np.float64]) -> Pose:
    """Pose of a 4x4 transform (quaternion with w >= 0)."""
    x, y, z, w = matrix_to_quaternion(T[:3, :3])
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(x),
        float(y),
        float(z),
        float(w),
    )
    return pose


def pose_stamped(T: NDArray[np.float64], frame_id: str, stamp_ns: int) -> PoseStamped:
    """PoseStamped of a 4x4 transform ``T_frame_child`` in ``frame_id``."""
    msg = PoseStamped()
    msg.header.frame_id = frame_id
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.pose = matrix_to_pose(T)
    return msg


def point_to_array(point: Point) -> NDArray[np.float64]:
    """(3,) array [m] of a Point, unchecked."""
    return np.array([point.x, point.y, point.z])


# ------------------------------------------------------------------------------------------ joints
def joint_state(
    names: Sequence[str], positions: NDArray[np.float64], stamp_ns: int, frame_id: str = ""
) -> JointState:
    """JointState with ``names`` and ``positions`` [rad] (no velocities or efforts)."""
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = array.array("d", np.asarray(positions, dtype=np.float64).tobytes())
    return msg


def joint_positions(msg: JointState, names: Sequence[str]) -> NDArray[np.float64]:
    """Positions [rad] of ``names`` from a JointState whose joints may come in any order.

    Raises
    ------
    ValueError
        If a joint of ``names`` is missing, a name appears twice, or names and positions differ
        in length.
    """
    if len(msg.position) != len(msg.name):
        raise ValueError(f"JointState has {len(msg.name)} names but {len(msg.position)} positions")
    positions = np.asarray(msg.position, dtype=np.float64)
    if list(msg.name) == list(names):
        return positions.copy()
    index = {name: i for i, name in enumerate(msg.name)}
    if len(index) != len(msg.name):
        raise ValueError(f"JointState names a joint twice: {list(msg.name)}")
    missing = [name for name in names if name not in index]
    if missing:
        raise ValueError(f"JointState lacks joints {missing}")
    return positions[[index[name] for name in names]]


def float64_multi_array(values: NDArray[np.float64]) -> Float64MultiArray:
    """Float64MultiArray with ``values`` (no layout: what ros2_control's forward command controller takes)."""
    msg = Float64MultiArray()
    msg.data = array.array("d", np.asarray(values, dtype=np.float64).tobytes())
    return msg


# ------------------------------------------------------------------------------------------ diagnostics
_LEVELS = {
    "OK": DiagnosticStatus.OK,
    "WARN": DiagnosticStatus.WARN,
    "ERROR": DiagnosticStatus.ERROR,
    "STALE": DiagnosticStatus.STALE,
}


def diagnostic_array(
    stamp_ns: int, name: str, hardware_id: str, level: str, message: str, values: Mapping[str, Any]
) -> DiagnosticArray:
    """DiagnosticArray with one status; ``level`` 'OK', 'WARN', 'ERROR' or 'STALE'; values as strings."""
    status = DiagnosticStatus(
        level=_LEVELS[level], name=name, message=message, hardware_id=hardware_id
    )
    status.values = [
        KeyValue(key=str(key), value=f"{value:.6g}" if isinstance(value, float) else str(value))
        for key, value in values.items()
    ]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


# ------------------------------------------------------------------------------------------ taking
class DirectTakeCallbackGroup(CallbackGroup):
    """Callback group no executor waits on or runs: its subscriptions are taken directly.

    Executors gather only entities whose group ``can_execute`` (rclpy ``executors.py``), so a
    subscription in this group costs the executor nothing and its messages stay queued for
    :func:`take_newest` / :func:`take_all`.
    """

    def can_execute(self, entity: Any) -> bool:
        return False

    def beginning_execution(self, entity: Any) -> bool:
        return False

    def ending_execution(self, entity: Any) -> None:
        pass


def take_all(
    sub: Subscription, max_messages: int | None = None
) -> list[tuple[Any, dict[str, Any]]]:
    """Take every queued message of ``sub`` without an executor: ``[(msg, info), ...]``, oldest first.

    ``max_messages`` bounds one call under a flood. Raises ``rclpy.exceptions.InvalidHandle`` if the
    subscription was destroyed.
    """
    taken = []
    with sub.handle:
        while max_messages is None or len(taken) < max_messages:
            msg_info = sub.handle.take_message(sub.msg_type, sub.raw)
            if msg_info is None:
                break
            taken.append(msg_info)
    return taken


def take_newest(sub: Subscription) -> tuple[Any, dict[str, Any]] | None:
    """Drain ``sub`` and return only the newest ``(msg, info)``, or None if nothing was queued."""
    newest = None
    with sub.handle:
        while True:
            msg_info = sub.handle.take_message(sub.msg_type, sub.raw)
            if msg_info is None:
                return newest
            newest = msg_info


class SubscriptionWaiter:
    """Block the calling thread until one of the subscriptions has a message (an rcl wait set, no executor).

    The wait releases the GIL and returns as soon as DDS delivers, or after the timeout. Use it
    from one thread only, and stop that thread before the subscriptions are destroyed.
    """

    def __init__(self, sub: Subscription, context: Any, *more: Subscription) -> None:
        self._subs = (sub, *more)
        self._wait_set = _rclpy.WaitSet(len(self._subs), 0, 0, 0, 0, 0, context.handle)

    def wait(self, timeout_s: float) -> None:
        """Return when a subscription has data or after ``timeout_s`` [s]."""
        wait_set = self._wait_set
        wait_set.clear_entities()
        with (
            ExitStack() as held
        ):  # held across the wait: no subscription can be destroyed under it
            for sub in self._subs:
                held.enter_context(sub.handle)
                wait_set.add_subscription(sub.handle)
            wait_set.wait(max(0, int(timeout_s * 1e9)))


# ------------------------------------------------------------------------------------------ raw CDR
#: The encapsulation header of a serialized ROS 2 message: ``00 01 00 00`` = plain CDR (XCDR1),
#: little endian. Alignment counts from the byte after it.
CDR_HEADER = b"\x00\x01\x00\x00"
_CDR_ORIGIN = len(CDR_HEADER)
#: numpy dtypes (little endian) of the IDL basic types; plain CDR aligns each to its size.
_CDR_DTYPES = {
    name: np.dtype(code)
    for names, code in (
        (("boolean",), "?"),
        (("octet", "char", "uint8"), "u1"),
        (("int8",), "i1"),
        (("int16", "short"), "<i2"),
        (("uint16", "unsigned short"), "<u2"),
        (("int32", "long"), "<i4"),
        (("uint32", "unsigned long"), "<u4"),
        (("int64", "long long"), "<i8"),
        (("uint64", "unsigned long long"), "<u8"),
        (("float",), "<f4"),
        (("double",), "<f8"),
    )
    for name in names
}
_CDR_LENGTH = np.dtype("<u4")  # sequence and string lengths
#: rosidl gives a message without fields this uint8 member (it is serialized).
_EMPTY_STRUCTURE_MEMBER = "structure_needs_at_least_one_member"


@dataclass(frozen=True)
class CdrField:
    """A numeric field of a serialized message: ``count`` values of ``dtype`` at byte ``offset``.

    ``offset`` counts from the start of the serialized bytes (the encapsulation header included);
    ``count`` is 1 for a scalar, the length for an array or sequence (its elements are contiguous).
    """

    offset: int
    dtype: np.dtype
    count: int


class _CdrLayoutBuilder:
    """Walks a message in CDR order and records where each field goes and which bytes are padding."""

    def __init__(self) -> None:
        self.size = _CDR_ORIGIN
        self.fields: dict[str, CdrField] = {}
        self.padding: list[tuple[int, int]] = []

    def _align(self, alignment: int) -> None:
        start = self.size
        self.size += -(self.size - _CDR_ORIGIN) % alignment
        if self.size > start:
            self.padding.append((start, self.size))

    def numbers(self, path: str, dtype: np.dtype, count: int) -> None:
        if count:  # Fast CDR and rosbags do not align an empty sequence's (absent) elements
            self._align(dtype.itemsize)
        self.fields[path] = CdrField(self.size, dtype, count)
        self.size += dtype.itemsize * count

    def length(self, path: str, count: int) -> None:
        self.numbers(path, _CDR_LENGTH, 1)
        del self.fields[path]  # a length is fixed by the template: not a field to write

    def string(self, path: str, value: str) -> None:
        encoded = value.encode("utf-8")
        self.length(path, len(encoded) + 1)  # the length counts the terminating NUL
        self.size += len(encoded) + 1

    def message(self, msg: Any, prefix: str) -> None:
        names = list(msg.get_fields_and_field_types())
        if not names:
            self.numbers(prefix + _EMPTY_STRUCTURE_MEMBER, _CDR_DTYPES["uint8"], 1)
        for name, slot_type in zip(names, msg.SLOT_TYPES):
            self.value(slot_type, getattr(msg, name), prefix + name)

    def value(self, slot_type: Any, value: Any, path: str) -> None:
        if isinstance(slot_type, BasicType):
            self.numbers(path, _CDR_DTYPES[slot_type.typename], 1)
        elif isinstance(slot_type, AbstractWString):
            raise NotImplementedError(f"{path}: wide strings are not supported")
        elif isinstance(slot_type, AbstractString):
            self.string(path, value)
        elif isinstance(slot_type, NamespacedType):
            self.message(value, path + ".")
        elif isinstance(
            slot_type, AbstractNestedType
        ):  # fixed array, bounded or unbounded sequence
            if not isinstance(slot_type, Array):
                self.length(path, len(value))
            element = slot_type.value_type
            if isinstance(element, BasicType):
                self.numbers(path, _CDR_DTYPES[element.typename], len(value))
            else:
                for i, item in enumerate(value):
                    self.value(element, item, f"{path}[{i}]")
        else:
            raise NotImplementedError(f"{path}: type {slot_type!r} is not supported")


def cdr_layout(msg: Any) -> tuple[int, dict[str, CdrField], list[tuple[int, int]]]:
    """``(size, fields, padding)`` of ``msg`` serialized as plain little-endian CDR (what rmw sends).

    ``size`` [bytes] includes the 4-byte encapsulation header; ``fields`` maps dotted paths
    (``'header.stamp.sec'``, ``'position'``, ``'status[0].level'``) of every basic-typed field,
    array and sequence of basic types to its :class:`CdrField`; ``padding`` lists the
    ``[start, stop)`` byte ranges of alignment padding. Wide strings are not supported.
    """
    builder = _CdrLayoutBuilder()
    builder.message(msg, "")
    return builder.size, builder.fields, builder.padding


class CdrTemplate:
    """The serialized bytes of one message whose numeric fields are rewritten in place.

    Parameters
    ----------
    msg : a ROS message with the final layout: strings and the lengths of sequences are fixed
        from here on, only numbers (and the stamp) change.

    Notes
    -----
    The bytes are ``rclpy.serialization.serialize_message(msg)`` cut to the true CDR size
    (rmw_fastrtps sizes its buffer by an estimate, which for some types leaves junk bytes at the
    end that strict readers such as rosbags refuse) with the alignment padding zeroed (Fast CDR
    leaves it uninitialised), so equal messages give equal bytes, the bytes rosbags writes. The
    layout is checked at construction: the bytes deserialize to ``msg``.

    Not thread-safe: one thread writes the views and publishes.
    """

    def __init__(self, msg: Any) -> None:
        size, self._fields, padding = cdr_layout(msg)
        serialized = serialize_message(msg)
        if serialized[:_CDR_ORIGIN] != CDR_HEADER or len(serialized) < size:
            raise ValueError(
                f"{type(msg).__name__}: serialized as {len(serialized)} bytes with header "
                f"{serialized[:_CDR_ORIGIN]!r}, expected at least {size} bytes of little-endian CDR"
            )
        self._buffer = bytearray(serialized[:size])
        for start, stop in padding:
            self._buffer[start:stop] = bytes(stop - start)
        if deserialize_message(bytes(self._buffer), type(msg)) != msg:
            raise ValueError(
                f"{type(msg).__name__}: the computed CDR layout does not reproduce the message"
            )
        self.msg_type = type(msg)
        stamp = self._fields.get("header.stamp.sec")
        self._stamp_offset = None if stamp is None else stamp.offset

    @property
    def fields(self) -> Mapping[str, CdrField]:
        """Every numeric field by dotted path (see :func:`cdr_layout`)."""
        return self._fields

    def __len__(self) -> int:
        return len(self._buffer)

    def view(self, path: str) -> NDArray[Any]:
        """Writable numpy view of the values at ``path``, into the bytes.

        ``path`` names a basic field, an array or sequence of a basic type (``'position'``), or
        a nested message or sequence of messages whose fields are all of one numeric type and
        contiguous (``'pose'`` of a PoseStamped: x, y, z, qx, qy, qz, qw as 7 float64).

        Raises
        ------
        KeyError
            If no field has that path.
        ValueError
            If the fields under ``path`` are of mixed types or not contiguous.
        """
        if path in self._fields:
            parts = [self._fields[path]]
        else:
            parts = [
                f for name, f in self._fields.items() if name.startswith((path + ".", path + "["))
            ]
            if not parts:
                raise KeyError(
                    f"{self.msg_type.__name__} has no numeric field {path!r}; fields: {sorted(self._fields)}"
                )
        first, dtype = parts[0], parts[0].dtype
        expected = first.offset
        for part in parts:
            if part.dtype != dtype or part.offset != expected:
                raise ValueError(f"{path!r}: its fields are not one contiguous run of {dtype}")
            expected += part.count * dtype.itemsize
        return np.frombuffer(
            self._buffer,
            dtype=dtype,
            count=(expected - first.offset) // dtype.itemsize,
            offset=first.offset,
        )

    def set_stamp(self, t_ns: int) -> None:
        """Write ``header.stamp`` (integer ns >= 0)."""
        if self._stamp_offset is None:
            raise ValueError(f"{self.msg_type.__name__} has no header.stamp")
        struct.pack_into("<iI", self._buffer, self._stamp_offset, *divmod(t_ns, 1_000_000_000))

    def to_bytes(self) -> bytes:
        """The serialized message as it is now, for ``Publisher.publish`` (a copy)."""
        return bytes(self._buffer)

    def to_message(self) -> Any:
        """The message as it is now (deserialized: slow, for tests and checks)."""
        return deserialize_message(bytes(self._buffer), self.msg_type)


def joint_state_template(
    names: Sequence[str],
    arrays: Sequence[str] = ("position", "velocity", "effort"),
    frame_id: str = "",
) -> CdrTemplate:
    """CdrTemplate of a JointState with ``names`` and, of ``arrays``, one zero per joint.

    Write the values through ``template.view('position')`` etc.; the arrays not named stay empty.
    """
    unknown = set(arrays) - {"position", "velocity", "effort"}
    if unknown:
        raise ValueError(f"arrays={arrays!r}: {sorted(unknown)} are not JointState arrays")
    msg = JointState(name=list(names))
    msg.header.frame_id = frame_id
    for name in arrays:
        setattr(msg, name, array.array("d", bytes(8 * len(names))))
    return CdrTemplate(msg)


def stamp_ns_of_cdr(raw: bytes) -> int:
    """Header stamp [ns] of a serialized (little-endian CDR) message whose first field is a std_msgs/Header."""
    if raw[:_CDR_ORIGIN] != CDR_HEADER or len(raw) < _CDR_ORIGIN + 8:
        raise ValueError("not a little-endian CDR message with a header")
    sec, nanosec = struct.unpack_from("<iI", raw, _CDR_ORIGIN)
    return sec * 1_000_000_000 + nanosec


def pose_stamped_of_cdr(
    raw: bytes,
) -> tuple[int, str, tuple[float, float, float], tuple[float, float, float, float]]:
    """``(stamp_ns, frame_id, position xyz, quaternion xyzw)`` of a serialized geometry_msgs/PoseStamped.

    Read in place from little-endian CDR (what Fast DDS sends); anything else is deserialized.
    The values are not checked (NaN stays NaN): validation is the caller's.

    Raises
    ------
    ValueError
        If the bytes are no PoseStamped.
    """
    if raw[:_CDR_ORIGIN] == CDR_HEADER and len(raw) >= 16:
        sec, nanosec, frame_id_length = struct.unpack_from("<iII", raw, _CDR_ORIGIN)
        frame_id_end = 16 + frame_id_length  # the length counts the NUL
        values_at = frame_id_end + (-(frame_id_end - _CDR_ORIGIN) % 8)
        if frame_id_length >= 1 and values_at + 56 <= len(raw) and raw[frame_id_end - 1] == 0:
            try:
                frame_id = raw[16 : frame_id_end - 1].decode("utf-8")
            except UnicodeDecodeError:
                frame_id = None
            if frame_id is not None:
                values = struct.unpack_from("<7d", raw, values_at)
                return sec * 1_000_000_000 + nanosec, frame_id, values[:3], values[3:]
    try:
        msg = deserialize_message(raw, PoseStamped)
    except Exception as err:  # noqa: BLE001 - rclpy raises various types for bad bytes
        raise ValueError(f"not a serialized PoseStamped: {err}") from err
    position, orientation = msg.pose.position, msg.pose.orientation
    return (
        stamp_to_ns(msg.header.stamp),
        msg.header.frame_id,
        (position.x, position.y, position.z),
        (orientation.x, orientation.y, orientation.z, orientation.w),
    )


class JointStateCdrReader:
    """Joint positions of ``names`` from a serialized JointState (the bytes of a ``raw=True`` take).

    Fast path: the message names exactly ``names``, in that order, with one position each; the
    positions are then read in place (any frame_id, stamp, velocities and efforts). Any other
    message is deserialized and goes through :func:`joint_positions`, with its errors. The fast
    path compares the serialized names with those of ``names`` byte for byte.
    """

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        # the serialized name sequence: count, then per name a 4-aligned length (with the NUL) and
        # the bytes. It starts 4-aligned, so alignment within it is alignment in the message. The
        # padding between names is not compared (Fast CDR leaves it uninitialised): the block is
        # kept as its (offset, bytes) runs between paddings.
        runs = [(0, bytearray(struct.pack("<I", len(self.names))))]
        size = 4
        for name in self.names:
            encoded = name.encode("utf-8") + b"\x00"
            padding = -size % 4
            if padding:
                runs.append((size + padding, bytearray()))
            runs[-1][1].extend(struct.pack("<I", len(encoded)) + encoded)
            size += padding + 4 + len(encoded)
        self._name_runs = tuple((offset, bytes(run)) for offset, run in runs)
        self._names_size = size

    def positions(self, raw: bytes) -> NDArray[np.float64]:
        """(len(names),) positions [rad] in the order of ``names`` (a new array).

        Raises
        ------
        ValueError
            As :func:`joint_positions` (a joint missing or named twice, names and positions of
            different lengths).
        """
        if raw[:_CDR_ORIGIN] == CDR_HEADER and len(raw) >= 16:
            # header: stamp (8 bytes), frame_id (uint32 length with its NUL, bytes); 4-aligned names
            (frame_id_length,) = struct.unpack_from("<I", raw, 12)
            names_start = 16 + frame_id_length
            names_start += -(names_start - _CDR_ORIGIN) % 4
            names_end = names_start + self._names_size
            if all(
                raw[names_start + offset : names_start + offset + len(run)] == run
                for offset, run in self._name_runs
            ):
                count_at = names_end + (-(names_end - _CDR_ORIGIN) % 4)
                values_at = count_at + 4 + (-(count_at + 4 - _CDR_ORIGIN) % 8)
                n = len(self.names)
                if (
                    values_at + 8 * n <= len(raw)
                    and struct.unpack_from("<I", raw, count_at)[0] == n
                ):
                    return np.frombuffer(raw, dtype="<f8", count=n, offset=values_at).astype(
                        np.float64
                    )
        return joint_positions(deserialize_message(raw, JointState), self.names)
