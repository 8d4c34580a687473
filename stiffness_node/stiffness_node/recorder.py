"""rclpy-free core of the recorder: topic table, QoS adaptation, configuration and the bag writer.

The bag is a rosbag2 directory (``metadata.yaml`` + ``<name>.mcap``, version 9) written with
``rosbags`` from the raw CDR bytes as they came off the wire; the log time of a message is its
receive time, as ``ros2 bag record`` does. :mod:`stiffness_node.recorder_node` moves the messages.

Bounded loss on SIGKILL
-----------------------
rosbags 0.11.9's MCAP writer (``rosbags/rosbag2/storage_mcap.py``, ``McapWriter``) keeps the
pending chunk in a ``BytesIO`` and writes it only when it exceeds 1 MiB (hard-coded), through a
buffered file: at the experiment's ~0.5 MB/s that is ~2 s of data in memory, all lost on SIGKILL.
:class:`BagWriter` therefore closes the pending chunk every ``chunk_period_s`` (its
``close_chunk``) and flushes the file, so the OS holds every chunk older than that; a killed
recorder leaves an ``.mcap`` without summary or footer (and no ``metadata.yaml``) whose complete
chunks a stream reader reads up to the truncation. Lost on SIGKILL: the pending chunk
(< ``chunk_period_s`` plus one take period) and what DDS had delivered but the loop not yet taken
(< one take period). That relies on ``McapWriter`` internals (``chunk``, ``close_chunk``, ``bio``),
checked at import; requirements.txt pins rosbags, and the SIGKILL test fails if they change.
Small chunks cost little: per chunk ~100 B of records plus ~20 B per topic in the summary.
"""

from __future__ import annotations

import enum
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.typesys import Stores, get_typestore

from iiwa_common.parameters import check_parameters, check_range, param

__all__ = [
    "TopicSpec",
    "EXPERIMENT_TOPICS",
    "parse_topic_spec",
    "Reliability",
    "Durability",
    "RequestedQos",
    "adapt_to_offers",
    "qos_from_profile",
    "RecorderConfig",
    "RecorderError",
    "BagWriter",
    "TYPESTORE",
    "default_bag_name",
    "Compression",
    "SequenceGaps",
]

#: Message definitions and RIHS01 hashes of the bag (they equal rclpy's on Jazzy).
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

if not callable(
    getattr(McapWriter, "close_chunk", None)
):  # the internal BagWriter relies on (module notes)
    raise ImportError(
        "rosbags' McapWriter has no close_chunk(): BagWriter cannot bound its chunks"
    )


class RecorderError(Exception):
    """The bag cannot be opened or written."""


@dataclass(frozen=True)
class TopicSpec:
    """A recorded topic: name, type ``pkg/msg/Name`` and whether to subscribe transient local.

    The name is absolute or relative (resolved in the recorder's namespace).
    """

    topic: str
    msgtype: str
    transient_local: bool = False

    def __post_init__(self) -> None:
        if not _TOPIC_NAME.fullmatch(self.topic):
            raise ValueError(f"topic={self.topic!r} is not a ROS topic name")
        if self.msgtype not in TYPESTORE.fielddefs:
            raise ValueError(
                f"type {self.msgtype!r} of {self.topic} is not a message type of rosbags' "
                "ROS2_JAZZY typestore (write it as pkg/msg/Name)"
            )


_TOPIC_NAME = re.compile(r"/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")

