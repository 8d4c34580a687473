"""A recorder held off the CPU mid-trial (SIGSTOP for 1 s, then SIGCONT) loses no robot sample.

Through the runner's graph (``trial_graph``: the node processes with the environment that
``stiffness_node.graph.graph_environment`` gives them) at ``graph_harness.RATE_HZ``, with normal
scheduling. The oracle is the observer
(``tests/recorder_stall.py``): every robot sample it received in the window must be in the bag
on each of the three robot topics, by its stamp on the exact grid. Where the transport cannot
hold a stall (the Fast DDS defaults: a 512-entry shared-memory port queue), the recorder says
exactly what it lost.
"""

from __future__ import annotations

import numpy as np
from graph_harness import JOINT_STATES, PERIOD_S, next_domain_id
from recorder_stall import MARGIN_S, ROBOT_TOPICS, stalled_trial, stock_profile
from zombie_ports import leave_zombie_ports

from iiwa_common import cdr
from stiffness_node import bag_io

HOLD_S = 1.0
#: The stall's subject is the recorder and the transport, measured with normal scheduling
#: (benchmarks/README.md). The 19-22 of 400 samples that runs lost in the hold at times were
#: ports killed processes had left, reopened with a 512-entry queue (the test below).
NORMAL_SCHEDULING = {
    name: {"realtime_priority": 0} for name in ("sim_bridge", "iiwa_ik", "perturbation")
}
#: the trial outlasts the bring-up, the 2 s before the stop, the hold and the catch-up
TRIAL_S = 12.0


def test_recorder_held_off_the_cpu_for_1s_loses_no_robot_sample(trial_graph):
    system = trial_graph(duration_s=TRIAL_S, node_overrides=NORMAL_SCHEDULING)
    loss = stalled_trial(system, HOLD_S)
    print(f"\nrecorder held {HOLD_S} s: {loss}")
    # the robot published in the window (the oracle is not empty; a loaded machine makes the
    # simulator skip periods, which were never published)
    assert loss.published >= 0.25 * (HOLD_S + 2 * MARGIN_S) / PERIOD_S, loss
    assert loss.missing == dict.fromkeys(ROBOT_TOPICS, 0), (
        f"robot samples published while the recorder was held are missing from the bag: "
        f"{loss.missing} of {loss.published}\n{system.logs()}"
    )
    assert loss.recorder_status["lost"] == "0", loss.recorder_status


def test_ports_that_killed_processes_left_do_not_shorten_the_recorders_queue(trial_graph):
    """Stock ports a killed process left on the graph's domain are removed before the graph
    starts: the recorder's port then has the queue of its profile, and a 1 s hold loses nothing
    (reopened as they were, such ports lost 18-21 of 400 samples per robot topic)."""
    domain_id = next_domain_id()
    zombies = leave_zombie_ports(domain_id, participants=6)
    system = trial_graph(duration_s=TRIAL_S, node_overrides=NORMAL_SCHEDULING, domain_id=domain_id)
    assert set(zombies) <= set(system.graph.removed_shm_files)
    loss = stalled_trial(system, HOLD_S)
    print(f"\nrecorder held {HOLD_S} s after {len(zombies)} left-over ports: {loss}")
    assert loss.published >= 0.25 * (HOLD_S + 2 * MARGIN_S) / PERIOD_S, loss
    assert loss.missing == dict.fromkeys(ROBOT_TOPICS, 0), (loss.missing, system.logs())


def test_recorder_reports_exactly_what_a_stock_transport_lost(trial_graph, tmp_path, monkeypatch):
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(stock_profile(tmp_path)))
    system = trial_graph(duration_s=TRIAL_S, node_overrides=NORMAL_SCHEDULING)
    loss = stalled_trial(system, HOLD_S)
    print(f"\nrecorder held {HOLD_S} s on the stock transport: {loss}")
    # precondition: that transport loses samples in such a stall (else nothing is checked here)
    assert all(n > 0 for n in loss.missing.values()), loss
    # the report: every robot sample between the bag's first and last one that the observer got
    # and the bag lacks is one the recorder counted as lost, and nothing else
    messages, *_ = bag_io._read_messages(
        system.bag_dir, ROBOT_TOPICS, recover=False, progress=None
    )
    published = np.unique(system.observer.joint_stream(JOINT_STATES)["stamp"])
    reported = final_losses(system.graph.processes["recorder"].log_path.read_text())
    for topic in ROBOT_TOPICS:
        recorded = np.array([cdr.stamp_ns_of_cdr(raw) for raw in messages[topic].raw])
        span = published[(published >= recorded.min()) & (published <= recorded.max())]
        absent = int(np.setdiff1d(span, recorded).size)
        assert reported.get(topic, 0) == absent, (topic, absent, reported)
    # and the status said so while the trial ran
    status = loss.recorder_status
    assert int(status["lost"]) >= sum(loss.missing.values()), status
    assert status["_level"] == "1", status  # WARN


def final_losses(recorder_log: str) -> dict[str, int]:
    """The losses per topic of the recorder's closing line ``bag ... closed: ...; lost ...``."""
    closing = [line for line in recorder_log.splitlines() if " closed: " in line]
    assert closing, f"the recorder did not close its bag:\n{recorder_log[-2000:]}"
    text = closing[-1].rsplit("; lost ", 1)[1]
    if text == "none":
        return {}
    return {topic: int(n) for topic, n in (item.rsplit(" ", 1) for item in text.split(", "))}
