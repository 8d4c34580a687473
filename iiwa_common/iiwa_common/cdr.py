"""Serialized ROS 2 messages (plain CDR): templates, in-place readers and batch decoding.

Everything here is built from one layout description of a message type, made from the message
definitions of a rosbags typestore (by default ROS 2 Jazzy's, loaded on first use). It imports
neither rclpy nor the generated message packages, so the offline analysis decodes bags with the
same code the nodes use on the wire.

Wire format
-----------
Plain CDR (XCDR1), what rmw_fastrtps sends and rosbags writes: a 4-byte encapsulation header
(:data:`CDR_HEADER`, ``00 01 00 00``, little endian; ``00 00 ..`` is big endian), then the fields
in the order of their definition. Each basic value is aligned to its size, counted from the byte
after the header. A string is a uint32 length that counts its terminating NUL, the UTF-8 bytes
and the NUL; a sequence is a uint32 count and its elements; a fixed array is its elements. The
(absent) elements of an empty sequence are not aligned, and a message without fields carries one
uint8. Bytes after the end of the message are ignored, as rmw ignores them (rclpy's serialized
buffers may be longer than the message).

What is built from the layout
-----------------------------
* :func:`serialize`, :func:`deserialize`: whole messages (decoding reads either byte order).
* :class:`CdrTemplate`, :func:`joint_state_template`: the bytes of a message of fixed layout
  (strings and sequence lengths stay as they are) with writable numpy views of its numbers,
  for ``Publisher.publish(bytes)``.
* :class:`JointStateCdrReader`, :func:`pose_stamped_of_cdr`, :func:`stamp_ns_of_cdr`: values
  read in place from the bytes of a ``raw=True`` take.
* :func:`stamped_values`: the header stamps and one numeric field of many messages of one type
  at once (numpy over all of them), for bags.

The in-place readers and :func:`stamped_values` locate the values from the end of
``header.frame_id``, the one string whose length differs between the messages of a stream: for
each of the 8 alignments of that end, the rest of the message has one layout, known in advance;
its fixed bytes (sequence lengths, names) are compared byte for byte, its padding is skipped
(Fast CDR leaves padding uninitialised). A message that does not fit is decoded in full.

Field paths are dotted: ``'header.stamp.sec'``, ``'pose'``, ``'status[0].level'``.
"""

from __future__ import annotations

import re
import struct
import weakref
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

__all__ = [
    "CDR_HEADER",
    "CdrField",
    "CdrTemplate",
    "JointStateCdrReader",
    "cdr_layout",
    "default_typestore",
    "deserialize",
    "joint_positions_by_name",
    "joint_state_template",
    "msgtype_of",
    "pose_stamped_of_cdr",
    "serialize",
    "stamp_ns_of_cdr",
    "stamped_values",
]

#: The encapsulation header of a little-endian plain-CDR message. Alignment counts from the byte
#: after it.
CDR_HEADER = b"\x00\x01\x00\x00"
_ORIGIN = len(CDR_HEADER)
#: IDL and ROS basic types: (numpy dtype, little endian; struct code). Plain CDR aligns each to
#: its size. ``byte`` is an octet (rosidl), ``char`` a uint8 (rosidl and rosbags).
_BASIC_TYPES: dict[str, tuple[np.dtype, str]] = {
    name: (np.dtype(dtype), code)
    for names, dtype, code in (
        (("bool", "boolean"), "?", "?"),
        (("byte", "octet", "char", "uint8"), "u1", "B"),
        (("int8",), "i1", "b"),
        (("int16", "short"), "<i2", "h"),
        (("uint16", "unsigned short"), "<u2", "H"),
        (("int32", "long"), "<i4", "i"),
        (("uint32", "unsigned long"), "<u4", "I"),
        (("int64", "long long"), "<i8", "q"),
        (("uint64", "unsigned long long"), "<u8", "Q"),
        (("float32", "float"), "<f4", "f"),
        (("float64", "double"), "<f8", "d"),
    )
    for name in names
}
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")  # header.stamp: sec, nanosec
_STAMP_AND_FRAME_ID_LENGTH = struct.Struct("<iII")
_FRAME_ID_LENGTH_AT = _ORIGIN + _STAMP.size
_FRAME_ID_AT = _FRAME_ID_LENGTH_AT + 4
#: The bytes before the frame_id of a message with a header, as a numpy record.
_HEAD = np.dtype(
    [("encapsulation", "u1", 4), ("sec", "<i4"), ("nanosec", "<u4"), ("frame_id_length", "<u4")]
)
#: rosidl gives a message without fields this uint8 member (it is serialized; rclpy hides it).
_EMPTY_STRUCTURE_MEMBER = "structure_needs_at_least_one_member"
_HEADER_TYPE = "std_msgs/msg/Header"
_JOINT_STATE = "sensor_msgs/msg/JointState"
_POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
_PATH_TOKEN = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