#: The experiment's topics (the interface contract), relative: in the root namespace the names of
#: the notes, beside lbr_fri_ros2_stack (``-r __ns:=/lbr``) the stack's. The last two are the
#: stack's (ros2_control's forward command controller and its estimated wrench). Ground truth is
#: latched: transient local.
EXPERIMENT_TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec("teleop/ee_target", "geometry_msgs/msg/PoseStamped"),
    TopicSpec("perturbation/offset", "geometry_msgs/msg/Vector3Stamped"),
    TopicSpec("iiwa/joint_command", "sensor_msgs/msg/JointState"),
    TopicSpec("joint_states", "sensor_msgs/msg/JointState"),
    TopicSpec("iiwa/ee_pose", "geometry_msgs/msg/PoseStamped"),
    TopicSpec("iiwa/ee_wrench", "geometry_msgs/msg/WrenchStamped"),
    TopicSpec("iiwa/fri_state", "diagnostic_msgs/msg/DiagnosticArray"),
    TopicSpec("sim_bridge/ground_truth", "std_msgs/msg/String", transient_local=True),
    TopicSpec("iiwa_ik/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
    TopicSpec("forward_position_controller/commands", "std_msgs/msg/Float64MultiArray"),
    TopicSpec("force_torque_broadcaster/wrench", "geometry_msgs/msg/WrenchStamped"),
)


def root_resolved(topic: str) -> str:
    """Return ``topic`` as resolved in the root namespace."""
    return topic if topic.startswith("/") else f"/{topic}"


def parse_topic_spec(text: str) -> TopicSpec:
    """Parse ``'topic:type'`` or ``'topic:type:transient_local'``; type pkg/msg/Name or pkg/Name.

    >>> parse_topic_spec('/chatter:std_msgs/String')
    TopicSpec(topic='/chatter', msgtype='std_msgs/msg/String', transient_local=False)
    """
    parts = text.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "transient_local"):
        raise ValueError(f"topic {text!r} must be 'topic:type' or 'topic:type:transient_local'")
    msgtype = parts[1]
    if msgtype.count("/") == 1:
        package, name = msgtype.split("/")
        msgtype = f"{package}/msg/{name}"
    return TopicSpec(parts[0], msgtype, transient_local=len(parts) == 3)


# ------------------------------------------------------------------------------------------ QoS
class Reliability(enum.Enum):
    """Reliability of a recorder subscription."""

    RELIABLE = "reliable"
    BEST_EFFORT = "best_effort"


class Durability(enum.Enum):
    """Durability of a recorder subscription."""

    TRANSIENT_LOCAL = "transient_local"
    VOLATILE = "volatile"


@dataclass(frozen=True)
class RequestedQos:
    """What a recorder subscription asks for (history keep-last, depth from the config)."""

    reliability: Reliability
    durability: Durability

    @classmethod
    def initial(cls, spec: TopicSpec) -> "RequestedQos":
        """Return reliable, and transient local where the table says so (the contract's offers)."""
        return cls(
            Reliability.RELIABLE,
            Durability.TRANSIENT_LOCAL if spec.transient_local else Durability.VOLATILE,
        )


def adapt_to_offers(requested: RequestedQos, offers: Iterable[Qos]) -> RequestedQos:
    """Downgrade the request just enough that every offering publisher matches, as rosbag2 does.

    A reliable request does not match a best-effort publisher, nor a transient-local request a
    volatile one (DDS request/offer rules), so any such offer downgrades that policy. Nothing is
    upgraded: a new transient-local subscription would replay what was already recorded.
    """
    offers = list(offers)
    reliability, durability = requested.reliability, requested.durability
    if any(q.reliability == QosReliability.BEST_EFFORT for q in offers):
        reliability = Reliability.BEST_EFFORT
    if any(q.durability == QosDurability.VOLATILE for q in offers):
        durability = Durability.VOLATILE
    return RequestedQos(reliability, durability)


def _qos_time(duration: Any) -> QosTime:
    return QosTime(*divmod(int(duration.nanoseconds), 1_000_000_000))


