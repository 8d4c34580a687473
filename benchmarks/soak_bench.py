"""Soak: the whole trial graph for minutes, a flood of invalid targets over its second half.

For each rate (default 500 Hz and 1 kHz) the runner's graph (``tests/graph_harness.py``: the
node processes as ``stiffness_node.experiment.run_trial`` starts them) runs for ``--minutes``;
over the second half a 1 kHz stream of invalid targets (``tests/garbage_flood.py``) goes to
``/teleop/ee_target`` beside the perturbation's valid one. Every 5 s each node process's resident
memory (VmRSS) and CPU time are sampled. At the end the graph is stopped (SIGINT: the recorder
finalises its bag) and the table says, per rate:

* unsafe: commands in the bag outside the joint limits, or a step from the previous command larger
  than the IK node's bound ``velocity_limit_scale * v_max * command_period_s``;
* stops: the robot's safety stops (``/iiwa/fri_state``);
* bag missing: robot samples the observer received that the bag lacks from the bag's first
  sample on, what the recorder reported lost, and the samples published before its subscription
  matched the robot's publisher (before the trial);
* per process: RSS growth from the first sample after bring-up to the last [MB], and CPU [%] over
  the first and the last minute.

Run: ``.venv/bin/python benchmarks/soak_bench.py [--minutes 10] [--rates 500 1000]
[--flood-hz 1000] [--realtime-priority 0]`` (0, the default: normal scheduling).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_PERIOD_S = 5.0
NODES = ("sim_bridge", "iiwa_ik", "perturbation", "recorder")


@dataclass
class ProcessSamples:
    """RSS [bytes] and CPU time [s] of one process, sampled at monotonic times [s]."""

    times_s: list[float] = field(default_factory=list)
    rss_b: list[int] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)

    def cpu_percent(self, first: bool, window_s: float = 60.0) -> float:
        """CPU [% of one core] over the first or the last ``window_s`` sampled."""
        t, cpu = np.asarray(self.times_s), np.asarray(self.cpu_s)
        if first:
            inside = t <= t[0] + window_s
        else:
            inside = t >= t[-1] - window_s
        span = t[inside][-1] - t[inside][0]
        return float(100.0 * (cpu[inside][-1] - cpu[inside][0]) / span) if span > 0 else 0.0


class Sampler(threading.Thread):
    """Samples the RSS and CPU time of the graph's node processes every ``SAMPLE_PERIOD_S``."""

    def __init__(self, pids: dict[str, int]) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.pids = pids
        self.samples = {name: ProcessSamples() for name in pids}
        self.stop = threading.Event()

    def run(self) -> None:
        from bench_common import cpu_seconds
        from garbage_flood import rss_bytes

        while not self.stop.is_set():
            now = time.monotonic()
            for name, pid in self.pids.items():
                samples = self.samples[name]
                samples.times_s.append(now)
                samples.rss_b.append(rss_bytes(pid))
                samples.cpu_s.append(cpu_seconds(pid))
            self.stop.wait(SAMPLE_PERIOD_S)


def unsafe_commands(bag: Path, parameters: dict) -> tuple[int, int, int]:
    """(commands in the bag, re-seeds, unsafe commands) of the IK node's stream.

    Unsafe: outside the joint limits, or a step larger than the IK node's bound
    ``velocity_limit_scale * v_max * command_period_s`` both from the previous command and, as a
    re-seed may start from the measured joints, from every joint state recorded in the 0.5 s
    before it.
    """
    from rosbags.highlevel import AnyReader

    from iiwa_common import cdr
    from iiwa_common.kinematics import IIWA14, JOINT_NAMES, dh_from_kuka
    from iiwa_ik_node.ik_core import IKConfig

    reader = cdr.JointStateCdrReader(JOINT_NAMES)
    q: dict[str, list] = {"/iiwa/joint_command": [], "/joint_states": []}
    log_ns: dict[str, list] = {topic: [] for topic in q}
    with AnyReader([bag]) as bag_reader:
        connections = [c for c in bag_reader.connections if c.topic in q]
        for connection, timestamp, raw in bag_reader.messages(connections=connections):
            q[connection.topic].append(dh_from_kuka(reader.positions(raw)))
            log_ns[connection.topic].append(timestamp)
    fields = IKConfig.__dataclass_fields__
    max_step = IKConfig(**{k: v for k, v in parameters.items() if k in fields}).max_step_rad
    commands, states = np.array(q["/iiwa/joint_command"]), np.array(q["/joint_states"])
    command_ns, state_ns = (
        np.array(log_ns["/iiwa/joint_command"]),
        np.array(log_ns["/joint_states"]),
    )
    outside = ~np.all((commands >= IIWA14.q_min) & (commands <= IIWA14.q_max), axis=1)
    over = np.zeros(len(commands), dtype=bool)
    over[1:] = np.any(np.abs(np.diff(commands, axis=0)) > max_step * (1 + 1e-9), axis=1)
    reseeds = 0
    for i in np.flatnonzero(over):
        recent = (state_ns <= command_ns[i]) & (state_ns >= command_ns[i] - int(0.5e9))
        if np.any(np.all(np.abs(states[recent] - commands[i]) <= max_step * (1 + 1e-9), axis=1)):
            over[i] = False  # a re-seed: one bounded step from where the robot was
            reseeds += 1
    return len(commands), reseeds, int(np.count_nonzero(outside | over))


