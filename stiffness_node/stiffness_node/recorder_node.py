"""The ``recorder`` node: the experiment topics into a rosbag2 MCAP bag, in batches, none dropped.

Subscribes, with ``raw=True`` (the exact wire bytes, never deserialised), to the topics of
:data:`stiffness_node.recorder.EXPERIMENT_TOPICS` plus ``extra_topics``, relative names resolved
in the node's namespace (the bag has the full names); their types come from that table, so no
discovery wait is needed. Subscriptions are reliable keep-last ``qos_depth``
(1000) and volatile, except ``/sim_bridge/ground_truth``, which is transient local so that the
late-joining recorder still gets the latched message.

QoS adaptation, like rosbag2: when the number of publishers of a topic changes, the loop reads
their offered QoS (``get_publishers_info_by_topic``). If one offers best effort (or, for a
transient-local subscription, volatile), the request would not match it, so the
subscription is recreated with that policy downgraded (queued messages taken first) and a
warning says that this topic may lose messages. The offered profiles go into the bag's metadata.

Threads: one loop thread (:class:`~iiwa_common.cyclic_node.CyclicNode`) takes ALL queued
messages of every subscription every ``take_period_s`` (``direct_take.take_all``; no executor
wake-up per message), writes them in receive-time order within the batch with log time =
``received_timestamp`` (as ``ros2 bag record``), and closes the MCAP chunk at least every
``chunk_period_s`` (SIGKILL loses at most that, see :mod:`stiffness_node.recorder`). A batch that
fails is counted (key ``loop_errors``; WARN from then on, ERROR in the report after it) and the
loop goes on.

The executor serves only parameters and ``/recorder/status`` (diagnostic_msgs/DiagnosticArray,
1 Hz): key ``messages`` the messages written in all, key ``<topic>`` those of a topic, key
``<topic> publishers`` its matched publishers. Wait for the latter before publishing what must be
recorded: a publisher can see the recorder's subscription before the recorder has matched it, and
reliable volatile messages sent in between are lost.

Losses are reported, not guessed: every taken message's ``publication_sequence_number`` goes
through :class:`~stiffness_node.recorder.SequenceGaps`; what a publisher sent after it matched but
the recorder never got, and what a failed batch took but did not write, is key ``lost`` (all
topics) and ``<topic> lost`` of the status (WARN once any is lost), a warning in the log per batch
that showed a gap, and the closing line of the log. A recorder held off the CPU loses nothing
while the DDS transport holds what was sent meanwhile: in the runner's graph, the shared-memory
port queue and segments of the Fast DDS profile that every node process gets
(:func:`stiffness_node.graph.graph_environment`).

Stopping: SIGINT or SIGTERM (:func:`main`), or :meth:`RecorderNode.destroy_node` in-process,
takes what is still queued, then writes the summary and ``metadata.yaml`` (also after a failure
of the loop).
"""

from __future__ import annotations

import importlib
import sys
import time
from dataclasses import dataclass
from typing import Any

import rclpy.logging
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription

from iiwa_common import direct_take, ros_io
from iiwa_common.cyclic_node import CyclicNode, run_node
from iiwa_common.parameters import declare_config
from iiwa_common.shm_files import remove_unused_fastdds_files

from . import recorder
from .recorder import (
    BagWriter,
    Compression,
    RecorderConfig,
    RecorderError,
    SequenceGaps,
    TopicSpec,
)

NODE_NAME = "recorder"
STATUS_TOPIC = "recorder/status"  # relative: in the node's namespace
GRAPH_CHECK_PERIOD_S = 0.5  # how often publisher counts are compared (QoS adaptation)
_RELIABILITY = {
    recorder.Reliability.RELIABLE: ReliabilityPolicy.RELIABLE,
    recorder.Reliability.BEST_EFFORT: ReliabilityPolicy.BEST_EFFORT,
}
_DURABILITY = {
    recorder.Durability.VOLATILE: DurabilityPolicy.VOLATILE,
    recorder.Durability.TRANSIENT_LOCAL: DurabilityPolicy.TRANSIENT_LOCAL,
}


