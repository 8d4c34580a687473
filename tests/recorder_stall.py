"""A recorder held off the CPU mid-trial (SIGSTOP, then SIGCONT): which robot samples the bag lost.

Shared by ``tests/system/test_recorder_stall.py`` and ``benchmarks/recorder_stall_bench.py``. The
oracle of what the robot published is the graph's observer (its own deep reliable queues, never
stopped): every ``/joint_states`` stamp it received in the window. The sim bridge publishes
``/joint_states``, ``/iiwa/ee_pose`` and ``/iiwa/ee_wrench`` of one sample with the same stamp, on
the exact grid ``t0 + k * period``, so each of those stamps must be in the bag on all three topics.
"""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from graph_harness import JOINT_STATES, WAIT_TIMEOUT_S, TrialGraph

from iiwa_common import cdr
from stiffness_node import bag_io
from stiffness_node.experiment import PERTURBATION_DIAGNOSTICS_TOPIC, RECORDER_STATUS_TOPIC

#: the robot's streams, all stamped with the sample time
ROBOT_TOPICS = (JOINT_STATES, "/iiwa/ee_pose", "/iiwa/ee_wrench")
#: the window checked: from this long before the stop to this long after the continue [s]
MARGIN_S = 0.5
#: time the recorder gets after SIGCONT to catch up before the graph is stopped [s]
CATCH_UP_S = 2.0

#: the stock shared-memory transport of Fast DDS 2.x (512-entry port queue, 512 KiB segment,
#: 1 s health check), to be given as the caller's own profile: the runner then adds not the graph's
STOCK_SHM_PROFILE = """<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>stock_shm</transport_id>
        <type>SHM</type>
        <segment_size>524288</segment_size>
        <port_queue_capacity>512</port_queue_capacity>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="stock" is_default_profile="true">
      <rtps>
        <userTransports><transport_id>stock_shm</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def stock_profile(folder: Path) -> Path:
    """Write :data:`STOCK_SHM_PROFILE` into ``folder`` and return its path."""
    path = Path(folder) / "stock_shm.xml"
    path.write_text(STOCK_SHM_PROFILE)
    return path


@dataclass(frozen=True)
class StallLoss:
    """What one hold lost: robot samples published in the window, missing ones per topic."""

    hold_s: float
    published: int  #: robot samples the observer received in the window (each on 3 topics)
    missing: dict[str, int]  #: per robot topic: window samples absent from the bag
    grid_gaps: int  #: samples of the exact grid the observer did not get either (sim skips)
    recorder_status: dict[str, str]  #: the recorder's last /recorder/status values

    @property
    def lost(self) -> int:
        """Robot messages missing from the bag, all three topics."""
        return sum(self.missing.values())


def hold_recorder(system: TrialGraph, hold_s: float, at_elapsed_s: float = 2.0) -> float:
    """SIGSTOP the recorder ``at_elapsed_s`` into the perturbation for ``hold_s``; the stop time.

    Returns the system time [ns] of the SIGSTOP.
    """
    obs = system.observer
    system.wait_for(
        lambda: (
            float(obs.latest(PERTURBATION_DIAGNOSTICS_TOPIC).get("elapsed_s", "0")) >= at_elapsed_s
        ),
        f"{at_elapsed_s} s into the perturbation",
        at_elapsed_s + WAIT_TIMEOUT_S,
    )
    process = system.graph.processes["recorder"].process
    t_stop = time.time_ns()
    process.send_signal(signal.SIGSTOP)
    try:
        time.sleep(hold_s)
    finally:
        process.send_signal(signal.SIGCONT)
    return t_stop


def stalled_trial(system: TrialGraph, hold_s: float) -> StallLoss:
    """Hold the recorder of a running trial, let it catch up, close the graph, read the bag."""
    t_stop = hold_recorder(system, hold_s)
    since = t_stop - int(MARGIN_S * 1e9)
    until = t_stop + int((hold_s + MARGIN_S) * 1e9)
    system.wait_for(
        lambda: system.observer.joint_stream(JOINT_STATES, until).get("stamp").size > 0,
        "the robot publishes past the window",
    )
    time.sleep(CATCH_UP_S)
    status = system.observer.latest(RECORDER_STATUS_TOPIC)
    system.check_alive()
    codes = system.close()
    assert codes.get("recorder") == 0, f"recorder exit {codes}\n{system.logs()}"
    published = np.unique(system.observer.joint_stream(JOINT_STATES, since, until)["stamp"])
    messages, *_ = bag_io._read_messages(
        system.bag_dir, ROBOT_TOPICS, recover=False, progress=None
    )
    missing = {}
    for topic in ROBOT_TOPICS:
        raws = messages[topic].raw if topic in messages else []
        recorded = np.array([cdr.stamp_ns_of_cdr(raw) for raw in raws], dtype=np.int64)
        missing[topic] = int(np.setdiff1d(published, recorded).size)
    period_ns = round(system.options.period_s * 1e9)
    steps = np.diff(published) // period_ns
    return StallLoss(hold_s, int(published.size), missing, int(np.sum(steps - 1)), status)