def missing_robot_samples(bag: Path, published: np.ndarray) -> tuple[int, int]:
    """Robot samples (``/joint_states`` stamps the observer received) the bag lacks: those from
    the bag's first sample on, and those before it (published before the recorder's subscription
    matched the robot's publisher, seconds before the trial: not a loss of the recorder)."""
    from iiwa_common import cdr
    from stiffness_node import bag_io

    messages, *_ = bag_io._read_messages(bag, ["/joint_states"], recover=False, progress=None)
    recorded = np.array([cdr.stamp_ns_of_cdr(raw) for raw in messages["/joint_states"].raw])
    lacking = np.setdiff1d(published, recorded)
    before_first = int(np.count_nonzero(lacking < recorded.min()))
    return lacking.size - before_first, before_first


def soak(
    rate_hz: float, minutes: float, flood_hz: float, work: Path, realtime_priority: int = 0
) -> dict:
    """One soak at ``rate_hz``; the row of the table."""
    from garbage_flood import GarbageFlood
    from graph_harness import JOINT_STATES, TrialGraph, next_domain_id

    from stiffness_node.experiment import RECORDER_STATUS_TOPIC

    duration_s = minutes * 60.0
    # the perturbation outlasts the soak: the trial never ends under it
    with TrialGraph(
        work,
        next_domain_id(),
        duration_s=duration_s + 60.0,
        rate_hz=rate_hz,
        realtime_priority=realtime_priority,
    ) as system:
        system.bring_up()
        obs = system.observer
        pids = {name: system.graph.processes[name].pid for name in NODES}
        sampler = Sampler(pids)
        sampler.start()
        started = time.monotonic()
        time.sleep(duration_s / 2)
        flood = GarbageFlood(obs.node, flood_hz, duration_s / 2)
        flood.start()
        while flood.is_alive():
            system.check_alive()
            flood.join(timeout=1.0)
        elapsed_s = time.monotonic() - started
        sampler.stop.set()
        sampler.join()
        fri = system.fri()
        recorder_status = obs.latest(RECORDER_STATUS_TOPIC)
        published = np.unique(obs.joint_stream(JOINT_STATES)["stamp"])
        ik_parameters = next(s.parameters for s in system.graph.specs if s.node_name == "iiwa_ik")
        codes = system.close()
    commands, reseeds, unsafe = unsafe_commands(system.bag_dir, ik_parameters)
    sim_log = (system.graph.log_dir / "sim_bridge.log").read_text(errors="replace")
    for line in sim_log.splitlines():
        if "safety stop" in line:
            print(f"{rate_hz:g} Hz: {line}", flush=True)
    samples = sampler.samples
    missing = missing_robot_samples(system.bag_dir, published)
    return {
        "rate_hz": rate_hz,
        "minutes": elapsed_s / 60.0,
        "flood_sent": flood.sent,
        "commands": commands,
        "reseeds": reseeds,
        "unsafe": unsafe,
        "stops": int(fri.get("safety_stops", "-1")),
        "stop_reason": fri.get("last_stop_reason", ""),
        "missing": missing[0],
        "before_match": missing[1],
        "reported_lost": recorder_status.get("lost", "?"),
        "exit_codes": codes,
        "rss_growth_mb": {n: (s.rss_b[-1] - s.rss_b[0]) / 2**20 for n, s in samples.items()},
        "cpu_first": {n: s.cpu_percent(first=True) for n, s in samples.items()},
        "cpu_last": {n: s.cpu_percent(first=False) for n, s in samples.items()},
    }


def main(argv: list[str] | None = None) -> int:
    """Print the soak table; 0 if every soak ran (whatever it found)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    parser.add_argument("--flood-hz", type=float, default=1000.0)
    parser.add_argument(
        "--realtime-priority", type=int, default=0, help="of the robot, IK and perturbation"
    )
    args = parser.parse_args(argv)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # before rclpy is imported
    sys.path.insert(0, str(ROOT / "tests"))
    sys.path.insert(0, str(ROOT / "benchmarks"))
    rows = []
    with tempfile.TemporaryDirectory(prefix="soak_") as tmp:
        for rate_hz in args.rates:
            row = soak(
                rate_hz,
                args.minutes,
                args.flood_hz,
                Path(tmp) / f"soak{rate_hz:g}",
                args.realtime_priority,
            )
            print(f"{rate_hz:g} Hz: {row}", flush=True)
            rows.append(row)
    header = (
        "| rate | minutes | flood sent | commands | re-seeds | unsafe | stops (last reason) "
        "| bag missing (reported lost; before the match) "
        "| RSS growth MB " + " / ".join(NODES) + " | CPU % first -> last minute |"
    )
    print("\n" + header)
    print("|" + "|".join(" --- " for _ in range(header.count("|") - 1)) + "|")
    for r in rows:
        rss = " / ".join(f"{r['rss_growth_mb'][n]:+.1f}" for n in NODES)
        cpu = ", ".join(f"{n} {r['cpu_first'][n]:.0f} -> {r['cpu_last'][n]:.0f}" for n in NODES)
        print(
            f"| {r['rate_hz']:g} Hz | {r['minutes']:.1f} | {r['flood_sent']} | {r['commands']} "
            f"| {r['reseeds']} | {r['unsafe']} | {r['stops']} ({r['stop_reason'] or '-'}) "
            f"| {r['missing']} ({r['reported_lost']}; {r['before_match']}) | {rss} "
            f"| {cpu} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