# ------------------------------------------------------------------------------------------ layout
@dataclass(frozen=True, eq=False)
class _Basic:
    typename: str
    dtype: np.dtype
    code: str  # struct format character


@dataclass(frozen=True, eq=False)
class _String:
    pass


@dataclass(frozen=True, eq=False)
class _Array:
    element: _Node
    length: int


@dataclass(frozen=True, eq=False)
class _Sequence:
    element: _Node


@dataclass(frozen=True, eq=False)
class _Struct:
    msgtype: str
    fields: tuple[tuple[str, _Node], ...]


_Node = _Basic | _String | _Array | _Sequence | _Struct
_STRING = _String()
_Reader = Callable[[Any, int], tuple[Any, int]]  # (buffer, offset) -> (value, offset after it)


@cache
def default_typestore() -> Typestore:
    """Return the rosbags typestore of ROS 2 Jazzy's message definitions (loaded on first use)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class _Types:
    """The layouts and decoders of one typestore's message types, built on first use."""

    def __init__(self, typestore: Typestore) -> None:
        self._fielddefs = typestore.fielddefs
        self._structs: dict[str, _Struct] = {}
        self._readers: dict[tuple[str, bool], _Reader] = {}
        self.stamped_tails: dict[str, tuple[_Tail, ...]] = {}

    def struct(self, msgtype: str) -> _Struct:
        """Return the layout of ``msgtype``; ``ValueError`` if the typestore does not define it."""
        layout = self._structs.get(msgtype)
        if layout is None:
            from rosbags.interfaces import Nodetype

            if msgtype not in self._fielddefs:
                raise ValueError(f"{msgtype=} is not defined in the typestore")

            def node(description: tuple[Any, Any]) -> _Node:
                kind, detail = description
                if kind == Nodetype.NAME:
                    return self.struct(detail)
                if kind == Nodetype.ARRAY:
                    return _Array(node(detail[0]), detail[1])
                if kind == Nodetype.SEQUENCE:
                    return _Sequence(node(detail[0]))
                typename = detail[0]
                if typename == "string":
                    return _STRING
                if typename not in _BASIC_TYPES:
                    raise NotImplementedError(f"{msgtype}: type {typename!r} is not supported")
                return _Basic(typename, *_BASIC_TYPES[typename])

            _constants, fields = self._fielddefs[msgtype]
            layout = _Struct(msgtype, tuple((name, node(desc)) for name, desc in fields))
            self._structs[msgtype] = layout
        return layout

    def reader(self, msgtype: str, little_endian: bool) -> _Reader:
        """Return the decoder of ``msgtype`` in one byte order."""
        key = (msgtype, little_endian)
        read = self._readers.get(key)
        if read is None:
            read = self._compile(self.struct(msgtype), "<" if little_endian else ">")
            self._readers[key] = read
        return read

    def _compile(self, node: _Node, order: str) -> _Reader:
        if isinstance(node, _Struct):
            members = [(name, self._compile(field, order)) for name, field in node.fields]

            def read_struct(buf: Any, pos: int) -> tuple[dict[str, Any], int]:
                value = {}
                for name, read in members:
                    value[name], pos = read(buf, pos)
                return value, pos

            return read_struct
        if isinstance(node, _Basic):
            unpack, size = struct.Struct(order + node.code).unpack_from, node.dtype.itemsize

            def read_basic(buf: Any, pos: int) -> tuple[Any, int]:
                pos += -(pos - _ORIGIN) % size
                return unpack(buf, pos)[0], pos + size

            return read_basic
        if isinstance(node, _String):
            return _string_reader(struct.Struct(order + "I").unpack_from)
        count_of = None
        if isinstance(node, _Sequence):
            count_of = self._compile(_Basic("uint32", *_BASIC_TYPES["uint32"]), order)
        length = node.length if isinstance(node, _Array) else 0
        element = node.element
        if isinstance(element, _Basic):
            wire, size = element.dtype.newbyteorder(order), element.dtype.itemsize

            def read_numbers(buf: Any, pos: int) -> tuple[NDArray[Any], int]:
                count = length
                if count_of is not None:
                    count, pos = count_of(buf, pos)
                if count:
                    pos += -(pos - _ORIGIN) % size
                values = np.frombuffer(buf, wire, count, pos).astype(
                    element.dtype.newbyteorder("=")
                )
                return values, pos + count * size

            return read_numbers
        read_element = self._compile(element, order)

        def read_items(buf: Any, pos: int) -> tuple[list[Any], int]:
            count = length
            if count_of is not None:
                count, pos = count_of(buf, pos)
            items = []
            for _ in range(count):
                item, pos = read_element(buf, pos)
                items.append(item)
            return items, pos

        return read_items


