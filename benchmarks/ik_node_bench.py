"""Latency, drop rate and CPU of the iiwa_ik node at 500 Hz and 1 kHz, beside a bare echo node.

Processes (each its own GIL):

* this process: publishes ``/teleop/ee_target`` (a 2 cm circle at 0.5 Hz around a home pose) at
  the rate under test from a clock-paced thread, publishes ``/joint_states`` (a perfect robot: the
  last command received) at the same rate, and takes the commands of both nodes directly
  (``direct_take.take_all``, deep best-effort queues);
* the IK node (``python -m iiwa_ik_node.ik_node``, default parameters);
* an echo node (``--role echo``): subscribes to the targets, copies the stamp into a JointState,
  publishes it on ``/bench/echo``. ``--echo callback`` (default) is the bare rclpy way, a
  subscription callback on a SingleThreadedExecutor; ``--echo loop`` uses the IK node's
  mechanism (a thread blocked in an rcl wait set, direct takes) so the difference is the IK work
  alone.

Latency = DDS reception timestamp of the first command carrying a target's stamp minus that stamp
(both system clock, ns). Drop rate = share of the targets of a window with no command. CPU = user +
system time of each process over the window, in % of one core.

Run::

    .venv/bin/python benchmarks/ik_node_bench.py [--duration 10] [--rates 500 1000] [--echo loop]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from bench_common import bench_env, cpu_seconds

ECHO_TOPIC = "/bench/echo"


# --------------------------------------------------------------------------------------- echo role
def run_echo(mode: str) -> None:
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from iiwa_common import direct_take, ros_io

    rclpy.init()
    node = rclpy.create_node("bench_echo")
    pub = node.create_publisher(JointState, ECHO_TOPIC, ros_io.REALTIME_QOS)
    names = [f"iiwa_joint_{i + 1}" for i in range(7)]
    zeros = np.zeros(7)

    def echo(msg) -> None:
        out = JointState(name=names, position=list(zeros))
        out.header.stamp = msg.header.stamp
        pub.publish(out)

    stop = threading.Event()
    if mode == "callback":
        node.create_subscription(PoseStamped, "/teleop/ee_target", echo, ros_io.REALTIME_QOS)
    else:
        sub = node.create_subscription(
            PoseStamped,
            "/teleop/ee_target",
            echo,
            ros_io.REALTIME_QOS,
            callback_group=direct_take.DirectTakeCallbackGroup(),
        )

        def loop() -> None:  # the IK node's mechanism: block in a wait set, take directly
            waiter = direct_take.SubscriptionWaiter(sub, node.context)
            while not stop.is_set():
                taken = direct_take.take_newest(sub)
                if taken is not None:
                    echo(taken[0])
                else:
                    waiter.wait(0.001)

        threading.Thread(target=loop, daemon=True).start()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stop.set()
        time.sleep(0.01)
        node.destroy_node()
        rclpy.try_shutdown()


# ------------------------------------------------------------------------------------- driver role
class Driver:
    """Target/joint-state publisher and command receiver, in the benchmark's own process."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import JointState

        from iiwa_common import direct_take, ros_io
        from iiwa_common.kinematics import JOINT_NAMES, forward_kinematics, kuka_from_dh

        self.ros_io, self.direct_take = ros_io, direct_take
        self.JointState = JointState
        self.PoseStamped = PoseStamped
        self.names = JOINT_NAMES
        rclpy.init()
        self.rclpy = rclpy
        self.node = rclpy.create_node("bench_driver")
        self.q_home = np.array([0.1, 0.5, -0.1, -1.2, 0.1, 0.8, 0.2])
        self.T_home = forward_kinematics(self.q_home)
        self.q_robot_kuka = kuka_from_dh(self.q_home)
        self.target_pub = self.node.create_publisher(
            PoseStamped, "/teleop/ee_target", ros_io.REALTIME_QOS
        )
        self.joint_pub = self.node.create_publisher(
            JointState, "/joint_states", ros_io.REALTIME_QOS
        )
        deep = ros_io.realtime_qos("best_effort", 1000)
        direct = direct_take.DirectTakeCallbackGroup()
        self.command_sub = self.node.create_subscription(
            JointState, "/iiwa/joint_command", lambda m: None, deep, callback_group=direct
        )
        self.echo_sub = self.node.create_subscription(
            JointState, ECHO_TOPIC, lambda m: None, deep, callback_group=direct
        )
        self.diag_sub = self.node.create_subscription(
            DiagnosticArray,
            "/iiwa_ik/diagnostics",
            lambda m: None,
            ros_io.DIAGNOSTICS_QOS,
            callback_group=direct,
        )
        self.received = {"ik": {}, "echo": {}}  # stamp -> first reception time [ns]
        self.solve_medians: list[float] = []
        self._stop = threading.Event()
        self._receiver = threading.Thread(target=self._receive, daemon=True)
        self._receiver.start()

    def _receive(self) -> None:
        ros_io, direct_take = self.ros_io, self.direct_take
        while not self._stop.is_set():
            time.sleep(0.002)
            for key, sub in (("ik", self.command_sub), ("echo", self.echo_sub)):
                seen = self.received[key]
                for msg, info in direct_take.take_all(sub):
                    stamp = ros_io.stamp_to_ns(msg.header.stamp)
                    if stamp not in seen:
                        seen[stamp] = info["received_timestamp"]
                    if key == "ik":
                        self.q_robot_kuka = np.asarray(msg.position)
            for msg, _ in direct_take.take_all(self.diag_sub):
                values = {kv.key: kv.value for kv in msg.status[0].values}
                if "solve_time_median_s" in values:
                    self.solve_medians.append(float(values["solve_time_median_s"]))

    def wait_for_matching(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (
                self.target_pub.get_subscription_count() >= 2
                and self.node.count_publishers("/iiwa/joint_command") >= 1
                and self.node.count_publishers(ECHO_TOPIC) >= 1
            ):
                return True
            time.sleep(0.05)
        return False

    def publish(self, rate_hz: float, duration_s: float) -> list[int]:
        """Publish targets and joint states at ``rate_hz`` for ``duration_s``; the stamps."""
        ros_io = self.ros_io
        period_s = 1.0 / rate_hz
        stamps = []
        start = time.perf_counter()
        k = 0
        while True:
            next_time = start + k * period_s
            now = time.perf_counter()
            if next_time - now > 0:
                time.sleep(next_time - now)
            if time.perf_counter() - start >= duration_s:
                return stamps
            stamp = time.time_ns()
            phase = 2 * np.pi * 0.5 * (stamp * 1e-9)
            T = self.T_home.copy()
            T[1, 3] += 0.02 * np.cos(phase)
            T[2, 3] += 0.02 * np.sin(phase)
            self.target_pub.publish(ros_io.pose_stamped(T, "iiwa_link_0", stamp))
            self.joint_pub.publish(ros_io.joint_state(self.names, self.q_robot_kuka, stamp))
            stamps.append(stamp)
            k += 1

    def close(self) -> None:
        self._stop.set()
        self._receiver.join()
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def summarize(stamps: list[int], received: dict[int, int]) -> dict[str, float]:
    latencies = np.array([received[s] - s for s in stamps if s in received]) * 1e-3  # us
    return {
        "latency_median_us": float(np.median(latencies)) if latencies.size else float("nan"),
        "latency_p99_us": float(np.percentile(latencies, 99)) if latencies.size else float("nan"),
        "drop_percent": 100.0 * (1.0 - latencies.size / len(stamps)),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=["driver", "echo"], default="driver")
    parser.add_argument("--echo", choices=["callback", "loop"], default="callback")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per rate")
    parser.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument(
        "--ik-param",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="parameter override of the IK node, e.g. method:=nr (repeatable)",
    )
    args = parser.parse_args()
    if args.role == "echo":
        run_echo(args.echo)
        return 0

    env = bench_env()
    os.environ.update(env)  # this process imports rclpy too
    children = {
        "ik": subprocess.Popen(
            [
                sys.executable,
                "-m",
                "iiwa_ik_node.ik_node",
                "--ros-args",
                *[arg for p in args.ik_param for arg in ("-p", p)],
            ],
            env=env,
        ),
        "echo": subprocess.Popen(
            [sys.executable, __file__, "--role", "echo", "--echo", args.echo], env=env
        ),
    }
    driver = Driver()
    results = []
    try:
        if not driver.wait_for_matching(20.0):
            print("nodes did not match within 20 s", file=sys.stderr)
            return 1
        driver.publish(500.0, 1.0)  # warm-up: first solves, discovery settles
        time.sleep(0.2)
        for rate in args.rates:
            for seen in driver.received.values():
                seen.clear()
            driver.solve_medians.clear()
            cpu0 = {name: cpu_seconds(p.pid) for name, p in children.items()} | {
                "driver": cpu_seconds(os.getpid())
            }
            t0 = time.monotonic()
            stamps = driver.publish(rate, args.duration)
            time.sleep(0.1)  # let the last commands arrive
            elapsed = time.monotonic() - t0
            cpu1 = {name: cpu_seconds(p.pid) for name, p in children.items()} | {
                "driver": cpu_seconds(os.getpid())
            }
            row = {
                "rate_hz": rate,
                "targets": len(stamps),
                "achieved_hz": len(stamps) / args.duration,
            }
            for key in ("ik", "echo"):
                row.update(
                    {
                        f"{key}_{name}": value
                        for name, value in summarize(stamps, driver.received[key]).items()
                    }
                )
            row.update(
                {
                    f"cpu_{name}_percent": 100.0 * (cpu1[name] - cpu0[name]) / elapsed
                    for name in cpu0
                }
            )
            row["ik_solve_median_us"] = (
                float(np.median(driver.solve_medians)) * 1e6
                if driver.solve_medians
                else float("nan")
            )
            results.append(row)
    finally:
        driver.close()
        for process in children.values():
            process.send_signal(2)  # SIGINT: the nodes shut down cleanly
        for process in children.values():
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()

    print(
        f"\necho node: {args.echo}; IK parameters {args.ik_param or 'default'}; "
        f"{args.duration:.0f} s per rate; latency = target stamp -> command received\n"
    )
    print(
        "| rate Hz | targets | node | latency median us | p99 us | dropped % | CPU % of a core |"
    )
    print("|---|---|---|---|---|---|---|")
    for row in results:
        for key, name in (("ik", "iiwa_ik"), ("echo", f"echo ({args.echo})")):
            print(
                f"| {row['rate_hz']:.0f} | {row['targets']} | {name} | "
                f"{row[f'{key}_latency_median_us']:.0f} | {row[f'{key}_latency_p99_us']:.0f} | "
                f"{row[f'{key}_drop_percent']:.2f} | {row[f'cpu_{key}_percent']:.0f} |"
            )
        print(
            f"| {row['rate_hz']:.0f} | | driver (publisher + receiver) | | | | "
            f"{row['cpu_driver_percent']:.0f} |"
        )
    for row in results:
        added = row["ik_latency_median_us"] - row["echo_latency_median_us"]
        print(
            f"\n{row['rate_hz']:.0f} Hz: added median latency of iiwa_ik over echo {added:.0f} "
            f"us; iiwa_ik median solve time {row['ik_solve_median_us']:.0f} us"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
