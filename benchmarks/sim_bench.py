"""Speed of the simulator core; period jitter and CPU of the sim_bridge node at 500 Hz and 1 kHz.

1. Core (no ROS): ``SimCore.step`` (robot + FRI session + hand) on a command stream, stiff and
   compliant servo: simulated seconds per wall second.
2. Node: ``python -m sim_bridge.bridge_node`` in a subprocess at each period. This process is the
   commanding client and the subscriber: a clock-paced thread publishes ``/iiwa/joint_command`` at
   the node's rate (a 0.5 Hz, 0.05 rad sinusoid on joint 1 around the measured start; after a stall
   it goes on from the current sample, no burst), and the main
   thread takes ``/joint_states`` directly from a deep reliable queue. Measured:

   * arrival period error: ``|interval between DDS reception timestamps - period|`` of consecutive
     samples (stamps one period apart) at this subscriber;
   * the node's own loop: ``|interval between wake-ups - period|``, wake-up latency after the
     deadline and cycle time (take + step + publish), from ``/sim_bridge/diagnostics`` (1 s
     windows: the p50 is the median of the windows, the p99 the worst window's, the max the max);
   * CPU of the node process: (user + system time) / wall time over the window (``/proc``), and
     of its loop thread alone (``loop_cpu_share`` of the diagnostics: median of the windows; the
     rest is the DDS threads and the executor);
   * lost samples (stamp gaps) and safety stops (there must be none).

Run: ``.venv/bin/python benchmarks/sim_bench.py [--quick] [--duration 10] [--rates 500 1000]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time

import numpy as np
from bench_common import bench_env, cpu_seconds, require_realtime_priority

WARM_UP_S = 3.0  # after the first sample: commanding starts, the first windows settle
QUICK_WARM_UP_S = 1.0
#: the client's step bound, of joint 1's velocity limit over one period (its sine needs 0.1)
CLIENT_STEP_SCALE = 0.3


def percentiles_ms(samples_ns: np.ndarray) -> str:
    if samples_ns.size == 0:
        return "- / - / -"
    p50, p99 = np.percentile(samples_ns, [50, 99])
    return f"{p50 * 1e-6:.3f} / {p99 * 1e-6:.3f} / {samples_ns.max() * 1e-6:.3f}"


# ------------------------------------------------------------------------------------------ core
def bench_core(n_steps: int) -> list[tuple[str, float, float]]:
    """(case, us per step, simulated s per wall s) of SimCore.step with a command every period."""
    from sim_bridge.sim_core import SimConfig, SimCore

    rows = []
    for name, overrides in (
        ("stiff servo", {}),
        ("compliant servo (500 Nm/rad)", {"joint_stiffness_nm_per_rad": 500.0}),
    ):
        for period_s in (0.002, 0.001):
            core = SimCore(SimConfig(period_s=period_s, **overrides))
            sample = None
            for _ in range(20):  # through MONITORING to COMMANDING_WAIT; compiles the kernels
                sample = core.step(None)
            q0 = sample.q_measured.copy()
            t = np.arange(n_steps) * period_s
            commands = q0 + 0.05 * np.sin(2 * np.pi * 0.5 * t)[:, None] * np.eye(7)[0]
            started = time.perf_counter()
            for command in commands:
                core.step(command)
            wall = time.perf_counter() - started
            assert core.fri.commanding, core.fri.last_stop_reason
            rows.append(
                (f"{name}, {period_s * 1e3:g} ms", wall / n_steps * 1e6, n_steps * period_s / wall)
            )
    return rows


# ------------------------------------------------------------------------------------------ node
def bench_node(
    rate_hz: float,
    duration_s: float,
    spin_wait_s: float | None = None,
    realtime_priority: int = 0,
    warm_up_s: float = WARM_UP_S,
) -> dict[str, str | float]:
    """One run of the node at ``rate_hz``; ``spin_wait_s`` None: the node's default."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    from iiwa_common import direct_take, ros_io
    from iiwa_common.kinematics import IIWA14, JOINT_NAMES

    period_s = 1.0 / rate_hz
    period_ns = int(round(period_s * 1e9))
    parameters = {"period_s": period_s, "realtime_priority": realtime_priority}
    if spin_wait_s is not None:
        parameters["spin_wait_s"] = spin_wait_s
    arguments = [
        argument for name, value in parameters.items() for argument in ("-p", f"{name}:={value}")
    ]
    node = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.bridge_node", "--ros-args", *arguments], env=bench_env()
    )
    context = rclpy.Context()
    rclpy.init(context=context)
    client = rclpy.create_node("sim_bench_client", context=context)
    direct = direct_take.DirectTakeCallbackGroup()
    joint_sub = client.create_subscription(
        JointState, "/joint_states", lambda m: None, ros_io.RECORDER_QOS, callback_group=direct
    )
    diagnostics_sub = client.create_subscription(
        DiagnosticArray,
        "/sim_bridge/diagnostics",
        lambda m: None,
        ros_io.RECORDER_QOS,
        callback_group=direct,
    )
    fri_sub = client.create_subscription(
        DiagnosticArray,
        "/iiwa/fri_state",
        lambda m: None,
        ros_io.RECORDER_QOS,
        callback_group=direct,
    )
    command_pub = client.create_publisher(JointState, "/iiwa/joint_command", ros_io.REALTIME_QOS)
    # the client's DDS threads stamp the arrivals: they must not wait behind other work
    require_realtime_priority(realtime_priority)
    stop = threading.Event()
    try:
        deadline = time.monotonic() + 30.0
        first = None
        while first is None:
            if time.monotonic() > deadline or node.poll() is not None:
                raise RuntimeError("the sim_bridge node did not publish /joint_states")
            taken = direct_take.take_all(joint_sub)
            first = taken[-1][0] if taken else None
            time.sleep(0.01)
        q0 = np.array(first.position)
        # each command moves joint 1 at most this far from the last one [rad]: a command that a
        # stall delayed and the next one may reach the robot within one period, and even three
        # stay below its velocity limit
        max_step = CLIENT_STEP_SCALE * IIWA14.v_max[0] * period_s

        def publish_commands() -> None:
            started = time.monotonic()
            k = 0
            q = q0.copy()
            while not stop.is_set():
                # after a stall of this process, go on from the current sample (one bounded step)
                k = max(k + 1, int((time.monotonic() - started) / period_s))
                t = k * period_s
                time.sleep(max(0.0, started + t - time.monotonic()))
                target = q0[0] + 0.05 * np.sin(2 * np.pi * 0.5 * t)
                q[0] += np.clip(target - q[0], -max_step, max_step)
                command_pub.publish(ros_io.joint_state(JOINT_NAMES, q, 0))

        publisher = threading.Thread(target=publish_commands, daemon=True)
        publisher.start()
        time.sleep(warm_up_s)
        for sub in (joint_sub, diagnostics_sub):
            direct_take.take_all(sub)
        cpu_start, wall_start = cpu_seconds(node.pid), time.monotonic()
        stamps, arrivals, diagnostics = [], [], []
        while time.monotonic() - wall_start < duration_s:
            time.sleep(0.01)
            for msg, info in direct_take.take_all(joint_sub):
                stamps.append(ros_io.stamp_to_ns(msg.header.stamp))
                arrivals.append(info["received_timestamp"])
            diagnostics.extend(
                {kv.key: kv.value for kv in msg.status[0].values}
                for msg, _ in direct_take.take_all(diagnostics_sub)
            )
        cpu = (cpu_seconds(node.pid) - cpu_start) / (time.monotonic() - wall_start)
        fri_states = [
            {kv.key: kv.value for kv in msg.status[0].values}
            for msg, _ in direct_take.take_all(fri_sub)
        ]
    finally:
        stop.set()
        node.terminate()
        try:
            node.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            node.kill()
        client.destroy_node()
        context.try_shutdown()
    stamps_a, arrivals_a = np.array(stamps), np.array(arrivals)
    consecutive = np.diff(stamps_a) == period_ns
    arrival_error = np.abs(np.diff(arrivals_a)[consecutive] - period_ns)
    expected = duration_s * rate_hz
    lost = int(np.sum(np.diff(stamps_a) // period_ns - 1)) if len(stamps_a) > 1 else 0

    def node_stat(name: str) -> str:
        windows = [d for d in diagnostics if f"{name}_p99_s" in d]
        if not windows:
            return "- / - / -"
        p50 = np.median([float(d[f"{name}_p50_s"]) for d in windows])
        p99 = max(float(d[f"{name}_p99_s"]) for d in windows)
        peak = max(float(d[f"{name}_max_s"]) for d in windows)
        return f"{p50 * 1e3:.3f} / {p99 * 1e3:.3f} / {peak * 1e3:.3f}"

    loop_cpu = [float(d["loop_cpu_share"]) for d in diagnostics if "loop_cpu_share" in d]
    intervals = sum(int(d.get("intervals", 0)) for d in diagnostics)
    over_budget = sum(int(d.get("period_error_over_budget", 0)) for d in diagnostics)
    last = fri_states[-1] if fri_states else {}
    return {
        "rate": f"{rate_hz:g} Hz",
        "received": f"{len(stamps)} / {expected:.0f}",
        "lost": lost,
        "arrival": percentiles_ms(arrival_error),
        "loop": node_stat("period_error"),
        "wake": node_stat("wake_latency"),
        "cycle": node_stat("cycle_time"),
        "cpu": f"{100 * cpu:.1f} %",
        "loop_cpu": f"{100 * np.median(loop_cpu):.1f} %" if loop_cpu else "-",
        "over_budget_percent": 100.0 * over_budget / intervals if intervals else float("nan"),
        "cpu_percent": 100 * cpu,
        "fri": f"{last.get('session_state', '?')}, stops {last.get('safety_stops', '?')}"
        + (
            f" ({last['last_stop_reason']}"
            + (f": {last['last_stop_detail']}" if last.get("last_stop_detail") else "")
            + ")"
            if last.get("last_stop_reason")
            else ""
        ),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="short smoke run (about 15 s)")
    parser.add_argument(
        "--duration", type=float, default=None, help="node measurement window per rate [s]"
    )
    parser.add_argument(
        "--rates", type=float, nargs="+", default=[500.0, 1000.0], help="node rates [Hz]"
    )
    parser.add_argument(
        "--spin-wait",
        type=float,
        default=None,
        help="the node's spin_wait_s parameter [s] (default: the node's default)",
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        help="the node's realtime_priority parameter (SCHED_FIFO of its process, CPU wake-up "
        "latency request; the client process SCHED_FIFO too; 0: off)",
    )
    parser.add_argument("--core-steps", type=int, default=None, help="steps of the core benchmark")
    args = parser.parse_args(argv)
    from iiwa_common.realtime import GIL_SWITCH_INTERVAL_S

    sys.setswitchinterval(
        GIL_SWITCH_INTERVAL_S
    )  # the command thread must not wait 5 ms behind the takes
    os.environ.update(
        bench_env()
    )  # this process and the node: same domain, discovery on this machine
    duration = args.duration if args.duration is not None else (2.0 if args.quick else 10.0)
    core_steps = (
        args.core_steps if args.core_steps is not None else (2000 if args.quick else 20000)
    )

    print(f"## Simulator core (robot + FRI + hand, no ROS), {core_steps} steps\n")
    print("| case | us / step | simulated s / wall s |\n|---|---|---|")
    for case, us, speed in bench_core(core_steps):
        print(f"| {case} | {us:.1f} | {speed:.0f} |")
    from sim_bridge.sim_core import SimConfig

    spin_wait_s = SimConfig.spin_wait_s if args.spin_wait is None else args.spin_wait
    print(
        f"\n## sim_bridge node, {duration:g} s per rate, spin_wait_s = {spin_wait_s:g}, "
        f"realtime_priority = {args.realtime_priority}\n"
    )
    print(
        "Period errors in ms as p50 / p99 / max (the node's: p50 the median of its 1 s windows, "
        "p99 the worst window's); over 0.2 ms = share of all the node's loop periods whose error "
        "exceeds 0.2 ms (p99 < 0.2 ms if < 1 %); CPU in % of one core (loop thread, whole node "
        "process).\n"
    )
    print(
        "| rate | received / expected | lost | arrival period error | loop period error "
        "| loop periods over 0.2 ms | wake latency | cycle time | loop thread CPU | node CPU "
        "| FRI at the end |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|"
    )
    rows = []
    for rate in args.rates:
        row = bench_node(
            rate,
            duration,
            spin_wait_s,
            args.realtime_priority,
            QUICK_WARM_UP_S if args.quick else WARM_UP_S,
        )
        rows.append((rate, row))
        print(
            f"| {row['rate']} | {row['received']} | {row['lost']} | {row['arrival']} | "
            f"{row['loop']} | {row['over_budget_percent']:.2f} % | {row['wake']} | {row['cycle']} "
            f"| {row['loop_cpu']} | {row['cpu']} | {row['fri']} |",
            flush=True,
        )
    for rate, row in rows:
        if rate == 1000.0:
            jitter_met = row["over_budget_percent"] < 1.0
            print(
                "\nTargets at 1 kHz: p99 loop period error < 0.2 ms: "
                f"{'met' if jitter_met else 'NOT met'} ({row['over_budget_percent']:.2f} % of "
                "periods over 0.2 ms); node CPU < 30 %: "
                f"{'met' if row['cpu_percent'] < 30.0 else 'NOT met'} ({row['cpu_percent']:.1f} %)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
