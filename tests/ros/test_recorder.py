"""The recorder: topic table and QoS adaptation, the chunk-bounded bag writer, and the node,
in-process (private Context) and as the ``recorder`` console script under SIGINT, SIGTERM and
SIGKILL.

Bags are read back with rosbags' AnyReader and mcap_ros2 (complete bags) and with mcap's
StreamReader up to the truncation (a killed recorder's bag: no summary, no metadata.yaml).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, Vector3Stamped, WrenchStamped
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosReliability
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String

from iiwa_common import direct_take, ros_io
from stiffness_node import recorder_node
from stiffness_node.recorder import (
    EXPERIMENT_TOPICS,
    TYPESTORE,
    BagWriter,
    Compression,
    Durability,
    RecorderConfig,
    RecorderError,
    Reliability,
    RequestedQos,
    SequenceGaps,
    TopicSpec,
    adapt_to_offers,
    parse_topic_spec,
    qos_from_profile,
)
from stiffness_node.recorder_node import RecorderNode

RECORDER = Path(sys.executable).parent / "recorder"
RELIABLE_10 = ros_io.realtime_qos("reliable", 10)
BEST_EFFORT_10 = ros_io.realtime_qos("best_effort", 10)
LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


# ------------------------------------------------------------------------------------ messages
def pose(i: int, stamp_ns: int) -> PoseStamped:
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.001 * i]
    return ros_io.pose_stamped(T, "iiwa_link_0", stamp_ns)


def offset(i: int, stamp_ns: int) -> Vector3Stamped:
    msg = Vector3Stamped()
    msg.header.stamp, msg.header.frame_id = ros_io.ns_to_stamp(stamp_ns), "iiwa_link_0"
    msg.vector.z = 1e-4 * i
    return msg


def joints(i: int, stamp_ns: int) -> JointState:
    return ros_io.joint_state(
        [f"iiwa_joint_{j}" for j in range(1, 8)], np.full(7, 0.01 * i), stamp_ns
    )


def wrench(i: int, stamp_ns: int) -> WrenchStamped:
    msg = WrenchStamped()
    msg.header.stamp, msg.header.frame_id = ros_io.ns_to_stamp(stamp_ns), "iiwa_link_0"
    msg.wrench.force.x = 0.1 * i
    return msg


def fri_state(i: int, stamp_ns: int) -> DiagnosticArray:
    return ros_io.diagnostic_array(stamp_ns, "fri", "", "OK", "COMMANDING_ACTIVE", {"count": i})


# (topic, message class, maker, publisher QoS): joint commands best effort, as iiwa_ik publishes
# by default
STREAMS = [
    ("/teleop/ee_target", PoseStamped, pose, RELIABLE_10),
    ("/perturbation/offset", Vector3Stamped, offset, RELIABLE_10),
    ("/joint_states", JointState, joints, RELIABLE_10),
    ("/iiwa/ee_wrench", WrenchStamped, wrench, RELIABLE_10),
    ("/iiwa/fri_state", DiagnosticArray, fri_state, RELIABLE_10),
    ("/iiwa/joint_command", JointState, joints, BEST_EFFORT_10),
]
GROUND_TRUTH = json.dumps({"stiffness": [[200.0, 0, 0], [0, 200.0, 0], [0, 0, 200.0]], "seed": 0})


def header_stamp(msg) -> int:
    return ros_io.stamp_to_ns(msg.header.stamp)


def read_bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    """{topic: [(log time ns, message)]} of a complete bag, with rosbags."""
    messages: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        for connection, t_ns, raw in reader.messages(connections=reader.connections):
            messages.setdefault(connection.topic, []).append(
                (t_ns, reader.deserialize(raw, connection.msgtype))
            )
    return messages


def read_mcap_ros2(mcap_path: Path) -> dict[str, list[object]]:
    """{topic: [decoded message]} of a complete MCAP file, with mcap_ros2 (the other reader)."""
    messages: dict[str, list[object]] = {}
    with mcap_path.open("rb") as f:
        for _, channel, _, decoded in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            messages.setdefault(channel.topic, []).append(decoded)
    return messages


def read_truncated(mcap_path: Path) -> dict[str, list[bytes]]:
    """{topic: [raw CDR]} of the messages in the complete chunks of a maybe truncated MCAP file."""
    topics: dict[int, str] = {}
    messages: dict[str, list[bytes]] = {}
    with mcap_path.open("rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    messages.setdefault(topics[record.channel_id], []).append(record.data)
        except EndOfFile:  # the truncation of a killed writer: everything before it has been read
            pass
    return messages


# ------------------------------------------------------------------------------------------ core
@pytest.mark.parametrize(
    "text, expected",
    [
        ("/chatter:std_msgs/String", TopicSpec("/chatter", "std_msgs/msg/String")),
        ("/a/b:geometry_msgs/msg/PoseStamped", TopicSpec("/a/b", "geometry_msgs/msg/PoseStamped")),
        ("a/b:std_msgs/String", TopicSpec("a/b", "std_msgs/msg/String")),  # in the namespace
        (
            "/latched:std_msgs/msg/String:transient_local",
            TopicSpec("/latched", "std_msgs/msg/String", True),
        ),
    ],
)
def test_topic_specs_parse(text, expected):
    assert parse_topic_spec(text) == expected


@pytest.mark.parametrize(
    "text, match",
    [
        ("/chatter", "must be 'topic:type'"),
        ("1chatter:std_msgs/String", "not a ROS topic name"),
        ("/chat ter:std_msgs/String", "not a ROS topic name"),
        ("/chatter:std_msgs/NoSuchType", "not a message type"),
        ("/x:std_msgs/String:latched", "must be 'topic:type'"),
    ],
)
def test_bad_topic_specs_are_refused(text, match):
    with pytest.raises(ValueError, match=match):
        parse_topic_spec(text)


def _offer(reliability, durability):
    return qos_from_profile(
        QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=10,
            reliability=reliability,
            durability=durability,
        )
    )


RELIABLE_VOLATILE = RequestedQos(Reliability.RELIABLE, Durability.VOLATILE)
RELIABLE_LATCHED = RequestedQos(Reliability.RELIABLE, Durability.TRANSIENT_LOCAL)


@pytest.mark.parametrize(
    "requested, offers, expected",
    [
        (RELIABLE_VOLATILE, [], RELIABLE_VOLATILE),
        (
            RELIABLE_VOLATILE,
            [(ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)],
            RELIABLE_VOLATILE,
        ),
        (
            RELIABLE_VOLATILE,
            [
                (ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE),
                (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE),
            ],
            RequestedQos(Reliability.BEST_EFFORT, Durability.VOLATILE),
        ),
        (
            RELIABLE_LATCHED,
            [(ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)],
            RELIABLE_LATCHED,
        ),
        (
            RELIABLE_LATCHED,
            [(ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)],
            RELIABLE_VOLATILE,
        ),
    ],
)
def test_requests_are_downgraded_only_as_far_as_the_offers_need(requested, offers, expected):
    assert adapt_to_offers(requested, [_offer(*o) for o in offers]) == expected


def test_qos_profile_conversion_keeps_the_policies():
    qos = qos_from_profile(LATCHED)
    assert (qos.reliability, qos.durability, qos.depth) == (
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL,
        1,
    )


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"qos_depth": 0}, "qos_depth"),
        ({"take_period_s": 0.0}, "take_period_s"),
        ({"chunk_period_s": 0.001}, "chunk_period_s"),
        ({"compression": "lz4"}, "compression"),
        ({"extra_topics": ("/joint_states:sensor_msgs/JointState",)}, "recorded already"),
        ({"extra_topics": ("/x:y",)}, "extra_topics"),
    ],
)
def test_invalid_configs_are_refused_with_the_parameter_name(changes, match):
    with pytest.raises(ValueError, match=match):
        RecorderConfig(**changes)


def test_config_records_the_table_plus_extra_topics():
    config = RecorderConfig(output_path="bags/x", extra_topics=("/chatter:std_msgs/String",))
    assert config.topics == EXPERIMENT_TOPICS + (TopicSpec("/chatter", "std_msgs/msg/String"),)
    assert [t.topic for t in config.topics if t.transient_local] == ["sim_bridge/ground_truth"]
    assert RecorderConfig().bag_path.name.startswith("rosbag2_")


def test_bag_writer_refuses_an_existing_directory(tmp_path):
    with pytest.raises(RecorderError, match="exists already: refusing to overwrite"):
        BagWriter(tmp_path)


@pytest.mark.parametrize("compression", list(Compression))
def test_bag_writer_chunks_are_on_disk_before_close_and_the_closed_bag_reads_everywhere(
    tmp_path, compression
):
    bag = tmp_path / "bag"
    writer = BagWriter(bag, chunk_period_s=0.1, compression=compression)
    writer.add_topic("/teleop/ee_target", "geometry_msgs/msg/PoseStamped")
    t0 = 1_700_000_000_000_000_000
    for i in range(100):
        writer.write("/teleop/ee_target", serialize_message(pose(i, t0 + i)), t0 + i)
        if i in (39, 79):
            assert writer.maybe_close_chunk(time.monotonic_ns() + 10**9)  # as if 1 s had passed
    assert not writer.maybe_close_chunk(time.monotonic_ns())  # the new chunk is younger than 0.1 s
    # before close: two chunks (80 messages) readable from the file, the other 20 pending in memory
    survived = read_truncated(writer.mcap_path)["/teleop/ee_target"]
    assert [header_stamp(deserialize_message(raw, PoseStamped)) for raw in survived] == [
        t0 + i for i in range(80)
    ]
    writer.close()
    messages = read_bag(bag)["/teleop/ee_target"]
    assert [t for t, _ in messages] == [t0 + i for i in range(100)]
    assert [header_stamp(m) for _, m in messages] == [t0 + i for i in range(100)]
    decoded = read_mcap_ros2(writer.mcap_path)["/teleop/ee_target"]
    assert [m.pose.position.z for m in decoded] == pytest.approx([0.001 * i for i in range(100)])
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["message_count"] == 100 and metadata["storage_identifier"] == "mcap"


# ------------------------------------------------------------------------------ in-process node
def wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def publish_streams(publishers, n: int, rate_hz: float) -> dict[str, list[int]]:
    """Publish ``n`` messages on every stream at ``rate_hz``; {topic: published stamps}."""
    stamps: dict[str, list[int]] = {topic: [] for topic, *_ in STREAMS}
    start = time.monotonic()
    for i in range(n):
        for (topic, _, make, _), publisher in zip(STREAMS, publishers, strict=True):
            stamp_ns = time.time_ns()
            publisher.publish(make(i, stamp_ns))
            stamps[topic].append(stamp_ns)
        time.sleep(max(0.0, start + (i + 1) / rate_hz - time.monotonic()))
    return stamps


def test_in_the_lbr_namespace_it_records_the_stacks_topics_by_their_full_names(tmp_path):
    """``-r __ns:=/lbr``: the table's relative names are the stack's (/lbr/joint_states, its
    forward controller's commands and estimated wrench); an absolute extra topic stays; a relative
    extra topic that resolves to a table topic is refused."""
    ctx = Context()
    rclpy.init(context=ctx)
    bag = tmp_path / "trial"
    peer = rclpy.create_node("lbr_stack", context=ctx)
    recorder = None
    try:
        streams = [
            ("/lbr/joint_states", JointState, joints),
            ("/lbr/force_torque_broadcaster/wrench", WrenchStamped, wrench),
            ("/chatter", String, lambda i, _: String(data=str(i))),
        ]
        publishers = [peer.create_publisher(cls, topic, RELIABLE_10) for topic, cls, _ in streams]
        commands = peer.create_publisher(
            Float64MultiArray, "/lbr/forward_position_controller/commands", RELIABLE_10
        )
        recorder = RecorderNode(
            context=ctx,
            namespace="/lbr",
            parameter_overrides=[
                Parameter("output_path", value=str(bag)),
                Parameter("extra_topics", value=["/chatter:std_msgs/String"]),
            ],
        )
        assert wait_until(
            lambda: all(p.get_subscription_count() >= 1 for p in [*publishers, commands]), 5.0
        )
        assert wait_until(
            lambda: min(recorder.matched_publishers[t] for t, *_ in streams) >= 1, 5.0
        )
        n = 20
        for i in range(n):
            for (_, _, make), publisher in zip(streams, publishers, strict=True):
                publisher.publish(make(i, time.time_ns()))
            commands.publish(ros_io.float64_multi_array(np.full(7, 0.01 * i)))
            time.sleep(0.005)
        assert wait_until(lambda: all(recorder.counts[t] >= n for t, *_ in streams), 5.0)
        recorder.destroy_node()
        recorder = None
        with pytest.raises(ValueError, match="recorded already"):
            RecorderNode(
                context=ctx,
                namespace="/lbr",
                parameter_overrides=[
                    Parameter("output_path", value=str(tmp_path / "refused")),
                    Parameter("extra_topics", value=["/lbr/joint_states:sensor_msgs/JointState"]),
                ],
            )
    finally:
        for node in (recorder, peer):
            if node is not None:
                node.destroy_node()
        ctx.try_shutdown()
    messages = read_bag(bag)
    for topic, *_ in streams:
        assert len(messages[topic]) == n, topic
    forward = messages["/lbr/forward_position_controller/commands"]
    assert [m.data[0] for _, m in forward] == pytest.approx([0.01 * i for i in range(n)])
    assert "/joint_states" not in messages and "/iiwa/ee_pose" not in messages


def test_round_trip_records_every_message_in_order_with_stamps_and_the_latched_ground_truth(
    tmp_path,
):
    ctx = Context()
    rclpy.init(context=ctx)
    bag = tmp_path / "trial"
    peer = rclpy.create_node("experiment", context=ctx)
    recorder = None
    try:
        truth_pub = peer.create_publisher(String, "/sim_bridge/ground_truth", LATCHED)
        truth_pub.publish(
            String(data=GROUND_TRUTH)
        )  # before the recorder exists: only transient local gets it
        publishers = [peer.create_publisher(cls, topic, qos) for topic, cls, _, qos in STREAMS]
        recorder = RecorderNode(
            context=ctx, parameter_overrides=[Parameter("output_path", value=str(bag))]
        )
        # the best-effort joint command publisher matches only once the recorder adapted (<= 0.5 s)
        assert wait_until(
            lambda: (
                all(p.get_subscription_count() >= 1 for p in publishers)
                and min(recorder.matched_publishers[t] for t, *_ in STREAMS) >= 1
            ),
            5.0,
        )
        assert wait_until(lambda: recorder.counts["/sim_bridge/ground_truth"] == 1, 5.0)
        n = 300
        published = publish_streams(publishers, n, rate_hz=300.0)
        assert wait_until(lambda: all(recorder.counts[t] >= n for t, *_ in STREAMS), 5.0), (
            recorder.counts
        )
        assert recorder.requested_qos("/iiwa/joint_command").reliability is Reliability.BEST_EFFORT
        assert recorder.requested_qos("/teleop/ee_target") == RELIABLE_VOLATILE
        assert sum(recorder.lost.values()) == 0, recorder.lost  # every message arrived
        recorder.destroy_node()  # finalises the bag
        recorder = None
    finally:
        for node in (recorder, peer):
            if node is not None:
                node.destroy_node()
        ctx.try_shutdown()

    messages = read_bag(bag)
    for topic, *_ in STREAMS:
        log_times = [t for t, _ in messages[topic]]
        assert [header_stamp(m) for _, m in messages[topic]] == published[topic], topic
        assert log_times == sorted(log_times)
        assert all(
            0 <= t - stamp < 10**9 for t, stamp in zip(log_times, published[topic], strict=True)
        )  # receive time
    assert [m.position[0] for _, m in messages["/joint_states"]] == pytest.approx(
        [0.01 * i for i in range(n)]
    )
    assert [m.data for _, m in messages["/sim_bridge/ground_truth"]] == [GROUND_TRUTH]
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topics = {t["topic_metadata"]["name"]: t for t in metadata["topics_with_message_count"]}
    assert topics["/iiwa/ee_wrench"]["message_count"] == n
    assert (
        topics["/iiwa/joint_command"]["topic_metadata"]["offered_qos_profiles"][0]["reliability"]
        == "best_effort"
    )
    assert (
        topics["/sim_bridge/ground_truth"]["topic_metadata"]["offered_qos_profiles"][0][
            "durability"
        ]
        == "transient_local"
    )
    decoded = read_mcap_ros2(bag / "trial.mcap")
    assert {topic: len(ms) for topic, ms in decoded.items()} == {
        topic: len(ms) for topic, ms in messages.items()
    }
    assert [header_stamp(m) for m in decoded["/iiwa/fri_state"]] == published["/iiwa/fri_state"]


def test_sequence_gaps_count_exactly_what_each_publisher_lost():
    rng = np.random.default_rng(7)
    # the runs of numbers of one topic's publishers: (first arrival [s], count); a publisher
    # joining late and one restarted after its first run (numbers from 1 again)
    runs = [(0.0, 1000), (0.5, 1000), (1.0, 300)]
    arrivals, lost = [], 0
    for start_s, count in runs:
        kept = rng.random(count) > 0.05
        # oracle: a dropped message is seen as lost if a later one of its run arrives; what a run
        # drops at its start (before its first arrival) was never due, and its tail is unseen
        first, last = np.flatnonzero(kept)[[0, -1]]
        lost += int(np.sum(~kept[first : last + 1]))
        times = start_s + np.arange(count) * 1e-3
        arrivals += [(t, q) for t, q, k in zip(times, range(1, count + 1), kept, strict=True) if k]
    gaps = SequenceGaps()
    skipped = [gaps.note("/t", number) for _, number in sorted(arrivals)]
    assert gaps.lost == {"/t": lost} and sum(skipped) == lost == gaps.total
    assert gaps.note("/other", 5) == 0 and gaps.note("/other", 9) == 3 and gaps.total == lost + 3


def test_a_failing_batch_is_counted_reported_and_recording_goes_on(tmp_path):
    ctx = Context()
    rclpy.init(context=ctx)
    bag = tmp_path / "trial"
    peer = rclpy.create_node("experiment", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    recorder = None
    statuses = []
    topic, cls, make, qos = STREAMS[0]
    try:
        publisher = peer.create_publisher(cls, topic, qos)
        peer.create_subscription(
            DiagnosticArray,
            recorder_node.STATUS_TOPIC,
            lambda msg: statuses.append(msg.status[0]),
            ros_io.DIAGNOSTICS_QOS,
        )
        recorder = RecorderNode(
            context=ctx, parameter_overrides=[Parameter("output_path", value=str(bag))]
        )
        executor.add_node(peer)
        executor.add_node(recorder)

        def spin_until(condition, timeout_s: float = 5.0) -> bool:
            deadline = time.monotonic() + timeout_s
            while not condition():
                if time.monotonic() > deadline:
                    return False
                executor.spin_once(timeout_sec=0.01)
            return True

        assert spin_until(lambda: recorder.matched_publishers[topic] >= 1)
        close_chunk = recorder._writer.maybe_close_chunk

        def close_chunk_failing_once():
            recorder._writer.maybe_close_chunk = close_chunk
            raise OSError("disk hiccup")

        recorder._writer.maybe_close_chunk = close_chunk_failing_once
        published = []
        for i in range(100):
            published.append(time.time_ns())
            publisher.publish(make(i, published[-1]))
            executor.spin_once(timeout_sec=0.002)
        assert spin_until(lambda: recorder.counts[topic] == 100)
        assert recorder.loop_errors == 1
        # ERROR in the report after the failure, WARN from then on: the loop went on
        assert spin_until(lambda: statuses and statuses[-1].level == DiagnosticStatus.WARN)
        levels = [status.level for status in statuses]
        after = levels[levels.index(DiagnosticStatus.ERROR) + 1 :]
        assert after and set(after) == {DiagnosticStatus.WARN}
        values = {kv.key: kv.value for kv in statuses[-1].values}
        assert values["loop_errors"] == "1"
        assert values["last_loop_error"] == "OSError: disk hiccup"
        # the failure came after the batch was written: nothing lost
        assert values["lost"] == values[f"{topic} lost"] == "0"
        recorder.destroy_node()  # finalises the bag
        recorder = None
    finally:
        executor.shutdown()
        for node in (recorder, peer):
            if node is not None:
                node.destroy_node()
        ctx.try_shutdown()
    assert [header_stamp(m) for _, m in read_bag(bag)[topic]] == published


def test_recorder_refuses_to_overwrite_a_bag(tmp_path):
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(RecorderError, match="exists already"):
            RecorderNode(
                context=ctx, parameter_overrides=[Parameter("output_path", value=str(tmp_path))]
            )
    finally:
        ctx.try_shutdown()


# ------------------------------------------------------------------------------- console script
class RecorderProcess:
    """``recorder`` in a subprocess and a publisher of two of its topics in this process."""

    TOPICS = [("/teleop/ee_target", PoseStamped, pose), ("/iiwa/ee_wrench", WrenchStamped, wrench)]

    def __init__(self, bag: Path, *parameters: str):
        arguments = [a for p in (f"output_path:={bag}", *parameters) for a in ("-p", p)]
        self.process = subprocess.Popen(
            [str(RECORDER), "--ros-args", *arguments],
            env=dict(os.environ),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("experiment", context=self.ctx)
        self.publishers = [
            self.node.create_publisher(cls, topic, RELIABLE_10) for topic, cls, _ in self.TOPICS
        ]
        self.diagnostics = diagnostics = self.node.create_subscription(
            DiagnosticArray,
            recorder_node.STATUS_TOPIC,
            print,
            ros_io.DIAGNOSTICS_QOS,
            callback_group=direct_take.DirectTakeCallbackGroup(),
        )
        # cross-process discovery and matching can take seconds; both sides must have matched (the
        # recorder says so in its diagnostics), or the first messages may be lost
        assert wait_until(lambda: self._recorder_matched(diagnostics), 15.0), self.output()
        self.sent_ns: list[int] = []

    def recorded_messages(self) -> int:
        """The recorder's newest count of messages taken (its status reports), 0 if none came."""
        counts = [
            int({kv.key: kv.value for kv in msg.status[0].values}["messages"])
            for msg, _ in direct_take.take_all(self.diagnostics)
        ]
        self._recorded = max([getattr(self, "_recorded", 0), *counts])
        return self._recorded

    def _recorder_matched(self, diagnostics) -> bool:
        for msg, _ in direct_take.take_all(diagnostics):
            values = {kv.key: kv.value for kv in msg.status[0].values}
            if all(int(values[f"{topic} publishers"]) >= 1 for topic, *_ in self.TOPICS):
                return True
        return False

    def publish(
        self, duration_s: float, rate_hz: float = 500.0, *, kill_after_s: float | None = None
    ) -> int | None:
        """Publish on both topics for ``duration_s``; optionally SIGKILL the recorder on the way.

        Returns when it was killed [ns], or None.
        """
        killed_ns = None
        start = time.monotonic()
        i = 0
        while time.monotonic() - start < duration_s:
            stamp_ns = time.time_ns()
            for (_, _, make), publisher in zip(self.TOPICS, self.publishers, strict=True):
                publisher.publish(make(len(self.sent_ns), stamp_ns))
            self.sent_ns.append(stamp_ns)
            if (
                kill_after_s is not None
                and killed_ns is None
                and time.monotonic() - start >= kill_after_s
            ):
                self.process.kill()
                killed_ns = time.time_ns()
            i += 1
            time.sleep(max(0.0, start + i / rate_hz - time.monotonic()))
        return killed_ns

    def output(self) -> str:
        if self.process.poll() is None:
            return "(running)"
        return self.process.stdout.read()

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.process.stdout.close()
        self.node.destroy_node()
        self.ctx.try_shutdown()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_console_script_finalises_the_bag_on_sigint_and_sigterm(tmp_path, signum):
    bag = tmp_path / "bag"
    recorder = RecorderProcess(bag)
    try:
        recorder.publish(0.6)
        # every message reached the recorder (however late a loaded machine delivers them)
        sent = len(recorder.sent_ns) * len(RecorderProcess.TOPICS)
        assert wait_until(lambda: recorder.recorded_messages() >= sent, 15.0), recorder.output()
        recorder.process.send_signal(signum)
        assert recorder.process.wait(timeout=10) == 0, recorder.output()
        messages = read_bag(bag)
    finally:
        recorder.close()
    assert (bag / "metadata.yaml").exists()
    for topic, *_ in RecorderProcess.TOPICS:
        assert [header_stamp(m) for _, m in messages[topic]] == recorder.sent_ns


def test_sigkill_leaves_every_chunk_but_the_last_chunk_period(tmp_path):
    """The documented bound: a killed recorder loses < chunk_period_s + take_period_s (+ delay)."""
    bag = tmp_path / "bag"
    chunk_period_s, take_period_s = 0.1, 0.01
    recorder = RecorderProcess(
        bag, f"chunk_period_s:={chunk_period_s}", f"take_period_s:={take_period_s}"
    )
    try:
        killed_ns = recorder.publish(2.0, kill_after_s=1.5)
        recorder.process.wait(timeout=5)
        survived = read_truncated(bag / "bag.mcap")
    finally:
        recorder.close()
    assert recorder.process.returncode == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()
    sent_before_kill = [t for t in recorder.sent_ns if t < killed_ns]
    for topic, cls, _ in RecorderProcess.TOPICS:
        stamps = [header_stamp(deserialize_message(raw, cls)) for raw in survived[topic]]
        assert stamps == recorder.sent_ns[: len(stamps)], (
            topic
        )  # a prefix: nothing missing, nothing reordered
        lost_s = (killed_ns - stamps[-1]) * 1e-9
        # 0.1 s of margin for a loaded machine (two shared cores)
        assert lost_s < chunk_period_s + take_period_s + 0.1, (
            topic,
            lost_s,
            len(stamps),
            len(sent_before_kill),
        )
