"""Closed loop sim_bridge <-> iiwa_ik (+ perturbation) at FRI rates, separate processes (or one).

The graph is the experiment's (``stiffness_node.experiment.trial_node_specs``: console scripts, one
process per node, Fast DDS on loopback, a private ROS_DOMAIN_ID), without the recorder. The robot
publishes its state every period; the perturbation, clocked by the robot, answers each sample with
the target for the next one (stamped with that sample's time); the IK node (command_trigger
joint_state) answers each robot state once with the target of its time. So a command's header
stamp is the robot sample it answers, unless the perturbation's target for that sample was not in
yet (the IK node then answers with the previous target again: "held target").

This process takes every ``/iiwa/joint_command`` and ``/joint_states`` directly (raw CDR, deep
best-effort queues, batches every 20 ms, so the observer costs little) and measures, per command:

* the state it answers: the newest joint state the robot published (DDS source timestamp) before
  the command was published;
* end-to-end latency = DDS reception time of the command minus that state's stamp: from the
  robot's sample time to the command's arrival (the robot's publish, the hop to the IK node, its
  step, the hop back), all on the system clock;
* late = latency over one period: the command arrives after the robot's next cycle began;
* held target = the command carries an earlier sample's target (the perturbation was late);
* unanswered = robot samples (stamps of the period grid) that no command answered.

With ``--triggers target`` a command answers the target of its stamp, and the latency is from that
stamp.

CPU = user + system time of each process over the measurement window, in % of one core.
``--one-process`` also runs the three nodes in one interpreter on one executor (one GIL) to
compare.

Run::

    .venv/bin/python benchmarks/loop_bench.py [--duration 60] [--rates 500 1000] [--one-process]
        [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from bench_common import cpu_seconds, require_realtime_priority

ROOT = Path(__file__).resolve().parents[1]
WARM_UP_S = 3.0


ONE_PROCESS_NODES = {  # node name -> (module, class) of the nodes that one process hosts
    "sim_bridge": ("sim_bridge.bridge_node", "SimBridgeNode"),
    "iiwa_ik": ("iiwa_ik_node.ik_node", "IKNode"),
    "perturbation": ("stiffness_node.perturbation_node", "PerturbationNode"),
}


def run_one_process(parameter_file: str) -> None:
    """Child role ``--role one-process``: the three nodes in this one interpreter, one executor."""
    import importlib
    import signal

    import rclpy
    import yaml
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    parameters = yaml.safe_load(Path(parameter_file).read_text())
    from iiwa_common.realtime import GIL_SWITCH_INTERVAL_S

    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # as the nodes' mains
    rclpy.init()
    nodes = []
    for name, (module, cls) in ONE_PROCESS_NODES.items():
        values = parameters.get(name, {}).get("ros__parameters", {})
        node_class = getattr(importlib.import_module(module), cls)
        nodes.append(
            node_class(parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
        )
    executor = SingleThreadedExecutor()
    for node in nodes:
        executor.add_node(node)
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    try:
        executor.spin()
    except BaseException:  # noqa: BLE001 - SIGINT / shutdown: destroy the nodes below
        pass
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()


class SleepLoopFloor(threading.Thread):
    """A bare sleep loop at the graph's period in the observer, during the measurement.

    Its wake-ups more than one period late are stalls that no loop on this machine escapes (the
    VM's, the scheduler's): the floor of the late-command share, measured in the same window."""

    def __init__(self, period_ns: int, duration_s: float) -> None:
        super().__init__(name="sleep_loop_floor", daemon=True)
        self.period_ns, self.duration_s = period_ns, duration_s
        self.lateness_ns = np.zeros(0, dtype=np.int64)

    def run(self) -> None:
        from iiwa_common.realtime import LOOP_TIMER_SLACK_NS, set_thread_timer_slack

        set_thread_timer_slack(LOOP_TIMER_SLACK_NS)
        lateness = []
        start = time.monotonic_ns()
        for k in range(1, int(self.duration_s * 1e9 / self.period_ns)):
            deadline = start + k * self.period_ns
            time.sleep(max(0, deadline - time.monotonic_ns()) * 1e-9)
            lateness.append(time.monotonic_ns() - deadline)
        self.lateness_ns = np.asarray(lateness, dtype=np.int64)


def run_rate(
    rate_hz: float,
    duration_s: float,
    domain_id: int,
    trigger: str,
    one_process: bool = False,
    realtime_priority: int = 0,
) -> dict:
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import JointState

    from iiwa_common import cdr, direct_take, ros_io
    from stiffness_node.experiment import TrialOptions, trial_node_specs
    from stiffness_node.graph import ProcessGraph, graph_environment

    period_s = 1.0 / rate_hz
    work = Path(tempfile.mkdtemp(prefix=f"loop_bench_{int(rate_hz)}_"))
    # no recorder here: the perturbation starts without waiting for a subscription to its offsets
    options = TrialOptions(
        trial_dir=work / "unused",
        duration_s=duration_s + WARM_UP_S + 5.0,
        rate_hz=rate_hz,
        analysis=False,
        realtime_priority=realtime_priority,
        node_overrides={
            "perturbation": {"wait_for_subscribers": 0},
            "iiwa_ik": {"command_trigger": trigger},
        },
    )
    specs = [spec for spec in trial_node_specs(options) if spec.node_name != "recorder"]
    env = graph_environment(domain_id=domain_id)
    context = Context()
    rclpy.init(
        context=context, domain_id=domain_id, args=["--ros-args", "--disable-external-lib-logs"]
    )
    node = rclpy.create_node("loop_bench", context=context)
    commands, states = (
        node.create_subscription(
            JointState,
            topic,
            lambda m: None,
            ros_io.realtime_qos("best_effort", 10000),
            raw=True,
            callback_group=direct_take.DirectTakeCallbackGroup(),
        )
        for topic in ("/iiwa/joint_command", "/joint_states")
    )
    graph = ProcessGraph(specs, work, env)
    one = None
    try:
        if one_process:
            one = subprocess.Popen(
                [sys.executable, __file__, "--role", "one-process", str(graph.parameter_file)],
                env=env,
                stdout=(work / "one_process.log").open("wb"),
                stderr=subprocess.STDOUT,
            )
        else:
            for name in ("sim_bridge", "iiwa_ik", "perturbation"):
                graph.start(name)
        # wait until commands flow (the perturbation waits for the robot's pose, the IK node
        # compiles)
        deadline = time.monotonic() + 60.0
        while not direct_take.take_all(commands):
            if (
                time.monotonic() > deadline
                or graph.exited()
                or (one is not None and one.poll() is not None)
            ):
                raise RuntimeError(
                    f"no commands; exited: {graph.exited()}\n"
                    + "\n".join(p.log_tail(5) for p in graph.processes.values())
                )
            time.sleep(0.05)
        # the observer's DDS threads stamp the arrivals: they must not wait behind the graph
        require_realtime_priority(realtime_priority)
        time.sleep(WARM_UP_S)
        direct_take.take_all(commands)
        direct_take.take_all(states)
        pids = (
            {"one process": one.pid}
            if one is not None
            else {name: p.pid for name, p in graph.processes.items()}
        )
        pids["observer"] = os.getpid()
        floor = SleepLoopFloor(
            int(round(period_s * 1e9)), duration_s
        )  # SCHED_FIFO too if this process is
        floor.start()
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        wall0 = time.monotonic()
        command_rows, state_rows = (
            [],
            [],
        )  # (stamp, source timestamp, reception), (stamp, source timestamp)
        while time.monotonic() - wall0 < duration_s:
            time.sleep(0.02)
            command_rows += [
                (cdr.stamp_ns_of_cdr(raw), info["source_timestamp"], info["received_timestamp"])
                for raw, info in direct_take.take_all(commands)
            ]
            state_rows += [
                (cdr.stamp_ns_of_cdr(raw), info["source_timestamp"])
                for raw, info in direct_take.take_all(states)
            ]
        wall = time.monotonic() - wall0
        cpu = {name: 100.0 * (cpu_seconds(pid) - cpu0[name]) / wall for name, pid in pids.items()}
        floor.join()
        if graph.exited():
            raise RuntimeError(f"nodes exited during the run: {graph.exited()}")
    finally:
        graph.stop_all()
        if one is not None and one.poll() is None:
            one.send_signal(signal.SIGINT)
            try:
                one.wait(10)
            except subprocess.TimeoutExpired:
                one.kill()
        node.destroy_node()
        context.try_shutdown()
    stamp, sent, received = np.asarray(command_rows, dtype=np.int64).T
    if trigger == "joint_state":
        # the state a command answers: the newest one the robot published before the command was
        # sent
        state_stamp, state_sent = np.asarray(state_rows, dtype=np.int64).T
        order = np.argsort(state_sent)
        answered = np.searchsorted(state_sent[order], sent, side="right") - 1
        known = answered >= 0
        answered_stamp = state_stamp[order][answered[known]]
        latency_us = (received[known] - answered_stamp) / 1e3
        held_percent = float(100.0 * np.mean(stamp[known] < answered_stamp))
    else:  # a command answers the target of its stamp
        answered_stamp, latency_us, held_percent = stamp, (received - stamp) / 1e3, float("nan")
    answered_stamps = np.unique(answered_stamp)
    # one robot sample per period: samples of the grid that no command answered
    expected = int(round((answered_stamps[-1] - answered_stamps[0]) / (period_s * 1e9))) + 1
    return {
        "rate_hz": rate_hz,
        "trigger": trigger,
        "processes": "one" if one_process else "separate",
        "scheduling": f"FIFO {realtime_priority}" if realtime_priority else "normal",
        "duration_s": wall,
        "commands": int(latency_us.size),
        "late_percent": float(100.0 * np.mean(latency_us > period_s * 1e6)),
        "held_target_percent": held_percent,
        "unanswered_percent": float(100.0 * (1.0 - answered_stamps.size / expected)),
        "floor_late_percent": float(100.0 * np.mean(floor.lateness_ns > period_s * 1e9)),
        "floor_wake_p99_us": float(np.percentile(floor.lateness_ns, 99) / 1e3),
        "latency_median_us": float(np.median(latency_us)),
        "latency_p99_us": float(np.percentile(latency_us, 99)),
        "latency_max_us": float(latency_us.max()),
        "cpu_percent": cpu,
    }


def main() -> None:
    from iiwa_common.realtime import GIL_SWITCH_INTERVAL_S

    sys.setswitchinterval(
        GIL_SWITCH_INTERVAL_S
    )  # the floor thread shares this interpreter with the takes
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--duration", type=float, default=60.0, help="measured seconds per rate (default 60)"
    )
    parser.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    parser.add_argument(
        "--triggers",
        nargs="+",
        default=["joint_state"],
        choices=["joint_state", "target"],
        help="IK command_trigger (default joint_state, as the experiment; with target the latency "
        "is relative to the target's stamp, which the robot-clocked perturbation sets one "
        "period ahead)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="3 s at 500 Hz, joint_state only (smoke test)"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority of the three node processes and the observer (needs "
        "CAP_SYS_NICE; default 0: normal)",
    )
    parser.add_argument(
        "--one-process",
        action="store_true",
        help="also run the three nodes in one process (one executor, one GIL) for comparison",
    )
    parser.add_argument(
        "--role", choices=["bench", "one-process"], default="bench", help=argparse.SUPPRESS
    )
    parser.add_argument("parameter_file", nargs="?", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "one-process":
        run_one_process(args.parameter_file)
        return
    if args.quick:
        args.duration, args.rates, args.triggers = 3.0, [500.0], ["joint_state"]
    domain_id = int(os.environ.get("ROS_DOMAIN_ID", str(150 + os.getpid() % 80)))
    results = [
        run_rate(rate, args.duration, domain_id, trigger, realtime_priority=args.realtime_priority)
        for rate in args.rates
        for trigger in args.triggers
    ]
    if args.one_process:
        results += [
            run_rate(rate, args.duration, domain_id, args.triggers[0], one_process=True)
            for rate in args.rates
        ]
    targets = {500.0: (0.1, None), 1000.0: (1.0, 1000.0)}  # late % limit, p99 latency limit [us]
    print(
        f"\nclosed loop sim_bridge <-> iiwa_ik + perturbation, {args.duration:g} s per "
        f"configuration, scheduling {results[0]['scheduling']}"
    )
    print(
        f"{'rate':>6} {'trigger':>11} {'processes':>9} {'commands':>9} {'late %':>7} "
        f"{'held target %':>14} {'unanswered %':>13} {'median us':>10} {'p99 us':>8} "
        f"{'max us':>8}  CPU % of a core  target"
    )
    for r in results:
        cpu = r["cpu_percent"]
        late_limit, p99_limit = targets.get(r["rate_hz"], (None, None))
        verdict = []
        if late_limit is not None:
            verdict.append(
                f"late < {late_limit:g} %: {'pass' if r['late_percent'] < late_limit else 'FAIL'}"
            )
        if p99_limit is not None:
            verdict.append(
                f"p99 < {p99_limit:g} us: {'pass' if r['latency_p99_us'] < p99_limit else 'FAIL'}"
            )
        print(
            f"{r['rate_hz']:6.0f} {r['trigger']:>11} {r['processes']:>9} {r['commands']:9d} "
            f"{r['late_percent']:7.2f} {r['held_target_percent']:14.2f} "
            f"{r['unanswered_percent']:13.2f} {r['latency_median_us']:10.0f} "
            f"{r['latency_p99_us']:8.0f} {r['latency_max_us']:8.0f}  "
            f"{', '.join(f'{name} {value:.1f}' for name, value in cpu.items())} (total "
            f"{sum(cpu.values()):.1f} of 200)  {'; '.join(verdict)}"
        )
    print(
        "\nmachine floor, measured in the same windows (a bare sleep loop in the observer at the "
        "same period and scheduling): "
        + "; ".join(
            f"{r['rate_hz']:.0f} Hz {r['processes']}: {r['floor_late_percent']:.2f} % of its "
            f"wake-ups more than one period late, p99 {r['floor_wake_p99_us']:.0f} us"
            for r in results
        )
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    sys.path.insert(0, str(ROOT / "benchmarks"))
    main()