def _string_reader(unpack_length: Callable[[Any, int], tuple[int]]) -> _Reader:
    def read_string(buf: Any, pos: int) -> tuple[str, int]:
        pos += -(pos - _ORIGIN) % 4
        (length,) = unpack_length(buf, pos)
        start, end = pos + 4, pos + 4 + length
        if length < 1 or end > len(buf) or buf[end - 1] != 0:
            raise ValueError(f"the string at byte {pos} does not end in a NUL inside the message")
        return bytes(buf[start : end - 1]).decode("utf-8"), end

    return read_string


_TYPES: weakref.WeakKeyDictionary[Typestore, _Types] = weakref.WeakKeyDictionary()


def _types(typestore: Typestore | None) -> _Types:
    typestore = default_typestore() if typestore is None else typestore
    types = _TYPES.get(typestore)
    if types is None:
        types = _TYPES[typestore] = _Types(typestore)
    return types


def msgtype_of(msg: Any) -> str:
    """Return the type name (``'sensor_msgs/msg/JointState'``) of a rosidl or rosbags message."""
    msgtype = getattr(msg, "__msgtype__", None)  # rosbags message classes
    if msgtype is None:  # a rosidl class, in module "sensor_msgs.msg._joint_state"
        module = type(msg).__module__.split(".")
        if len(module) < 3 or module[1] != "msg":
            raise ValueError(f"{type(msg).__name__} is no rosidl or rosbags message: pass msgtype")
        msgtype = f"{module[0]}/msg/{type(msg).__name__}"
    return msgtype


# ---------------------------------------------------------------------------------------- encoding
@dataclass(frozen=True)
class CdrField:
    """A numeric field of a serialized message: ``count`` values of ``dtype`` at byte ``offset``.

    ``offset`` counts from the start of the serialized bytes (the encapsulation header included);
    ``count`` is 1 for a scalar, the length for an array or sequence (its elements are contiguous).
    ``dtype`` is little endian.
    """

    offset: int
    dtype: np.dtype
    count: int


_CHECKED_ROSIDL_CLASSES: set[type] = set()


class _Encoder:
    """Writes a message in CDR order, recording where each number goes and which bytes are padding.

    Values are read by field name from attributes (rosidl and rosbags messages) or mappings (what
    :func:`deserialize` returns); a missing value (None) is the field's default: 0, '', empty.
    ``frame_id``, if given, replaces the value of ``header.frame_id``, whose end is recorded.
    """

    def __init__(self, frame_id: str | None = None) -> None:
        self.buffer = bytearray(CDR_HEADER)
        self.fields: dict[str, CdrField] = {}
        self.padding: list[tuple[int, int]] = []
        self.frame_id_end: int | None = None
        self._frame_id = frame_id

    def _align(self, alignment: int) -> None:
        start = len(self.buffer)
        padding = -(start - _ORIGIN) % alignment
        if padding:
            self.buffer.extend(bytes(padding))
            self.padding.append((start, start + padding))

    def _numbers(self, path: str, dtype: np.dtype, values: NDArray[Any]) -> None:
        if values.size:  # Fast CDR and rosbags do not align an empty sequence's (absent) elements
            self._align(dtype.itemsize)
        self.fields[path] = CdrField(len(self.buffer), dtype, values.size)
        self.buffer.extend(values.astype(dtype).tobytes())

    def _length(self, count: int) -> None:
        self._align(4)
        self.buffer.extend(_U32.pack(count))

    def _string(self, path: str, value: str | None) -> None:
        is_frame_id = path == "header.frame_id"
        if is_frame_id and self._frame_id is not None:
            value = self._frame_id
        encoded = (value or "").encode("utf-8") + b"\x00"
        self._length(len(encoded))  # the length counts the terminating NUL
        self.buffer.extend(encoded)
        if is_frame_id:
            self.frame_id_end = len(self.buffer)

    def message(self, layout: _Struct, value: Any, prefix: str = "") -> None:
        """Write ``value`` as a message of ``layout``; field paths start with ``prefix``."""
        _check_rosidl_fields(value, layout)
        for name, node in layout.fields:
            self.value(node, _member(value, name, prefix), prefix + name)

    def value(self, node: _Node, value: Any, path: str) -> None:
        """Write ``value`` as a field of type ``node`` at ``path``."""
        if isinstance(node, _Basic):
            self._numbers(path, node.dtype, _as_numbers(value, node.dtype, 1, path))
        elif isinstance(node, _String):
            self._string(path, value)
        elif isinstance(node, _Struct):
            self.message(node, value, path + ".")
        else:
            length = node.length if isinstance(node, _Array) else None
            if isinstance(node.element, _Basic):
                values = _as_numbers(value, node.element.dtype, length, path)
                if length is None:
                    self._length(values.size)
                self._numbers(path, node.element.dtype, values)
                return
            items = [None] * (length or 0) if value is None else list(value)
            if length is not None and len(items) != length:
                raise ValueError(f"{path}: {len(items)} elements, the array holds {length}")
            if length is None:
                self._length(len(items))
            for i, item in enumerate(items):
                self.value(node.element, item, f"{path}[{i}]")