def message_class(msgtype: str) -> type:
    """Import the rclpy message class of ``pkg/msg/Name``."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


@dataclass
class _Recorded:
    """One recorded topic: its spec, current subscription and what it asked for."""

    spec: TopicSpec
    msg_type: type
    requested: recorder.RequestedQos
    subscription: Subscription
    publishers_seen: int = 0


class RecorderNode(CyclicNode):
    """Records the experiment topics into ``bag_path`` until destroyed; see the module notes.

    Constructed as a :class:`~iiwa_common.cyclic_node.CyclicNode`. Raises ``ValueError`` for
    invalid parameters (naming the parameter) and ``RecorderError`` if the bag cannot be created
    (e.g. ``output_path`` exists).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        config = declare_config(self, RecorderConfig)
        self._config = config
        self._writer = BagWriter(
            config.bag_path,
            chunk_period_s=config.chunk_period_s,
            compression=Compression(config.compression),
        )
        topics = config.resolved_topics(self.resolve_topic_name)  # recorded by their full names
        self._recorded = [
            self._subscribe(spec, recorder.RequestedQos.initial(spec)) for spec in topics
        ]
        self._diagnostics_pub = self.create_publisher(
            DiagnosticArray, STATUS_TOPIC, ros_io.DIAGNOSTICS_QOS
        )
        self.create_timer(1.0, self._publish_diagnostics)
        self._counts_snapshot: dict[str, int] = {spec.topic: 0 for spec in topics}
        self._gaps = SequenceGaps()
        self._lost_snapshot: dict[str, int] = {}
        self._matched_snapshot: dict[str, int] = {spec.topic: 0 for spec in topics}
        self._next_graph_check = 0.0  # monotonic [s]
        # an ordinary thread (no real-time scheduling); finalising a bag may take long
        self.start_loop(
            self._cycle,
            name="recorder loop",
            realtime_priority=None,
            error_pause_s=config.take_period_s,
            join_timeout_s=30.0,
        )
        self.get_logger().info(f"recording {len(topics)} topics into {config.bag_path}")
        self.log_start("bag_path", "take_period_s", "chunk_period_s", "compression", "qos_depth")

    @property
    def bag_path(self):
        """The bag directory being written."""
        return self._config.bag_path

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic (a copy, updated after every batch)."""
        return dict(self._counts_snapshot)

    @property
    def lost(self) -> dict[str, int]:
        """Messages lost per topic (publisher sequence gaps; a copy, updated after every batch)."""
        return dict(self._lost_snapshot)

    @property
    def matched_publishers(self) -> dict[str, int]:
        """Publishers matched per topic, as of the last graph check (every 0.5 s)."""
        return dict(self._matched_snapshot)

    def requested_qos(self, topic: str) -> recorder.RequestedQos:
        """Say what the subscription of ``topic`` asks for now (after any adaptation)."""
        return next(r.requested for r in self._recorded if r.spec.topic == topic)

    def stop(self) -> None:
        """Take what is queued, finalise the bag (summary, metadata.yaml), stop; idempotent."""
        self.stop_loop()

    # ------------------------------------------------------------------ subscriptions
    def _subscribe(self, spec: TopicSpec, requested: recorder.RequestedQos) -> _Recorded:
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self._config.qos_depth,
            reliability=_RELIABILITY[requested.reliability],
            durability=_DURABILITY[requested.durability],
        )
        msg_type = message_class(spec.msgtype)
        subscription = self.create_direct_subscription(msg_type, spec.topic, qos, raw=True)
        return _Recorded(spec, msg_type, requested, subscription)

    def _check_graph(self) -> None:
        """Adapt each subscription whose publisher count changed to what its publishers offer.

        Also note the matched publishers (a publisher that sees the recorder may not be matched on
        this side yet).
        """
        self._matched_snapshot = {
            r.spec.topic: r.subscription.get_publisher_count() for r in self._recorded
        }
        for i, recorded in enumerate(self._recorded):
            count = self.count_publishers(recorded.spec.topic)
            if count == recorded.publishers_seen:
                continue
            recorded.publishers_seen = count
            adapted = recorder.adapt_to_offers(
                recorded.requested, self._offers(recorded.spec.topic)
            )
            if adapted == recorded.requested:
                continue
            self.get_logger().warning(
                f"a publisher of {recorded.spec.topic} offers {adapted.reliability.value} / "
                f"{adapted.durability.value}: subscribing so (best effort may lose messages)"
            )
            self._write_batch([recorded])  # what the old subscription holds, before it goes
            self.destroy_subscription(recorded.subscription)
            self._recorded[i] = self._subscribe(recorded.spec, adapted)
            self._recorded[i].publishers_seen = count

    # ------------------------------------------------------------------ loop (own thread)
    def _cycle(self) -> None:
        """Write one batch, check the graph every ``GRAPH_CHECK_PERIOD_S``, close a due chunk."""
        started = time.monotonic()
        self._write_batch(self._recorded)
        if started >= self._next_graph_check:
            self._next_graph_check = started + GRAPH_CHECK_PERIOD_S
            self._check_graph()
        self._writer.maybe_close_chunk()
        self.wait_or_stop(max(0.0, started + self._config.take_period_s - time.monotonic()))

    def loop_end(self) -> None:
        """Take what arrived since the last batch, then finalise the bag."""
        try:
            if self.context.ok():
                self._write_batch(self._recorded)
        except Exception as err:  # noqa: BLE001 - the bag must be finalised anyway
            self.get_logger().error(f"recorder: final take failed: {type(err).__name__}: {err}")
        finally:
            self._writer.close()
            self._counts_snapshot = dict(self._writer.counts)
            self._lost_snapshot = dict(self._gaps.lost)
            counts = ", ".join(f"{topic} {n}" for topic, n in self._writer.counts.items())
            self.get_logger().info(
                f"bag {self._writer.path} closed: {sum(self._writer.counts.values())} messages "
                f"({counts or 'none'}); lost {self._lost_text()}"
            )

    def _write_batch(self, recorded: list[_Recorded]) -> None:
        batch: list[tuple[int, str, bytes]] = []
        lost_now: dict[str, int] = {}
        note_gap = self._gaps.note
        for r in recorded:
            topic = r.spec.topic
            for raw, info in direct_take.take_all(
                r.subscription, max_messages=self._config.qos_depth
            ):
                batch.append((info["received_timestamp"], topic, raw))
                skipped = note_gap(topic, info["publication_sequence_number"])
                if skipped:
                    lost_now[topic] = lost_now.get(topic, 0) + skipped
        if lost_now:
            self.get_logger().warning(
                "messages lost before they reached the recorder (publisher sequence gaps): "
                + ", ".join(f"{topic} {n}" for topic, n in lost_now.items())
                + f"; in all {self._lost_text()}"
            )
        if not batch:
            return
        batch.sort(key=lambda item: item[0])  # stable: per topic the order stays the arrival order
        writer = self._writer
        written = 0
        try:
            for received_ns, topic, raw in batch:
                if not writer.has_topic(topic):
                    self._add_topic(topic)
                writer.write(topic, raw, received_ns)
                written += 1
        finally:
            for _, topic, _ in batch[written:]:  # taken, never written: lost as well
                self._gaps.add(topic, 1)
            self._lost_snapshot = dict(self._gaps.lost)
            self._counts_snapshot = dict(writer.counts)

    def _add_topic(self, topic: str) -> None:
        spec = next(r.spec for r in self._recorded if r.spec.topic == topic)
        self._writer.add_topic(topic, spec.msgtype, self._offers(topic))

    def _offers(self, topic: str) -> list[Any]:
        """Find what the publishers of ``topic`` offer now (rosbags ``Qos`` profiles)."""
        infos = self.get_publishers_info_by_topic(topic)
        return [recorder.qos_from_profile(info.qos_profile) for info in infos]

    def _lost_text(self) -> str:
        lost = {topic: n for topic, n in self._gaps.lost.items() if n}
        return ", ".join(f"{topic} {n}" for topic, n in lost.items()) or "none"

    # ------------------------------------------------------------------ diagnostics (executor)
    def _publish_diagnostics(self) -> None:
        counts, matched, lost = self._counts_snapshot, self._matched_snapshot, self._lost_snapshot
        values: dict[str, Any] = {}
        for topic, count in counts.items():
            values[topic] = count
            values[f"{topic} publishers"] = matched.get(topic, 0)
            values[f"{topic} lost"] = lost.get(topic, 0)
        values["messages"] = sum(counts.values())
        values["lost"] = sum(lost.values())
        values["chunks_closed"] = self._writer.chunks_closed
        values["loop_errors"] = self.loop_errors
        # a failed batch may have lost messages; a sequence gap did
        level = "WARN" if self.loop_errors or values["lost"] else "OK"
        self.publish_status(
            self._diagnostics_pub,
            "recorder",
            "",
            level,
            f"recording into {self._config.bag_path}",
            values,
        )


def main(args=None) -> int:
    """Record until SIGINT / SIGTERM, then finalise the bag; return the exit code.

    1 on invalid parameters, an existing bag or a loop that died. Fast DDS shared-memory files
    that no process uses are removed first
    (:func:`iiwa_common.shm_files.remove_unused_fastdds_files`): the recorder's participant gets
    ports with the queue of its own profile, not those a killed process left behind.
    """
    # before its participant exists: a port of a killed process would be reopened as it is
    removed = remove_unused_fastdds_files()
    if removed:
        rclpy.logging.get_logger(NODE_NAME).info(
            f"removed {len(removed)} Fast DDS shared-memory files that no process used"
        )
    # SIGINT / SIGTERM stop the node, and so finalise the bag, before the context shuts down
    return run_node(
        RecorderNode, NODE_NAME, args, stop_on_signals=True, startup_errors=(RecorderError,)
    )


if __name__ == "__main__":
    sys.exit(main())