def qos_from_profile(profile: Any) -> Qos:
    """Rosbags Qos of an rclpy QoSProfile (the policy enums share rmw's values)."""
    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=_qos_time(profile.deadline),
        lifespan=_qos_time(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


# ------------------------------------------------------------------------------------------ losses
class SequenceGaps:
    """Messages lost per topic, counted from the publishers' sequence numbers.

    A DDS writer numbers its samples 1, 2, 3, ...; the take info carries that number
    (``publication_sequence_number``) but not the writer, so the publishers of a topic are told
    apart as streams: a number continues the stream whose last number is the largest below it
    (each publisher counts up on its own, so its next number lies just above its last). A number
    below every stream starts a new one (a new or restarted publisher) and counts no loss: what a
    publisher sent before it matched the recorder was never due to it. A stream that skips
    numbers lost the skipped messages. Exact for a topic with one publisher, as every robot
    stream has; with several, a gap can be counted on the wrong stream once their numbers cross,
    and a lost tail (nothing after it arrives) is not seen. At most ``max_streams`` per topic are
    kept (the lowest is forgotten).
    """

    def __init__(self, max_streams: int = 8) -> None:
        self.max_streams = max_streams
        self.lost: dict[str, int] = {}
        self._streams: dict[str, list[int]] = {}

    def note(self, topic: str, sequence: int) -> int:
        """Count message ``sequence`` of ``topic``; return how many it shows lost before it."""
        streams = self._streams.setdefault(topic, [])
        below = [i for i, last in enumerate(streams) if last < sequence]
        if not below:
            streams.append(sequence)
            if len(streams) > self.max_streams:
                streams.remove(min(streams))
            self.lost.setdefault(topic, 0)
            return 0
        index = max(below, key=streams.__getitem__)
        skipped = sequence - streams[index] - 1
        streams[index] = sequence
        self.add(topic, skipped)
        return skipped

    def add(self, topic: str, count: int) -> None:
        """Count ``count`` messages of ``topic`` lost otherwise (e.g. taken but not written)."""
        self.lost[topic] = self.lost.get(topic, 0) + count

    @property
    def total(self) -> int:
        """Messages lost on all topics."""
        return sum(self.lost.values())


# ------------------------------------------------------------------------------------------ config
class Compression(enum.Enum):
    """MCAP chunk compression; rosbags, mcap and mcap_ros2 readers all decompress zstd."""

    NONE = "none"  # as ros2 bag record
    ZSTD = "zstd"  # zstd per chunk, each chunk on its own (a truncated file stays readable)


def default_bag_name() -> str:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS`` in local time, as ``ros2 bag record`` names bags."""
    return time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


@dataclass(frozen=True)
class RecorderConfig:
    """Validated, immutable configuration of the recorder; field names are its ROS parameters.

    Derived: ``topics`` (the experiment table plus ``extra_topics``), ``bag_path``.
    """

    output_path: str = param(
        "",
        "Bag directory to create (refused if it exists); empty: "
        "rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory.",
    )
    extra_topics: tuple[str, ...] = param(
        (),
        "More topics to record, as 'topic:type' (type pkg/msg/Name) or "
        "'topic:type:transient_local'.",
    )
    qos_depth: int = param(
        1000,
        "History depth of every recorder subscription (reliable unless a publisher "
        "offers only best effort).",
        ge=1,
        le=100_000,
    )
    take_period_s: float = param(
        0.01, "Period of the loop that takes all queued messages in batches [s].", ge=0.001, le=0.5
    )
    chunk_period_s: float = param(
        0.1,
        "Close the pending MCAP chunk and flush at least this often [s], take_period_s to 60: "
        "the data a SIGKILL can lose.",
        ge=0.001,
        le=60.0,
    )
    compression: str = param(
        Compression.ZSTD.value,
        "MCAP chunk compression: zstd (smaller, at no measurable CPU cost) or none (as ros2 bag "
        "record).",
        choices=[c.value for c in Compression],
    )

    topics: tuple[TopicSpec, ...] = field(init=False, repr=False, compare=False)
    bag_path: Path = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_parameters(self)
        check_range("chunk_period_s", self.chunk_period_s, ge=self.take_period_s, le=60.0)
        try:
            extra = tuple(parse_topic_spec(text) for text in self.extra_topics)
        except ValueError as err:
            raise ValueError(f"extra_topics: {err}") from err
        object.__setattr__(self, "topics", EXPERIMENT_TOPICS + extra)
        self.resolved_topics(root_resolved)  # the duplicates of the root namespace
        object.__setattr__(self, "bag_path", Path(self.output_path or default_bag_name()))

    def resolved_topics(self, resolve: Callable[[str], str]) -> tuple[TopicSpec, ...]:
        """Return :attr:`topics` with their names resolved by ``resolve`` (a node's namespace).

        Raises
        ------
        ValueError
            Two topics resolve to one name (``extra_topics``).
        """
        resolved = tuple(replace(t, topic=resolve(t.topic)) for t in self.topics)
        names = [t.topic for t in resolved]
        twice = sorted({name for name in names if names.count(name) > 1})
        if twice:
            raise ValueError(f"extra_topics: {twice} recorded already")
        return resolved


# ------------------------------------------------------------------------------------------ writer
class _ChunkedMcapWriter(McapWriter):
    """rosbags' MCAP storage that can also close its pending chunk on demand (module notes)."""

    def close_chunk_and_flush(self) -> bool:
        """Write the pending chunk (if it holds messages), flush the file to the OS; True if so."""
        if not self.chunk.msgs:
            return False
        self.close_chunk()
        self.bio.flush()
        return True


class _Writer(Writer):
    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _ChunkedMcapWriter}


class BagWriter:
    """A rosbag2 MCAP bag of raw CDR messages whose chunks close at least every ``chunk_period_s``.

    Use from one thread. Topics are added with :meth:`add_topic` (before their first message);
    :meth:`write` takes the raw bytes and the log time [ns]; :meth:`maybe_close_chunk` closes the
    pending chunk when it is older than the chunk period; :meth:`close` writes the summary and
    ``metadata.yaml``.

    Raises
    ------
    RecorderError
        If ``path`` exists (never overwritten) or cannot be created.
    """

    def __init__(
        self,
        path: Path | str,
        *,
        chunk_period_s: float = 0.1,
        compression: Compression = Compression.NONE,
    ) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise RecorderError(
                f"{self.path} exists already: refusing to overwrite it "
                "(choose another output_path)"
            )
        self._writer = _Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compression is Compression.ZSTD:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        try:
            self._writer.open()
        except (WriterError, OSError) as err:
            raise RecorderError(f"cannot create the bag {self.path}: {err}") from err
        self._chunk_period_ns = round(chunk_period_s * 1e9)
        self._chunk_opened_ns: int | None = (
            None  # monotonic time of the first message of the pending chunk
        )
        self._connections: dict[str, Connection] = {}
        self.counts: dict[str, int] = {}
        self.chunks_closed = 0
        self.closed = False

    @property
    def mcap_path(self) -> Path:
        """The ``.mcap`` file inside the bag directory."""
        return self.path / f"{self.path.name}.mcap"

    def has_topic(self, topic: str) -> bool:
        """Tell whether ``topic`` is registered."""
        return topic in self._connections

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = ()) -> None:
        """Register ``topic``, its type and the QoS profiles its publishers offer (metadata)."""
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=TYPESTORE, offered_qos_profiles=list(offered_qos)
        )
        self.counts[topic] = 0

    def write(self, topic: str, raw: bytes, log_time_ns: int) -> None:
        """Append one message (raw CDR bytes) of a registered topic."""
        if self._chunk_opened_ns is None:
            self._chunk_opened_ns = time.monotonic_ns()
        self._writer.write(self._connections[topic], log_time_ns, raw)
        self.counts[topic] += 1

    def maybe_close_chunk(self, now_ns: int | None = None) -> bool:
        """Close and flush the pending chunk if its first message is ``chunk_period_s`` old.

        True if it closed one.
        """
        if self._chunk_opened_ns is None:
            return False
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        if now_ns - self._chunk_opened_ns < self._chunk_period_ns:
            return False
        return self.close_chunk()

    def close_chunk(self) -> bool:
        """Close and flush the pending chunk now (if it holds messages)."""
        self._chunk_opened_ns = None
        closed = self._writer.storage.close_chunk_and_flush()  # type: ignore[union-attr]
        self.chunks_closed += closed
        return closed

    def close(self) -> None:
        """Write the last chunk, the summary and metadata.yaml (idempotent)."""
        if not self.closed:
            self.closed = True
            self._writer.close()