def _member(value: Any, name: str, prefix: str) -> Any:
    if value is None:
        return None
    if isinstance(value, Mapping):
        return value.get(name)
    try:
        return getattr(value, name)
    except AttributeError:
        if name == _EMPTY_STRUCTURE_MEMBER:
            return None
        raise ValueError(f"{prefix}{name}: {type(value).__name__} has no such field") from None


def _check_rosidl_fields(value: Any, layout: _Struct) -> None:
    """Check that a rosidl message has the typestore's fields in its order (once per class)."""
    cls = type(value)
    if cls in _CHECKED_ROSIDL_CLASSES or not hasattr(cls, "get_fields_and_field_types"):
        return
    names = list(cls.get_fields_and_field_types())
    expected = [name for name, _ in layout.fields if name != _EMPTY_STRUCTURE_MEMBER]
    if names != expected:
        raise ValueError(
            f"{cls.__name__} has the fields {names}; the typestore's {layout.msgtype} {expected}"
        )
    _CHECKED_ROSIDL_CLASSES.add(cls)


def _as_numbers(value: Any, dtype: np.dtype, length: int | None, path: str) -> NDArray[Any]:
    """``value`` (a number, numbers, bytes or None) as a 1-D array of ``dtype``."""
    if value is None:
        array = np.zeros(length or 0, dtype)
    elif isinstance(value, (bytes, bytearray, memoryview)):  # rosidl byte fields
        array = np.frombuffer(value, np.uint8)
    elif isinstance(value, (list, tuple)) and value and isinstance(value[0], bytes):
        array = np.frombuffer(b"".join(value), np.uint8)
    else:
        array = np.asarray(value).reshape(-1)
    if length is not None and array.size != length:
        raise ValueError(f"{path}: {array.size} values, the field holds {length}")
    return array.astype(dtype)


def cdr_layout(
    msg: Any, typestore: Typestore | None = None
) -> tuple[int, dict[str, CdrField], list[tuple[int, int]]]:
    """``(size, fields, padding)`` of ``msg`` serialized as little-endian plain CDR.

    Parameters
    ----------
    msg : a rosidl or rosbags message.
    typestore : the rosbags typestore that defines its type (default: :func:`default_typestore`).

    Returns
    -------
    size : int
        Bytes, the 4-byte encapsulation header included.
    fields : dict
        :class:`CdrField` of every basic-typed field, array and sequence of a basic type, by
        dotted path (``'header.stamp.sec'``, ``'position'``, ``'status[0].level'``).
    padding : list
        ``[start, stop)`` byte ranges of alignment padding.
    """
    encoder = _encode(msg, msgtype_of(msg), typestore)
    return len(encoder.buffer), encoder.fields, encoder.padding


def _encode(
    value: Any, msgtype: str, typestore: Typestore | None, frame_id: str | None = None
) -> _Encoder:
    encoder = _Encoder(frame_id)
    encoder.message(_types(typestore).struct(msgtype), value)
    return encoder


def serialize(msg: Any, msgtype: str | None = None, typestore: Typestore | None = None) -> bytes:
    """``msg`` serialized as little-endian plain CDR (padding zeroed: the bytes rosbags writes).

    Parameters
    ----------
    msg : a rosidl or rosbags message, or a mapping of field names to values (missing fields are
        0, '' or empty).
    msgtype : its ROS type name; by default that of ``msg`` (required for a mapping).
    typestore : the rosbags typestore that defines the type (default: :func:`default_typestore`).
    """
    return bytes(_encode(msg, msgtype or msgtype_of(msg), typestore).buffer)


