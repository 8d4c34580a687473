"""Read a stiffness trial (displacement, force, optional reference, ground truth) from a bag.

Imports no rclpy: it runs offline on any machine with rosbags, mcap and iiwa_common.

Inputs
------
* a rosbag2 directory (``metadata.yaml`` + ``*.mcap``; our recorder, ``ros2 bag record -s mcap``),
* a bare ``.mcap`` file (e.g. written with mcap-ros2-support),
* a rosbag2 directory or ``.mcap`` left behind by a recorder killed with SIGKILL: no
  ``metadata.yaml``, no summary / footer, possibly cut inside a chunk. Such a file is read
  sequentially with ``mcap.stream_reader.StreamReader`` up to its last complete chunk (the records
  of a chunk are only usable once the whole chunk is on disk: it may be compressed). What was
  recovered is reported in :attr:`DataQuality.recovery`.

Signals
-------
Each 3-vector signal comes from the first 3-vector field after the ``std_msgs/Header``:
``PoseStamped.pose.position``, ``WrenchStamped.wrench.force``, ``Vector3Stamped.vector``,
``PointStamped.point``. Times are the header stamps (integer ns), not the bag's log times.
All signals are interpolated linearly onto one uniform grid whose step is the median stamp
interval of the displacement topic (or of the joints topic when it gives the displacement),
over the time span that every signal covers.

Frames
------
The analysis works in the robot's base frame (:mod:`stiffness_node.robot_frames` names the
frames). The displacement is the position of a pose topic in the base frame, or, from a
``sensor_msgs/JointState`` topic (the ``joints`` role: joints found by name, KUKA's convention),
the origin of KUKA's flange ``<prefix>link_ee`` or of a tool frame fixed to it, by forward
kinematics at each joint-state stamp. The force topic may be in the base frame, the flange frame
or the tool frame (its ``header.frame_id``); a force in the flange or tool frame is turned into
the base frame sample by sample, with the orientation of that frame at the force's own stamp:
the joint positions are interpolated linearly to the force stamps and the forward kinematics is
evaluated there, then the base-frame force is resampled like any other signal. Rotating before
resampling keeps each force sample with the orientation it was measured in (a sensor may run at
its own rate and clock), and the grid then interpolates the base-frame force, the signal that
enters the estimate, exactly as for a force recorded in the base frame. Only the force vector is
read (translational impedance); torques are ignored. The force is the force of the hand on the
robot in every frame (``-F = Z X``, :mod:`stiffness_node.spectral`). Every message of the force
and pose topics must carry the same known frame_id; the reference topic's frame is not checked
(a fixed linear map of the instrument leaves the reference estimate unchanged).

Decoding
--------
The messages are decoded by :mod:`iiwa_common.cdr` from the layouts of the reader's rosbags
typestore (with the types a bag defines): the stamps and 3-vectors of all messages of a topic at
once with numpy (:func:`iiwa_common.cdr.stamped_values`), the ground truth in full.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Sequence

import numpy as np
from numpy.typing import NDArray

from iiwa_common import cdr

from . import robot_frames
from .robot_frames import FrameKind, ToolFrame

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: The 3-vector after the header, per message type: the signal a topic of that type gives.
VECTOR_FIELDS: dict[str, str] = {
    "geometry_msgs/msg/PoseStamped": "pose.position",
    "geometry_msgs/msg/WrenchStamped": "wrench.force",
    "geometry_msgs/msg/Vector3Stamped": "vector",
    "geometry_msgs/msg/PointStamped": "point",
}
GROUND_TRUTH_TYPE = "std_msgs/msg/String"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
# plain CDR: the 4-byte encapsulation header, header.stamp (int32, uint32), then frame_id's length
_FRAME_ID_LENGTH = struct.Struct("<I")
_FRAME_ID_LENGTH_AT = len(cdr.CDR_HEADER) + 8
# An interval longer than this many median intervals counts as a gap.
GAP_FACTOR = 1.5
ProgressCallback = Callable[[int, int], None]


class BagError(Exception):
    """A bag cannot give a trial; the message names the file and, where it applies, the topic."""


class MissingTopicError(BagError):
    """A required topic is not in the bag (or has no messages)."""


class InsufficientDataError(BagError):
    """Too few samples for the requested spectral resolution."""


class NonMonotonicStampsError(BagError):
    """Header stamps of a topic do not increase strictly."""


class CorruptBagError(BagError):
    """The file is not a readable bag (not MCAP, bad records, undecodable messages)."""


class TruncatedBagError(BagError):
    """The file ends early and nothing (or, without recovery, not all) could be read."""


class JointNamesError(BagError):
    """The joints topic does not name the iiwa's seven joints (unknown names, a joint missing)."""


