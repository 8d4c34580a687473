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
interval of the displacement topic, over the time span that every signal covers.

Decoding
--------
The messages are decoded by :mod:`iiwa_common.cdr` from the layouts of the reader's rosbags
typestore (with the types a bag defines): the stamps and 3-vectors of all messages of a topic at
once with numpy (:func:`iiwa_common.cdr.stamped_values`), the ground truth in full.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from iiwa_common import cdr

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


@dataclass(frozen=True)
class TrialTopics:
    """Topic names of a trial. ``reference`` and ``ground_truth`` are optional (None: not read)."""

    displacement: str = "/iiwa/ee_pose"
    force: str = "/iiwa/ee_wrench"
    reference: str | None = "/perturbation/offset"
    ground_truth: str | None = "/sim_bridge/ground_truth"

    def __post_init__(self) -> None:
        for name in ("displacement", "force", "reference", "ground_truth"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, str) and value.startswith("/")):
                raise ValueError(f"topic {name}={value!r} must be an absolute topic name")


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
class DataQuality:
    """How the trial was read and how good its timing is."""

    path: str
    source: str  # "rosbag2" | "mcap" | "recovered"
    topics: dict[str, TopicQuality]  # by role: displacement, force, reference
    sample_rate_hz: float
    n_samples: int
    duration_s: float
    recovered: bool
    recovery: RecoveryInfo | None
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Return the fields as nested dicts (for JSON)."""
        return asdict(self)


@dataclass(frozen=True)
class Trial:
    """One trial on a uniform time base.

    ``displacement_m`` is the measured end-effector position minus ``rest_position_m`` (the
    ground truth's rest position when the bag has one, else the mean position), base frame.
    ``force_n`` is the measured force of the hand on the robot. ``reference_m`` is the commanded
    perturbation offset (None when not read).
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


def read_trial(
    path: str | os.PathLike[str],
    *,
    topics: TrialTopics = TrialTopics(),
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
    require_reference : raise :class:`MissingTopicError` when the reference topic is absent.
    min_samples : fewest samples on the uniform grid the caller can use (e.g. what the requested
        spectral resolution needs); fewer raise :class:`InsufficientDataError`.
    recover : read files without footer (recorder killed) up to the last complete chunk; if
        False they raise :class:`TruncatedBagError`.
    progress : called as ``progress(done, total)`` while reading (messages; bytes when
        recovering).

    Raises
    ------
    BagError (one of its subclasses), naming the file and topic.
    """
    path = Path(path)
    wanted = _wanted_topics(topics)
    data, available, typestore, source, recovery = _read_messages(
        path, wanted.values(), recover=recover, progress=progress
    )

    required = ["displacement", "force"] + (["reference"] if require_reference else [])
    for role in required:
        topic = wanted.get(role)
        if topic is None:
            raise MissingTopicError(f"{path}: no {role} topic configured")
        if topic not in data or not data[topic].raw:
            listing = ", ".join(sorted(available)) or "none"
            what = "has no messages" if topic in available else "is not in the bag"
            raise MissingTopicError(f"{path}: {role} topic {topic} {what} (topics: {listing})")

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
        try:
            stamps[role], values[role] = decode_vector_stamped(
                topic_data.raw, topic_data.msgtype, typestore
            )
        except ValueError as err:
            raise CorruptBagError(f"{path}: topic {topic}: {err}") from err
        except Exception as err:  # noqa: BLE001  rosbags SerdeError and friends
            raise CorruptBagError(
                f"{path}: topic {topic}: cannot decode {topic_data.msgtype} "
                f"({type(err).__name__}: {err})"
            ) from err
        _check_stamps(path, topic, stamps[role])
        if not np.isfinite(values[role]).all():
            raise CorruptBagError(f"{path}: topic {topic}: non-finite values")
        quality[role] = stamp_quality(topic, topic_data.msgtype, stamps[role])

    ground_truth, notes = None, []
    if "ground_truth" in wanted and wanted["ground_truth"] in data:
        gt_data = data[wanted["ground_truth"]]
        ground_truth, notes = _parse_ground_truth(gt_data.raw, typestore, gt_data.msgtype)

    dt_ns = int(round(np.median(np.diff(stamps["displacement"]))))
    t_start = max(int(s[0]) for s in stamps.values())
    t_end = min(int(s[-1]) for s in stamps.values())
    n_samples = (t_end - t_start) // dt_ns + 1 if t_end > t_start else 0
    rate_hz = 1e9 / dt_ns
    if n_samples < max(min_samples, 2):
        raise InsufficientDataError(
            f"{path}: topics {', '.join(wanted[r] for r in signal_roles)} overlap for {n_samples} "
            f"samples ({max(t_end - t_start, 0) * 1e-9:.3g} s at {rate_hz:.4g} Hz); "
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
    "MissingTopicError",
    "NonMonotonicStampsError",
    "RecoveryInfo",
    "TopicQuality",
    "Trial",
    "TrialTopics",
    "TruncatedBagError",
    "decode_vector_stamped",
    "read_trial",
    "required_samples",
    "stamp_quality",
]