def deserialize(
    raw: bytes | memoryview, msgtype: str, typestore: Typestore | None = None
) -> dict[str, Any]:
    """Decode the message in ``raw`` (plain CDR, either byte order) into dicts by field name.

    Numbers are Python scalars, arrays and sequences of numbers numpy arrays (native byte order),
    strings ``str``, other arrays and sequences lists. Bytes after the message are ignored.

    Raises
    ------
    ValueError
        If ``raw`` is not plain CDR of ``msgtype`` (other encapsulation, too short, a string
        without its NUL or not UTF-8), or the typestore does not define ``msgtype``.
    """
    if len(raw) < _ORIGIN or raw[0] != 0 or raw[1] > 1:
        raise ValueError(f"not plain CDR: encapsulation header {bytes(raw[:_ORIGIN])!r}")
    read = _types(typestore).reader(msgtype, little_endian=raw[1] == 1)
    try:
        value, _ = read(raw, _ORIGIN)
    except (struct.error, ValueError, IndexError) as err:  # UnicodeDecodeError is a ValueError
        raise ValueError(f"not a serialized {msgtype}: {err}") from err
    return value


# ------------------------------------------------------------------------------------------- views
def _run(fields: Mapping[str, CdrField], path: str, msgtype: str) -> CdrField:
    """Return the numbers under ``path`` as one CdrField (errors as :meth:`CdrTemplate.view`)."""
    if path in fields:
        return fields[path]
    parts = [f for name, f in fields.items() if name.startswith((path + ".", path + "["))]
    if not parts:
        raise KeyError(f"{msgtype} has no numeric field {path!r}; fields: {sorted(fields)}")
    first = parts[0]
    end = first.offset
    for part in parts:
        if part.dtype != first.dtype or part.offset != end:
            raise ValueError(f"{path!r}: its fields are not one contiguous run of {first.dtype}")
        end += part.count * part.dtype.itemsize
    return CdrField(first.offset, first.dtype, (end - first.offset) // first.dtype.itemsize)


class CdrTemplate:
    """The serialized bytes of one message whose numeric fields are rewritten in place.

    Parameters
    ----------
    msg : a rosidl or rosbags message, or a mapping as :func:`serialize` takes, with the final
        layout: strings and the lengths of sequences are fixed from here on, only numbers (and
        the stamp) change.
    typestore : the rosbags typestore that defines its type (default: :func:`default_typestore`).
    msgtype : its ROS type name; by default that of ``msg`` (required for a mapping).

    Notes
    -----
    The bytes are :func:`serialize` of ``msg``: the true CDR size with the padding zeroed, so
    equal messages give equal bytes, the bytes rosbags writes. Not thread-safe: one thread
    writes the views and publishes.
    """

    def __init__(
        self, msg: Any, typestore: Typestore | None = None, *, msgtype: str | None = None
    ) -> None:
        self.msgtype = msgtype or msgtype_of(msg)
        encoder = _encode(msg, self.msgtype, typestore)
        self._buffer = encoder.buffer
        self._fields = encoder.fields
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
        run = _run(self._fields, path, self.msgtype)
        return np.frombuffer(self._buffer, dtype=run.dtype, count=run.count, offset=run.offset)

    def set_stamp(self, t_ns: int) -> None:
        """Write ``header.stamp`` (integer ns >= 0)."""
        if self._stamp_offset is None:
            raise ValueError(f"{self.msgtype} has no header.stamp")
        sec, nanosec = divmod(t_ns, 1_000_000_000)
        _STAMP.pack_into(self._buffer, self._stamp_offset, sec, nanosec)

    def to_bytes(self) -> bytes:
        """Return the serialized message as it is now, for ``Publisher.publish`` (a copy)."""
        return bytes(self._buffer)


def joint_state_template(
    names: Sequence[str],
    arrays: Sequence[str] = ("position", "velocity", "effort"),
    frame_id: str = "",
    typestore: Typestore | None = None,
) -> CdrTemplate:
    """Make the CdrTemplate of a JointState with ``names`` and, in ``arrays``, a zero per joint.

    Write the values through ``template.view('position')`` etc.; the arrays not named stay empty.
    """
    unknown = set(arrays) - {"position", "velocity", "effort"}
    if unknown:
        raise ValueError(f"arrays={arrays!r}: {sorted(unknown)} are not JointState arrays")
    msg = {
        "header": {"frame_id": frame_id},
        "name": list(names),
        **{name: np.zeros(len(names)) for name in arrays},
    }
    return CdrTemplate(msg, typestore, msgtype=_JOINT_STATE)


# ---------------------------------------------------------------------------------------- in place
@dataclass(frozen=True)
class _Tail:
    """The layout after the end of ``header.frame_id`` for one alignment of that end.

    ``size`` bytes follow that end up to the last byte described; ``runs`` are the fixed bytes
    among them that are no number and no padding (lengths and contents of the other strings and
    sequences) as ``(start, stop, bytes)``; ``fields`` the numbers. Offsets count from that end.
    """

    size: int
    runs: tuple[tuple[int, int, bytes], ...]
    fields: Mapping[str, CdrField]


def _tails(
    value: Any, msgtype: str, typestore: Typestore | None, until: str | None = None
) -> tuple[_Tail, ...]:
    """Describe messages like ``value`` (any frame_id), one _Tail per ``(frame_id end - 4) % 8``.

    ``until`` ends the description after that field: what follows it is not compared or read.
    """
    first_field = _types(typestore).struct(msgtype).fields[0]
    if first_field[0] != "header" or getattr(first_field[1], "msgtype", None) != _HEADER_TYPE:
        raise ValueError(f"{msgtype} does not start with a {_HEADER_TYPE}")
    tails = []
    for residue in range(8):
        # a frame_id of k bytes ends at 4 + 8 + 4 + k + 1: this k gives the residue
        encoder = _encode(value, msgtype, typestore, frame_id="x" * ((residue - 13) % 8))
        base = encoder.frame_id_end
        assert base is not None and (base - _ORIGIN) % 8 == residue
        fields = encoder.fields
        stop = len(encoder.buffer)
        if until is not None:
            field = fields[until]
            stop = field.offset + field.count * field.dtype.itemsize
        fixed = np.zeros(stop, bool)
        fixed[base:] = True
        for start, end in encoder.padding:
            fixed[start:end] = False
        for field in fields.values():
            fixed[field.offset : field.offset + field.count * field.dtype.itemsize] = False
        edges = np.flatnonzero(np.diff(np.concatenate(([False], fixed, [False])).astype(np.int8)))
        runs = tuple(
            (int(start) - base, int(end) - base, bytes(encoder.buffer[start:end]))
            for start, end in zip(edges[::2], edges[1::2], strict=True)
        )
        relative = {
            path: CdrField(f.offset - base, f.dtype, f.count)
            for path, f in fields.items()
            if f.offset >= base and f.offset + f.count * f.dtype.itemsize <= stop
        }
        tails.append(_Tail(stop - base, runs, relative))
    return tuple(tails)


def stamp_ns_of_cdr(raw: bytes) -> int:
    """Read the header stamp [ns] of a little-endian CDR message that starts with a Header."""
    if raw[:_ORIGIN] != CDR_HEADER or len(raw) < _FRAME_ID_LENGTH_AT:
        raise ValueError("not a little-endian CDR message with a header")
    sec, nanosec = _STAMP.unpack_from(raw, _ORIGIN)
    return sec * 1_000_000_000 + nanosec


def joint_positions_by_name(
    message_names: Sequence[str], message_positions: Sequence[float], names: Sequence[str]
) -> NDArray[np.float64]:
    """Positions [rad] of ``names`` from a JointState's names and positions, in any order.

    Raises
    ------
    ValueError
        If a joint of ``names`` is missing, a name appears twice, or names and positions differ
        in length.
    """
    if len(message_positions) != len(message_names):
        raise ValueError(
            f"JointState has {len(message_names)} names but {len(message_positions)} positions"
        )
    positions = np.asarray(message_positions, dtype=np.float64)
    if list(message_names) == list(names):
        return positions.copy()
    index = {name: i for i, name in enumerate(message_names)}
    if len(index) != len(message_names):
        raise ValueError(f"JointState names a joint twice: {list(message_names)}")
    missing = [name for name in names if name not in index]
    if missing:
        raise ValueError(f"JointState lacks joints {missing}")
    return positions[[index[name] for name in names]]


class JointStateCdrReader:
    """Joint positions of ``names`` from a serialized JointState (what a ``raw=True`` take gets).

    Fast path: the message names exactly ``names``, in that order, with one position each; the
    positions are then read in place (any frame_id, stamp, velocities and efforts). Any other
    message is decoded in full and goes through :func:`joint_positions_by_name`, with its errors.
    The fast path compares the serialized names with those of ``names`` byte for byte.
    """

    def __init__(self, names: Sequence[str], typestore: Typestore | None = None) -> None:
        self.names = tuple(names)
        self._count = len(self.names)
        self._typestore = typestore
        msg = {"name": list(self.names), "position": np.zeros(self._count)}
        self._plans = tuple(
            (tail.size, tail.runs, tail.fields["position"].offset)
            for tail in _tails(msg, _JOINT_STATE, typestore, until="position")
        )

    def positions(self, raw: bytes) -> NDArray[np.float64]:
        """(len(names),) positions [rad] in the order of ``names`` (a new array).

        Raises
        ------
        ValueError
            As :func:`joint_positions_by_name` (a joint missing or named twice, names and
            positions of different lengths), or if ``raw`` is no serialized JointState.
        """
        if raw[:_ORIGIN] == CDR_HEADER and len(raw) >= _FRAME_ID_AT:
            (frame_id_length,) = _U32.unpack_from(raw, _FRAME_ID_LENGTH_AT)
            base = _FRAME_ID_AT + frame_id_length
            size, runs, values_at = self._plans[(base - _ORIGIN) & 7]
            if base + size <= len(raw):
                for start, stop, expected in runs:
                    if raw[base + start : base + stop] != expected:
                        break
                else:
                    return np.frombuffer(raw, "<f8", self._count, base + values_at).astype(
                        np.float64
                    )
        msg = deserialize(raw, _JOINT_STATE, self._typestore)
        return joint_positions_by_name(msg["name"], msg["position"], self.names)


def _pose_stamped_plans() -> tuple[tuple[int, int], ...]:
    """``(size, offset of the pose)`` after frame_id's end, by its alignment: for the reader."""
    tails = _tails(None, _POSE_STAMPED, None)
    pose = [_run(tail.fields, "pose", _POSE_STAMPED) for tail in tails]
    if any(run.count != 7 or run.dtype != np.dtype("<f8") for run in pose):
        raise ValueError(f"the typestore's {_POSE_STAMPED} pose is not 7 float64")
    return tuple((tail.size, run.offset) for tail, run in zip(tails, pose, strict=True))


_POSE = struct.Struct("<7d")
_pose_plans: tuple[tuple[int, int], ...] | None = None  # built on first use (the typestore)


def pose_stamped_of_cdr(
    raw: bytes,
) -> tuple[int, str, tuple[float, float, float], tuple[float, float, float, float]]:
    """Read ``(stamp_ns, frame_id, position xyz, quaternion xyzw)`` of a serialized PoseStamped.

    Read in place from little-endian CDR (what Fast DDS sends); anything else is decoded in
    full. The values are not checked (NaN stays NaN): validation is the caller's.

    Raises
    ------
    ValueError
        If the bytes are no PoseStamped.
    """
    global _pose_plans
    if _pose_plans is None:
        _pose_plans = _pose_stamped_plans()
    if raw[:_ORIGIN] == CDR_HEADER and len(raw) >= _FRAME_ID_AT:
        sec, nanosec, frame_id_length = _STAMP_AND_FRAME_ID_LENGTH.unpack_from(raw, _ORIGIN)
        base = _FRAME_ID_AT + frame_id_length  # the length counts the NUL
        size, values_at = _pose_plans[(base - _ORIGIN) & 7]
        if frame_id_length >= 1 and base + size <= len(raw) and raw[base - 1] == 0:
            try:
                frame_id = raw[_FRAME_ID_AT : base - 1].decode("utf-8")
            except UnicodeDecodeError:
                frame_id = None
            if frame_id is not None:
                values = _POSE.unpack_from(raw, base + values_at)
                return sec * 1_000_000_000 + nanosec, frame_id, values[:3], values[3:]
    msg = deserialize(raw, _POSE_STAMPED)
    header, pose = msg["header"], msg["pose"]
    position, orientation = pose["position"], pose["orientation"]
    return (
        header["stamp"]["sec"] * 1_000_000_000 + header["stamp"]["nanosec"],
        header["frame_id"],
        (position["x"], position["y"], position["z"]),
        (orientation["x"], orientation["y"], orientation["z"], orientation["w"]),
    )


# ----------------------------------------------------------------------------------------- batches
def _at_path(value: Any, path: str) -> Any:
    for name, index in _PATH_TOKEN.findall(path):
        value = value[name] if name else value[int(index)]
    return value


def _flat_numbers(value: Any) -> list[Any]:
    if isinstance(value, dict):
        return [number for item in value.values() for number in _flat_numbers(item)]
    if isinstance(value, (list, np.ndarray)):
        return [number for item in value for number in _flat_numbers(item)]
    return [value]


def stamped_values(
    raws: Sequence[bytes | memoryview],
    msgtype: str,
    path: str,
    typestore: Typestore | None = None,
) -> tuple[NDArray[np.int64], NDArray[Any]]:
    """Header stamps and the numbers under ``path`` of many serialized messages of ``msgtype``.

    Parameters
    ----------
    raws : the serialized messages (plain CDR, either byte order).
    msgtype : their ROS type name; its first field is a std_msgs/Header.
    path : a numeric field after the header, or a nested message whose fields are one
        contiguous run of numbers of one type and fixed count (``'pose.position'`` of a
        PoseStamped: x, y, z).
    typestore : the rosbags typestore that defines the type (default: :func:`default_typestore`).

    Returns
    -------
    stamps_ns : (n,) int64
        ``header.stamp`` [ns].
    values : (n, count)
        The numbers under ``path``, in the field's type (native byte order).

    Notes
    -----
    The messages that are little endian and whose variable parts other than the frame_id (the
    strings and sequences) are as in the type's default message are read with numpy, all at
    once; the others are decoded one by one. The frame_id is not decoded.

    Raises
    ------
    ValueError
        If a message is not plain CDR of ``msgtype``, or ``path`` is in the header or holds no
        fixed run of numbers.
    KeyError
        If ``msgtype`` has no numeric field ``path``.
    """
    if path.split(".")[0] == "header":
        raise ValueError(f"{path=} is in the header: the stamps are returned as stamps_ns")
    types = _types(typestore)
    tails = types.stamped_tails.get(msgtype)
    if tails is None:
        tails = types.stamped_tails[msgtype] = _tails(None, msgtype, typestore)
    runs = [_run(tail.fields, path, msgtype) for tail in tails]
    dtype, count = runs[0].dtype, runs[0].count
    if count == 0:
        raise ValueError(f"{msgtype} {path!r}: a sequence holds no fixed number of values")
    n = len(raws)
    stamps = np.zeros(n, np.int64)
    values = np.zeros((n, count), dtype.newbyteorder("="))
    if n == 0:
        return stamps, values
    lengths = np.fromiter(map(len, raws), np.int64, n)
    # the zeros keep the reads at fixed offsets of short messages inside the buffer
    buffer = np.frombuffer(b"".join(raws) + bytes(_FRAME_ID_AT), np.uint8)
    starts = np.zeros(n, np.int64)
    np.cumsum(lengths[:-1], out=starts[1:])

    def gather(at: NDArray[np.int64], nbytes: int, dtype: Any) -> NDArray[Any]:
        """Copy the ``nbytes`` at each of ``at`` into rows of ``dtype``."""
        return np.lib.stride_tricks.sliding_window_view(buffer, nbytes)[at].view(dtype)

    head = gather(starts, _FRAME_ID_AT, _HEAD)[:, 0]
    stamps[:] = head["sec"].astype(np.int64) * 1_000_000_000 + head["nanosec"]
    base = _FRAME_ID_AT + head["frame_id_length"].astype(np.int64)
    residue = (base - _ORIGIN) % 8
    size = np.array([tail.size for tail in tails])[residue]
    fast = (head["encapsulation"] == np.frombuffer(CDR_HEADER, np.uint8)).all(1)
    fast &= (lengths >= _FRAME_ID_AT) & (base > _FRAME_ID_AT) & (base + size <= lengths)
    candidates = np.flatnonzero(fast)
    fast[candidates] = buffer[starts[candidates] + base[candidates] - 1] == 0  # frame_id's NUL
    for r, (tail, run) in enumerate(zip(tails, runs, strict=True)):
        members = np.flatnonzero(fast & (residue == r))
        at = starts[members] + base[members]
        fits = np.ones(members.size, bool)
        for start, stop, expected in tail.runs:
            fits &= (
                gather(at + start, stop - start, np.uint8) == np.frombuffer(expected, np.uint8)
            ).all(1)
        fast[members[~fits]] = False
        values[members[fits]] = gather(at[fits] + run.offset, count * dtype.itemsize, dtype)
    for i in np.flatnonzero(~fast):
        msg = deserialize(raws[i], msgtype, typestore)
        stamps[i] = (
            msg["header"]["stamp"]["sec"] * 1_000_000_000 + msg["header"]["stamp"]["nanosec"]
        )
        values[i] = _flat_numbers(_at_path(msg, path))
    return stamps, values