class UnknownFrameError(BagError):
    """A topic's frame_id is no frame the kinematics knows (or changes during the trial)."""


@dataclass(frozen=True)
class TrialTopics:
    """Topic names of a trial; None: not read.

    ``displacement`` is a pose (or point) topic in the base frame. ``joints`` is a
    ``sensor_msgs/JointState`` topic: with ``displacement=None`` the displacement is the forward
    kinematics of its joints (flange or tool origin), and it turns a force in the flange or tool
    frame into the base frame. One of the two is needed. ``reference`` and ``ground_truth`` are
    read when present.
    """

    displacement: str | None = "/iiwa/ee_pose"
    force: str = "/iiwa/ee_wrench"
    reference: str | None = "/perturbation/offset"
    ground_truth: str | None = "/sim_bridge/ground_truth"
    joints: str | None = None

    def __post_init__(self) -> None:
        for name in ("displacement", "force", "reference", "ground_truth", "joints"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, str) and value.startswith("/")):
                raise ValueError(f"topic {name}={value!r} must be an absolute topic name")
        if self.displacement is None and self.joints is None:
            raise ValueError("topics need a displacement topic or a joints topic")

    @property
    def displacement_source(self) -> str:
        """Return the topic the displacement comes from (the pose topic, else the joints)."""
        source = self.displacement or self.joints
        assert source is not None  # __post_init__
        return source


@dataclass(frozen=True)
class TopicQuality:
    """Timing of one topic's header stamps."""

    topic: str
    msgtype: str
    n_messages: int
    rate_hz: float  # 1 / median stamp interval
    duration_s: float
    jitter_rms_s: float  # RMS of (interval - median interval), gaps excluded
    jitter_max_s: float  # max |interval - median interval|, gaps excluded
    n_gaps: int  # intervals > GAP_FACTOR * median
    longest_gap_s: float
    missing_fraction: float  # time in gaps beyond one median interval / duration


@dataclass(frozen=True)
class RecoveryInfo:
    """What a sequential read of files without summary / footer got."""

    files: tuple[str, ...]
    bytes_total: int
    bytes_recovered: int  # up to the end of the last complete chunk (or record)
    complete_chunks: int
    reason: str  # why reading stopped (e.g. end of file inside a chunk)


@dataclass(frozen=True)
class SignalFrames:
    """Where the displacement was measured and in which frame the force came (module docstring).

    ``displacement_from`` is "pose" (the displacement topic's position) or "joints" (forward
    kinematics of the joints topic); ``displacement_point`` "pose", "flange" or "tool" (the
    origin the displacement follows). ``force_frame_id`` is the force topic's frame_id and
    ``force_frame`` what it is ("base", "flange", "tool"); a force not in "base" was rotated into
    the base frame at each force stamp. ``tool`` is the tool frame given, if any.
    """

    displacement_from: str
    displacement_point: str
    force_frame_id: str
    force_frame: str
    tool: ToolFrame | None = None


@dataclass(frozen=True)
class DataQuality:
    """How the trial was read and how good its timing is."""

    path: str
    source: str  # "rosbag2" | "mcap" | "recovered"
    topics: dict[str, TopicQuality]  # by role: displacement or joints, force, reference
    sample_rate_hz: float
    n_samples: int
    duration_s: float
    recovered: bool
    recovery: RecoveryInfo | None
    notes: tuple[str, ...] = ()
    frames: SignalFrames | None = None

    def to_dict(self) -> dict[str, Any]:
        """Return the fields as nested dicts (for JSON)."""
        return asdict(self)


@dataclass(frozen=True)
class Trial:
    """One trial on a uniform time base.

    ``displacement_m`` is the measured end-effector position minus ``rest_position_m`` (the
    ground truth's rest position when the bag has one, else the mean position), base frame.
    ``force_n`` is the measured force of the hand on the robot, base frame. ``reference_m`` is
    the commanded perturbation offset (None when not read).
    """

    path: str
    t_s: NDArray[np.float64]  # (N,) from the first common stamp
    t0_ns: int  # stamp of t_s[0]
    sample_rate_hz: float
    displacement_m: NDArray[np.float64]  # (N, 3)
    force_n: NDArray[np.float64]  # (N, 3)
    reference_m: NDArray[np.float64] | None
    rest_position_m: NDArray[np.float64]
    ground_truth: dict[str, Any] | None
    quality: DataQuality
    topics: TrialTopics = field(default_factory=TrialTopics)


