"""A flood of invalid targets on /teleop/ee_target, and the resident memory of a process.

Shared by ``tests/system/test_system_faults.py`` and ``benchmarks/soak_bench.py``.
"""

from __future__ import annotations

import math
import re
import threading
import time
from pathlib import Path

from geometry_msgs.msg import PoseStamped
from graph_harness import TARGETS

from iiwa_common import ros_io

NOMINAL_POSITION = (0.62, 0.0, 0.46)
DOWN = (1.0, 0.0, 0.0, 0.0)  # x, y, z, w: the tool pointing down (the sim's start pose)
#: (name, position, quaternion, frame_id, stamp offset [s], the IK's counter of its rejection)
GARBAGE = [
    ("nan_position", (math.nan, 0.0, 0.46), DOWN, "iiwa_link_0", 0.0, "non_finite"),
    ("inf_position", (0.62, -math.inf, 0.46), DOWN, "iiwa_link_0", 0.0, "non_finite"),
    (
        "nan_quaternion",
        NOMINAL_POSITION,
        (math.nan, 0.0, 0.0, 1.0),
        "iiwa_link_0",
        0.0,
        "non_finite",
    ),
    ("huge_position", (1e6, 0.0, 0.46), DOWN, "iiwa_link_0", 0.0, "out_of_workspace"),
    (
        "max_float_position",
        (1.7e308, 1.7e308, 1.7e308),
        DOWN,
        "iiwa_link_0",
        0.0,
        "out_of_workspace",
    ),
    (
        "zero_quaternion",
        NOMINAL_POSITION,
        (0.0, 0.0, 0.0, 0.0),
        "iiwa_link_0",
        0.0,
        "bad_quaternion",
    ),
    (
        "tiny_quaternion",
        NOMINAL_POSITION,
        (1e-9, 0.0, 0.0, 1e-9),
        "iiwa_link_0",
        0.0,
        "bad_quaternion",
    ),
    ("wrong_frame", NOMINAL_POSITION, DOWN, "world", 0.0, "wrong_frame"),
    ("empty_frame", NOMINAL_POSITION, DOWN, "", 0.0, "wrong_frame"),
    ("future_stamp", NOMINAL_POSITION, DOWN, "iiwa_link_0", 10.0, "future_stamp"),
]


class GarbageFlood(threading.Thread):
    """Publishes the GARBAGE poses in turn on /teleop/ee_target at ``rate_hz`` for ``duration_s``.

    Paced on the monotonic clock (a late tick publishes at once: the count is kept). Reliable
    keep-last 10, the QoS of the perturbation's valid stream: every garbage sample is delivered
    to the IK's queue.
    """

    def __init__(self, node, rate_hz: float, duration_s: float) -> None:
        super().__init__(name="garbage-flood", daemon=True)
        self.publisher = node.create_publisher(
            PoseStamped, TARGETS, ros_io.realtime_qos("reliable", 10)
        )
        self.period_ns = int(round(1e9 / rate_hz))
        self.count = int(round(rate_hz * duration_s))
        self.sent = 0
        self.started_ns = self.ended_ns = 0
        self.messages = []
        for _, position, quaternion, frame_id, future_s, _ in GARBAGE:
            msg = PoseStamped()
            msg.header.frame_id = frame_id
            p, o = msg.pose.position, msg.pose.orientation
            p.x, p.y, p.z = position
            o.x, o.y, o.z, o.w = quaternion
            self.messages.append((msg, int(future_s * 1e9)))

    def run(self) -> None:
        messages, n = self.messages, len(self.messages)
        self.started_ns = time.time_ns()
        start = time.monotonic_ns()
        for k in range(self.count):
            delay_ns = start + k * self.period_ns - time.monotonic_ns()
            if delay_ns > 0:
                time.sleep(delay_ns * 1e-9)
            msg, future_ns = messages[k % n]
            sec, nanosec = divmod(time.time_ns() + future_ns, 1_000_000_000)
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
            self.publisher.publish(msg)
            self.sent += 1
        self.ended_ns = time.time_ns()


def rss_bytes(pid: int) -> int:
    """Resident set size of a process (VmRSS of /proc/<pid>/status) [bytes]."""
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"^VmRSS:\s+(\d+) kB", text, re.MULTILINE).group(1)) * 1024