@dataclass
class _TopicData:
    msgtype: str
    raw: list[bytes] = field(default_factory=list)


# --------------------------------------------------------------------------------------------
# CDR decoding


def decode_vector_stamped(
    raw: Sequence[bytes | memoryview],
    msgtype: str,
    typestore: Typestore | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Header stamps [ns] (n,) and the 3-vector after the header (n, 3) of CDR messages.

    ``msgtype`` is one of :data:`VECTOR_FIELDS`; ``typestore`` defines it (default: ROS 2
    Jazzy's). Raises ``ValueError`` for another type or bytes that are no such message.
    """
    if msgtype not in VECTOR_FIELDS:
        raise ValueError(
            f"{msgtype=} has no known 3-vector field; use one of {sorted(VECTOR_FIELDS)}"
        )
    return cdr.stamped_values(raw, msgtype, VECTOR_FIELDS[msgtype], typestore)


def _stamp_ns(raw: bytes | memoryview, msgtype: str, typestore: Typestore | None) -> int:
    """Header stamp [ns] of one message (read in place when little endian)."""
    try:
        return cdr.stamp_ns_of_cdr(bytes(raw[: _FRAME_ID_LENGTH_AT + 4]))
    except ValueError:
        stamp = cdr.deserialize(raw, msgtype, typestore)["header"]["stamp"]
        return int(stamp["sec"]) * 1_000_000_000 + int(stamp["nanosec"])


def decode_joint_states(
    raw: Sequence[bytes | memoryview], typestore: Typestore | None = None
) -> tuple[NDArray[np.int64], tuple[str, ...], NDArray[np.float64]]:
    """Header stamps [ns] (n,), joint names and positions (n, len(names)) of JointState messages.

    The names are the first message's; every message's positions are taken by those names (in
    any order; messages that name them in the first one's order are read in place). Raises
    ``ValueError`` naming the message if one lacks a joint, names one twice, has not one
    position per name, or is no serialized JointState.
    """
    if not raw:
        return np.zeros(0, np.int64), (), np.zeros((0, 0))
    names = tuple(cdr.deserialize(raw[0], JOINT_STATE_TYPE, typestore)["name"])
    reader = cdr.JointStateCdrReader(names, typestore)
    stamps = np.empty(len(raw), np.int64)
    positions = np.empty((len(raw), len(names)))
    for i, message in enumerate(raw):
        try:
            positions[i] = reader.positions(bytes(message))
            stamps[i] = _stamp_ns(message, JOINT_STATE_TYPE, typestore)
        except ValueError as err:
            raise ValueError(f"message {i}: {err}") from err
    return stamps, names, positions


def frame_ids(
    raw: Sequence[bytes | memoryview], msgtype: str, typestore: Typestore | None = None
) -> set[str]:
    """Return the distinct ``header.frame_id`` of messages of ``msgtype``.

    Read in place from little-endian plain CDR, else decoded in full.
    """
    encoded: set[bytes] = set()
    decoded: set[str] = set()
    start = _FRAME_ID_LENGTH_AT + _FRAME_ID_LENGTH.size
    for message in raw:
        if bytes(message[: len(cdr.CDR_HEADER)]) == cdr.CDR_HEADER and len(message) >= start:
            (length,) = _FRAME_ID_LENGTH.unpack_from(message, _FRAME_ID_LENGTH_AT)
            if 1 <= length <= len(message) - start and message[start + length - 1] == 0:
                encoded.add(bytes(message[start : start + length - 1]))
                continue
        decoded.add(cdr.deserialize(message, msgtype, typestore)["header"]["frame_id"])
    return decoded | {name.decode("utf-8", "replace") for name in encoded}


# --------------------------------------------------------------------------------------------
# reading messages


def _mcap_file_state(path: Path) -> str:
    """'complete' (start and end magic), 'truncated' (start magic only) or 'not_mcap'."""
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            return "not_mcap"
        if size < 2 * len(MCAP_MAGIC):
            return "truncated"
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return "complete" if f.read() == MCAP_MAGIC else "truncated"


def _wanted_topics(topics: TrialTopics) -> dict[str, str]:
    """Role -> topic name for the topics to read."""
    roles = {
        "displacement": topics.displacement,
        "joints": topics.joints,
        "force": topics.force,
        "reference": topics.reference,
        "ground_truth": topics.ground_truth,
    }
    return {role: name for role, name in roles.items() if name is not None}


def _read_with_anyreader(
    path: Path,
    wanted: Iterable[str],
    progress: ProgressCallback | None,
) -> tuple[dict[str, _TopicData], set[str], Typestore]:
    """Raw messages of the wanted topics via rosbags AnyReader (complete bags)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    wanted = set(wanted)
    data: dict[str, _TopicData] = {}
    reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
    with reader:
        available = {c.topic for c in reader.connections}
        connections = [c for c in reader.connections if c.topic in wanted]
        for c in connections:
            data.setdefault(c.topic, _TopicData(c.msgtype))
        total = sum(c.msgcount for c in connections)
        for i, (connection, _log_time, raw) in enumerate(reader.messages(connections=connections)):
            data[connection.topic].raw.append(raw)
            if progress is not None and i % 10_000 == 0:
                progress(i, total)
        if progress is not None:
            progress(total, total)
        return data, available, reader.typestore


def _read_sequentially(
    files: Sequence[Path],
    wanted: Iterable[str],
    progress: ProgressCallback | None,
) -> tuple[dict[str, _TopicData], set[str], Typestore, RecoveryInfo]:
    """Raw messages of the wanted topics by a sequential read up to the last complete chunk."""
    import struct

    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    wanted = set(wanted)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    data: dict[str, _TopicData] = {}
    available: set[str] = set()
    bytes_total = sum(f.stat().st_size for f in files)
    bytes_recovered = 0
    complete_chunks = 0
    reasons: list[str] = []

    def handle(record: Any, schemas: dict[int, Schema], channels: dict[int, Channel]) -> None:
        """Keep what ``record`` tells, with the schemas and channels of its file."""
        if isinstance(record, Schema):
            schemas[record.id] = record
            if (
                record.encoding == "ros2msg"
                and record.name not in typestore.fielddefs
                and record.data
            ):
                typestore.register(get_types_from_msg(record.data.decode(), record.name))
        elif isinstance(record, Channel):
            channels[record.id] = record
            available.add(record.topic)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is not None and channel.topic in wanted:
                schema = schemas.get(channel.schema_id)
                msgtype = schema.name if schema is not None else ""
                data.setdefault(channel.topic, _TopicData(msgtype)).raw.append(record.data)

    for file in files:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        with file.open("rb") as f:
            last_good = 0
            try:
                for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
                    if isinstance(record, Chunk):
                        for inner in breakup_chunk(record, validate_crc=True):
                            handle(inner, schemas, channels)
                        complete_chunks += 1
                    else:
                        handle(record, schemas, channels)
                    last_good = f.tell()
                    if progress is not None:
                        progress(bytes_recovered + last_good, bytes_total)
                reasons.append(f"{file.name}: read to the end")
            except (McapError, struct.error, EOFError, ValueError, OSError) as err:
                # mcap raises EndOfFile (a McapError) when the file ends inside a record; zstd /
                # lz4 / CRC failures are ValueErrors or their own errors (caught below).
                reasons.append(
                    f"{file.name}: stopped at byte {last_good} of {file.stat().st_size} "
                    f"({type(err).__name__}: {err or 'end of file inside a record'})"
                )
            except Exception as err:  # noqa: BLE001  decompressors raise their own error types
                reasons.append(
                    f"{file.name}: stopped at byte {last_good} ({type(err).__name__}: {err})"
                )
            bytes_recovered += last_good
    recovery = RecoveryInfo(
        tuple(str(f) for f in files),
        bytes_total,
        bytes_recovered,
        complete_chunks,
        "; ".join(reasons),
    )
    return data, available, typestore, recovery


def _read_messages(
    path: Path,
    wanted: Iterable[str],
    *,
    recover: bool,
    progress: ProgressCallback | None,
) -> tuple[dict[str, _TopicData], set[str], Typestore, str, RecoveryInfo | None]:
    """Dispatch on the kind of input; translate reader errors into :class:`BagError`."""
    from rosbags.highlevel import AnyReaderError

    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    if path.is_dir():
        mcap_files = sorted(path.glob("*.mcap"))
        has_metadata = (path / "metadata.yaml").is_file()
        if not has_metadata and not mcap_files:
            raise CorruptBagError(
                f"{path}: neither metadata.yaml nor any .mcap file: not a rosbag2 bag"
            )
    else:
        mcap_files = [path]
        has_metadata = False
    states = {f: _mcap_file_state(f) for f in mcap_files}
    if not_mcap := [f for f, s in states.items() if s == "not_mcap"]:
        raise CorruptBagError(f"{not_mcap[0]}: not an MCAP file (bad magic bytes)")
    truncated = [f for f, s in states.items() if s == "truncated"]
    if truncated or (path.is_dir() and not has_metadata):
        if truncated and not recover:
            raise TruncatedBagError(
                f"{truncated[0]}: file ends early (no MCAP footer); "
                "pass recover=True to read it up to its last complete chunk"
            )
        data, available, typestore, recovery = _read_sequentially(mcap_files, wanted, progress)
        if not available:
            raise TruncatedBagError(f"{path}: no complete chunk to recover ({recovery.reason})")
        return data, available, typestore, "recovered", recovery
    try:
        data, available, typestore = _read_with_anyreader(path, wanted, progress)
    except (AnyReaderError, OSError, ValueError, KeyError) as err:
        raise CorruptBagError(f"{path}: cannot read the bag: {err}") from err
    except Exception as err:  # noqa: BLE001  storage plugins raise their own error types
        raise CorruptBagError(
            f"{path}: cannot read the bag ({type(err).__name__}: {err})"
        ) from err
    return data, available, typestore, ("rosbag2" if path.is_dir() else "mcap"), None


# --------------------------------------------------------------------------------------------
# timing and resampling


def stamp_quality(topic: str, msgtype: str, stamps_ns: NDArray[np.int64]) -> TopicQuality:
    """Rate, jitter and gaps of strictly increasing stamps."""
    dt = np.diff(stamps_ns).astype(np.float64) * 1e-9
    median = float(np.median(dt))
    gaps = dt > GAP_FACTOR * median
    deviation = dt[~gaps] - median if (~gaps).any() else np.zeros(1)  # jitter: gaps excluded
    duration = float(stamps_ns[-1] - stamps_ns[0]) * 1e-9
    return TopicQuality(
        topic=topic,
        msgtype=msgtype,
        n_messages=int(stamps_ns.size),
        rate_hz=1.0 / median,
        duration_s=duration,
        jitter_rms_s=float(np.sqrt(np.mean(deviation**2))),
        jitter_max_s=float(np.max(np.abs(deviation))),
        n_gaps=int(gaps.sum()),
        longest_gap_s=float(dt.max()),
        missing_fraction=float(np.sum(dt[gaps] - median) / duration) if duration > 0 else 0.0,
    )


def _check_stamps(path: Path, topic: str, stamps_ns: NDArray[np.int64]) -> None:
    if stamps_ns.size < 2:
        raise InsufficientDataError(
            f"{path}: topic {topic} has {stamps_ns.size} message(s); need at least 2"
        )
    bad = np.flatnonzero(np.diff(stamps_ns) <= 0)
    if bad.size:
        i = int(bad[0])
        raise NonMonotonicStampsError(
            f"{path}: topic {topic}: header stamps not strictly increasing at message {i + 1} "
            f"({stamps_ns[i]} ns -> {stamps_ns[i + 1]} ns; {bad.size} such step(s))"
        )


def _interpolate(
    t_grid_ns: NDArray[np.int64], stamps_ns: NDArray[np.int64], values: NDArray[np.float64]
) -> NDArray[np.float64]:
    t = (t_grid_ns - t_grid_ns[0]).astype(np.float64)
    ts = (stamps_ns - t_grid_ns[0]).astype(np.float64)
    return np.stack([np.interp(t, ts, column) for column in values.T], axis=1)


def _parse_ground_truth(
    raw: list[bytes], typestore: Typestore, msgtype: str
) -> tuple[dict[str, Any] | None, list[str]]:
    notes: list[str] = []
    if not raw:
        return None, notes
    if msgtype != GROUND_TRUTH_TYPE:
        return None, [
            f"ground truth topic has type {msgtype}, expected {GROUND_TRUTH_TYPE}: ignored"
        ]
    texts = [cdr.deserialize(m, msgtype, typestore)["data"] for m in raw]
    try:
        truths = [json.loads(text) for text in texts]
    except json.JSONDecodeError as err:
        return None, [f"ground truth is not JSON ({err}): ignored"]
    last = truths[-1]
    limb_keys = ("inertia", "viscosity", "stiffness")
    if any(t.get(k) != last.get(k) for t in truths for k in limb_keys):
        notes.append(
            f"ground truth limb parameters changed during the trial ({len(truths)} messages); "
            "the last one is used"
        )
    return last, notes


@contextlib.contextmanager
def _decoding(path: Path, topic: str, msgtype: str) -> Iterator[None]:
    """Turn what decoding ``topic`` raises into :class:`CorruptBagError` (ours stay as they are).

    A ``ValueError`` of the decoders names the problem; anything else (rosbags' SerdeError and
    friends) is a message that does not decode.
    """
    try:
        yield
    except BagError:
        raise
    except ValueError as err:
        raise CorruptBagError(f"{path}: topic {topic}: {err}") from err
    except Exception as err:  # noqa: BLE001  rosbags SerdeError and friends
        raise CorruptBagError(
            f"{path}: topic {topic}: cannot decode {msgtype} ({type(err).__name__}: {err})"
        ) from err


def _single_frame_id(
    path: Path, role: str, topic: str, topic_data: _TopicData, typestore: Typestore
) -> str:
    """Return the one frame_id of a topic's messages; :class:`UnknownFrameError` for several."""
    with _decoding(path, topic, topic_data.msgtype):
        ids = frame_ids(topic_data.raw, topic_data.msgtype, typestore)
    if len(ids) != 1:
        raise UnknownFrameError(
            f"{path}: {role} topic {topic} changes frame_id during the trial ({sorted(ids)}); "
            "expected one frame"
        )
    return ids.pop()


def _joint_states(
    path: Path, topic: str, topic_data: _TopicData, typestore: Typestore
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Stamps (n,) and joints 1..7 (n, 7) [rad], KUKA's convention, of the joints topic."""
    if topic_data.msgtype != JOINT_STATE_TYPE:
        raise CorruptBagError(
            f"{path}: joints topic {topic} has type {topic_data.msgtype}; "
            f"expected {JOINT_STATE_TYPE}"
        )
    with _decoding(path, topic, topic_data.msgtype):
        try:
            stamps, names, positions = decode_joint_states(topic_data.raw, typestore)
            columns = robot_frames.joint_columns(names)
        except ValueError as err:
            # JointNameError, or a later message without the first one's joints
            raise JointNamesError(f"{path}: joints topic {topic}: {err}") from err
    _check_stamps(path, topic, stamps)
    q_kuka = positions[:, list(columns)]
    if not np.isfinite(q_kuka).all():
        raise CorruptBagError(f"{path}: topic {topic}: non-finite joint positions")
    return stamps, q_kuka


def _check_frames(
    path: Path,
    topics: TrialTopics,
    data: dict[str, _TopicData],
    typestore: Typestore,
    tool: ToolFrame | None,
    base_frames: Sequence[str],
) -> tuple[str, FrameKind]:
    """Check the pose topic is in the base frame; return the force's frame_id and what it is."""
    base_names = ", or " + ", ".join(base_frames) if base_frames else ""
    if topics.displacement is not None:
        pose_frame = _single_frame_id(
            path, "displacement", topics.displacement, data[topics.displacement], typestore
        )
        if robot_frames.classify_frame(pose_frame, None, base_frames) is not FrameKind.BASE:
            raise UnknownFrameError(
                f"{path}: displacement topic {topics.displacement} has frame_id {pose_frame!r}; "
                f"expected the base frame (<prefix>link_0: iiwa_link_0, lbr_link_0{base_names})"
            )
    force_frame_id = _single_frame_id(path, "force", topics.force, data[topics.force], typestore)
    force_frame = robot_frames.classify_frame(force_frame_id, tool, base_frames)
    if force_frame is None:
        tool_name = tool.name if tool is not None else None
        raise UnknownFrameError(
            f"{path}: force topic {topics.force} has frame_id {force_frame_id!r}; expected "
            f"{robot_frames.EXPECTED_FRAMES}{base_names} or the tool frame "
            + (f"{tool_name!r}" if tool_name is not None else "(none given: tool name)")
        )
    if force_frame is not FrameKind.BASE and topics.joints is None:
        raise MissingTopicError(
            f"{path}: force topic {topics.force} is in the {force_frame.value} frame "
            f"{force_frame_id!r}: turning it into the base frame needs a joints topic"
        )
    return force_frame_id, force_frame


def read_trial(
    path: str | os.PathLike[str],
    *,
    topics: TrialTopics = TrialTopics(),
    tool: ToolFrame | None = None,
    base_frames: Sequence[str] = (),
    require_reference: bool = False,
    min_samples: int = 2,
    recover: bool = True,
    progress: ProgressCallback | None = None,
) -> Trial:
    """Read a trial from a rosbag2 directory or an ``.mcap`` file.

    Parameters
    ----------
    path : bag directory or ``.mcap`` file.
    topics : topic names; the reference and ground-truth topics are read when present.
    tool : a frame fixed to KUKA's flange. With a joints topic and no displacement topic the
        displacement is measured at its origin (None: at the flange's); the force topic may be in
        its frame (``tool.name``).
    base_frames : further names of the base frame, beside ``<prefix>link_0``.
    require_reference : raise :class:`MissingTopicError` when the reference topic is absent.
    min_samples : fewest samples on the uniform grid the caller can use (e.g. what the requested
        spectral resolution needs); fewer raise :class:`InsufficientDataError`.
    recover : read files without footer (recorder killed) up to the last complete chunk; if
        False they raise :class:`TruncatedBagError`.
    progress : called as ``progress(done, total)`` while reading (messages; bytes when
        recovering).

    Raises
    ------
    BagError (one of its subclasses), naming the file and topic: :class:`UnknownFrameError` for a
    force or pose topic in a frame the kinematics does not know, :class:`JointNamesError` for a
    joints topic without the iiwa's seven joints, :class:`MissingTopicError` also for a force in
    the flange or tool frame without a joints topic.
    """
    path = Path(path)
    wanted = _wanted_topics(topics)
    data, available, typestore, source, recovery = _read_messages(
        path, wanted.values(), recover=recover, progress=progress
    )

    required = [role for role in ("displacement", "joints", "force") if role in wanted]
    for role in required + (["reference"] if require_reference else []):
        topic = wanted.get(role)
        if topic is None:
            raise MissingTopicError(f"{path}: no {role} topic configured")
        if topic not in data or not data[topic].raw:
            listing = ", ".join(sorted(available)) or "none"
            what = "has no messages" if topic in available else "is not in the bag"
            needed = (
                ": the offset reference needs it (the displacement reference does not)"
                if role == "reference"
                else ""
            )
            raise MissingTopicError(
                f"{path}: {role} topic {topic} {what} (topics: {listing}){needed}"
            )

    signal_roles = [
        r
        for r in ("displacement", "force", "reference")
        if r in wanted and wanted[r] in data and data[wanted[r]].raw
    ]
    stamps: dict[str, NDArray[np.int64]] = {}
    values: dict[str, NDArray[np.float64]] = {}
    quality: dict[str, TopicQuality] = {}
    for role in signal_roles:
        topic = wanted[role]
        topic_data = data[topic]
        with _decoding(path, topic, topic_data.msgtype):
            stamps[role], values[role] = decode_vector_stamped(
                topic_data.raw, topic_data.msgtype, typestore
            )
        _check_stamps(path, topic, stamps[role])
        if not np.isfinite(values[role]).all():
            raise CorruptBagError(f"{path}: topic {topic}: non-finite values")
        quality[role] = stamp_quality(topic, topic_data.msgtype, stamps[role])

    force_frame_id, force_frame = _check_frames(path, topics, data, typestore, tool, base_frames)
    span = dict(stamps)  # the signals the grid must lie within
    if topics.joints is not None:
        joint_stamps, q_kuka = _joint_states(path, topics.joints, data[topics.joints], typestore)
        quality["joints"] = stamp_quality(topics.joints, data[topics.joints].msgtype, joint_stamps)
        span["joints"] = joint_stamps
        T_flange_tool = None if tool is None else tool.transform()
        if topics.displacement is None:
            stamps["displacement"] = joint_stamps
            values["displacement"] = robot_frames.frame_poses(q_kuka, T_flange_tool)[1]
            signal_roles.insert(0, "displacement")
        if force_frame is not FrameKind.BASE:
            # the orientation at each force stamp (module docstring, Frames)
            q_at_force = robot_frames.interpolate_joint_positions(
                joint_stamps, q_kuka, stamps["force"]
            )
            R_base_force, _ = robot_frames.frame_poses(
                q_at_force, T_flange_tool if force_frame is FrameKind.TOOL else None
            )
            values["force"] = robot_frames.rotate_into_base(values["force"], R_base_force)
    frames = SignalFrames(
        displacement_from="pose" if topics.displacement is not None else "joints",
        displacement_point=(
            "pose" if topics.displacement is not None else "flange" if tool is None else "tool"
        ),
        force_frame_id=force_frame_id,
        force_frame=force_frame.value,
        tool=tool,
    )

    ground_truth, notes = None, []
    if "ground_truth" in wanted and wanted["ground_truth"] in data:
        gt_data = data[wanted["ground_truth"]]
        ground_truth, notes = _parse_ground_truth(gt_data.raw, typestore, gt_data.msgtype)

    dt_ns = int(round(np.median(np.diff(stamps["displacement"]))))
    t_start = max(int(s[0]) for s in span.values())
    t_end = min(int(s[-1]) for s in span.values())
    n_samples = (t_end - t_start) // dt_ns + 1 if t_end > t_start else 0
    rate_hz = 1e9 / dt_ns
    if n_samples < max(min_samples, 2):
        raise InsufficientDataError(
            f"{path}: topics {', '.join(q.topic for q in quality.values())} overlap for "
            f"{n_samples} samples ({max(t_end - t_start, 0) * 1e-9:.3g} s at {rate_hz:.4g} Hz); "
            f"the requested resolution needs at least {min_samples} samples "
            f"({min_samples / rate_hz:.3g} s)"
        )
    t_grid = t_start + dt_ns * np.arange(n_samples, dtype=np.int64)
    resampled = {role: _interpolate(t_grid, stamps[role], values[role]) for role in signal_roles}

    rest = None
    if ground_truth is not None and ground_truth.get("rest_position") is not None:
        rest = np.asarray(ground_truth["rest_position"], dtype=np.float64)
        if rest.shape != (3,):
            notes.append("ground truth rest_position is not a 3-vector: mean position used")
            rest = None
    if rest is None:
        rest = resampled["displacement"].mean(axis=0)
    for q in quality.values():
        if q.missing_fraction > 0.01:
            notes.append(
                f"{q.topic}: {100 * q.missing_fraction:.1f} % of the time is in gaps "
                f"(longest {q.longest_gap_s * 1e3:.1f} ms), bridged by linear interpolation"
            )
    if recovery is not None:
        notes.append(
            f"recovered {recovery.bytes_recovered} of {recovery.bytes_total} bytes "
            f"({recovery.complete_chunks} complete chunks): {recovery.reason}"
        )

    dq = DataQuality(
        path=str(path),
        source=source,
        topics=quality,
        sample_rate_hz=rate_hz,
        n_samples=int(n_samples),
        duration_s=(n_samples - 1) / rate_hz,
        recovered=recovery is not None,
        recovery=recovery,
        notes=tuple(notes),
        frames=frames,
    )
    return Trial(
        path=str(path),
        t_s=(t_grid - t_start) * 1e-9,
        t0_ns=t_start,
        sample_rate_hz=rate_hz,
        displacement_m=resampled["displacement"] - rest,
        force_n=resampled["force"],
        reference_m=resampled.get("reference"),
        rest_position_m=rest,
        ground_truth=ground_truth,
        quality=dq,
        topics=topics,
    )


def required_samples(nperseg: int, noverlap: int, min_averages: int) -> int:
    """Count the samples that give ``min_averages`` Welch segments of ``nperseg``, ``noverlap``."""
    if min_averages < 1:
        raise ValueError(f"{min_averages=} must be >= 1")
    return nperseg + (min_averages - 1) * (nperseg - noverlap)


__all__ = [
    "BagError",
    "CorruptBagError",
    "DataQuality",
    "InsufficientDataError",
    "JointNamesError",
    "MissingTopicError",
    "NonMonotonicStampsError",
    "RecoveryInfo",
    "SignalFrames",
    "TopicQuality",
    "Trial",
    "TrialTopics",
    "TruncatedBagError",
    "UnknownFrameError",
    "decode_joint_states",
    "decode_vector_stamped",
    "frame_ids",
    "read_trial",
    "required_samples",
    "stamp_quality",
]
