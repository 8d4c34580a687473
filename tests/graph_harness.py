"""The experiment's graph for the system tests: node processes, an observer, waits, a clean close.

:class:`TrialGraph` brings the trial's nodes up as separate processes the way
``stiffness_node.experiment.run_trial`` does (``trial_node_specs`` into a
``stiffness_node.graph.ProcessGraph``: recorder, sim_bridge, iiwa_ik; wait until the recorder
records, the robot is ready for commands and the IK node reports; then the perturbation) on a
ROS_DOMAIN_ID of its own (:func:`next_domain_id`), and waits until the trial is mid-perturbation.

:class:`Observer` is the test's node on that domain (private Context): it takes the robot's
streams directly from deep reliable queues (``direct_take.take_all``) in a collector thread; its
executor serves only the Trigger client. Every wait has a timeout and fails with the tails of
the nodes' logs; ``close`` stops every node (SIGINT first, so that the recorder finalises) and
the observer, also after a failure. The ``trial_graph`` fixture of ``conftest.py`` hands these
out and closes them.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from iiwa_common import direct_take, ros_io
from iiwa_common.kinematics import JOINT_NAMES
from stiffness_node.experiment import (
    FRI_STATE_TOPIC,
    IK_DIAGNOSTICS_TOPIC,
    PERTURBATION_DIAGNOSTICS_TOPIC,
    READY_STATES,
    RECORDER_STATUS_TOPIC,
    TrialOptions,
    trial_node_specs,
)
from stiffness_node.graph import ProcessGraph, graph_environment

#: The system tests' FRI rate. Their subject is the graph's behaviour (safety, recovery, what the
#: bag holds), which is the same at every FRI rate; 200 Hz leaves the graph's five processes room
#: on two shared, loaded cores. Timing at 500 Hz and 1 kHz is measured in benchmarks/.
RATE_HZ = 200.0
PERIOD_S = 1.0 / RATE_HZ
#: The robot, IK and perturbation processes run SCHED_FIFO at this priority, as a lab runs them
#: (README, "Real-time scheduling"): on shared, loaded cores a normal process may wait hundreds of
#: milliseconds for a CPU, and a robot's command stream with it. Where the machine refuses
#: SCHED_FIFO, the nodes log why and run with normal scheduling.
REALTIME_PRIORITY = 10
JOINT_STATES = "/joint_states"
COMMANDS = "/iiwa/joint_command"
OFFSETS = "/perturbation/offset"
TARGETS = "/teleop/ee_target"
START_SERVICE = "/iiwa/start_commanding"
#: frame_id of the commands a test injects (told apart from the IK's)
INJECTED_FRAME = "fault_injection"
#: Short trial timeline: the perturbation starts 0.5 s after the nominal pose, fades in over 0.5 s.
SHORT_TIMELINE = {"start_delay_s": 0.5, "fade_s": 0.5}
#: perturbation elapsed time (incl. the pre-roll) after which the trial is "mid-trial"
MID_TRIAL_S = 1.2
START_TIMEOUT_S = 30.0
WAIT_TIMEOUT_S = 10.0

_domain_offsets = itertools.count()


def domain_for(offset: int) -> int:
    """A ROS_DOMAIN_ID for graph ``offset`` of this process, 100..232.

    Distinct per offset here, and away from the 20..99 that conftest gives other test processes.
    """
    return 100 + (os.getpid() * 4 + offset) % 133


def next_domain_id() -> int:
    """A ROS_DOMAIN_ID that no earlier graph of this process used (:func:`domain_for`)."""
    return domain_for(next(_domain_offsets))


def diagnostic_values(msg: DiagnosticArray) -> dict[str, str]:
    """Key-values of the first status, plus its ``_message`` and ``_level``."""
    status = msg.status[0]
    values = {kv.key: kv.value for kv in status.values}
    values["_message"] = status.message
    values["_level"] = str(status.level[0] if isinstance(status.level, bytes) else status.level)
    return values


def wait_until(
    condition: Callable[[], bool],
    what: str,
    timeout_s: float,
    check: Callable[[], None] = lambda: None,
    details: Callable[[], str] = lambda: "",
) -> None:
    """Poll ``condition`` every 5 ms; ``check`` between polls may fail first.

    Raises
    ------
    AssertionError
        After ``timeout_s`` without the condition, naming ``what``, followed by ``details()``.
    """
    deadline = time.monotonic() + timeout_s
    while not condition():
        check()
        assert time.monotonic() < deadline, (
            f"timed out after {timeout_s:g} s waiting until {what}\n{details()}"
        )
        time.sleep(0.005)


# ------------------------------------------------------------------------------------ observer
class Observer:
    """The test's node on the graph's domain.

    Deep reliable queues are taken in batches by a collector thread (every 500 Hz stream without
    an executor wake-up per message); a Trigger client and an injection publisher on
    /iiwa/joint_command; an executor thread serves only the client.

    Records are kept as arrays: joint streams ``(stamp_ns, source_ns, received_ns, q (7,),
    frame_id, sequence)`` (times on the system clock, like the stamps), status topics
    ``(stamp_ns, values)`` (the sim stamps /iiwa/fri_state with the period's sample time, the
    other nodes with their clock at publishing).
    """

    JOINT_TOPICS = (JOINT_STATES, COMMANDS)
    STATUS_TOPICS = (
        FRI_STATE_TOPIC,
        IK_DIAGNOSTICS_TOPIC,
        RECORDER_STATUS_TOPIC,
        PERTURBATION_DIAGNOSTICS_TOPIC,
    )

    def __init__(self, domain_id: int, node_name: str = "fault_test_observer") -> None:
        self.context = Context()
        rclpy.init(
            context=self.context,
            domain_id=domain_id,
            args=["--ros-args", "--disable-external-lib-logs"],
        )
        self.node = rclpy.create_node(node_name, context=self.context)
        direct = direct_take.DirectTakeCallbackGroup()

        def subscribe(kind: type, topic: str) -> Any:
            return self.node.create_subscription(
                kind, topic, lambda msg: None, ros_io.RECORDER_QOS, callback_group=direct
            )

        self.subs = {topic: subscribe(JointState, topic) for topic in self.JOINT_TOPICS}
        self.subs.update(
            {topic: subscribe(DiagnosticArray, topic) for topic in self.STATUS_TOPICS}
        )
        self.subs[OFFSETS] = subscribe(Vector3Stamped, OFFSETS)
        self.joints: dict[str, list[tuple]] = {topic: [] for topic in self.JOINT_TOPICS}
        self.status: dict[str, list[tuple[int, dict[str, str]]]] = {
            topic: [] for topic in self.STATUS_TOPICS
        }
        self.offset_stamps: list[int] = []
        self.lock = threading.Lock()
        self.injector = self.node.create_publisher(
            JointState, COMMANDS, ros_io.RELIABLE_REALTIME_QOS
        )
        self.start_client = self.node.create_client(Trigger, START_SERVICE)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._threads = [
            threading.Thread(target=self._spin, name="observer-executor", daemon=True),
            threading.Thread(target=self._collect, name="observer-collector", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - the context shut down under the spin
                return

    def _collect(self) -> None:
        while self.context.ok():
            try:
                self.take()
            except Exception:  # noqa: BLE001 - destroyed under the take at shutdown
                if self.context.ok():
                    raise
                return
            time.sleep(0.005)  # 5 ms batches: 2-3 messages per stream, queues 1000 deep

    def take(self) -> None:
        """Move everything queued into the records."""
        batches = {topic: direct_take.take_all(sub) for topic, sub in self.subs.items()}
        now_ns = time.time_ns()
        with self.lock:
            for topic in self.JOINT_TOPICS:
                self.joints[topic].extend(
                    (
                        ros_io.stamp_to_ns(msg.header.stamp),
                        info["source_timestamp"],
                        info["received_timestamp"],
                        np.array(msg.position),
                        msg.header.frame_id,
                        info["publication_sequence_number"],
                    )
                    for msg, info in batches[topic]
                )
            for topic in self.STATUS_TOPICS:
                self.status[topic].extend(
                    (ros_io.stamp_to_ns(msg.header.stamp) or now_ns, diagnostic_values(msg))
                    for msg, _ in batches[topic]
                    if msg.status
                )
            self.offset_stamps.extend(
                ros_io.stamp_to_ns(msg.header.stamp) for msg, _ in batches[OFFSETS]
            )

    # ---------------------------------------------------------------- queries
    def latest(self, topic: str) -> dict[str, str]:
        """The newest values of a status topic (empty before the first)."""
        with self.lock:
            return dict(self.status[topic][-1][1]) if self.status[topic] else {}

    def history(self, topic: str, since_ns: int = 0) -> list[tuple[int, dict[str, str]]]:
        """``(stamp_ns, values)`` of a status topic stamped at or after ``since_ns``."""
        with self.lock:
            return [(t, v) for t, v in self.status[topic] if t >= since_ns]

    def joint_stream(
        self,
        topic: str,
        since_ns: int = 0,
        until_ns: int | None = None,
        *,
        by: str = "stamp",
        injected: bool = False,
    ) -> dict[str, np.ndarray]:
        """Arrays of a joint stream in ``[since_ns, until_ns)``.

        ``by`` 'stamp' or 'source' time selects the window; the injected commands only with
        ``injected=True``.
        """
        column = {"stamp": 0, "source": 1}[by]
        with self.lock:
            rows = [
                r
                for r in self.joints[topic]
                if r[column] >= since_ns
                and (until_ns is None or r[column] < until_ns)
                and (r[4] == INJECTED_FRAME) == injected
            ]
        return {
            "stamp": np.array([r[0] for r in rows], dtype=np.int64),
            "source": np.array([r[1] for r in rows], dtype=np.int64),
            "received": np.array([r[2] for r in rows], dtype=np.int64),
            "sequence": np.array([r[5] or 0 for r in rows], dtype=np.int64),
            "q": np.array([r[3] for r in rows]).reshape(-1, 7),
        }

    def measured_now(self) -> np.ndarray:
        """The newest measured joints (KUKA convention)."""
        with self.lock:
            return self.joints[JOINT_STATES][-1][3].copy()

    def inject(self, q_kuka: np.ndarray) -> None:
        """Publish one command on /iiwa/joint_command, framed INJECTED_FRAME."""
        self.injector.publish(
            ros_io.joint_state(JOINT_NAMES, q_kuka, time.time_ns(), INJECTED_FRAME)
        )

    def start_commanding(self, timeout_s: float = WAIT_TIMEOUT_S) -> Trigger.Response:
        """Call /iiwa/start_commanding and wait for its response."""
        assert self.start_client.wait_for_service(timeout_sec=timeout_s), (
            f"{START_SERVICE} not available"
        )
        future = self.start_client.call_async(Trigger.Request())
        wait_until(future.done, f"{START_SERVICE} responds", timeout_s)
        return future.result()

    def close(self) -> None:
        """Shut the private context down and join the threads."""
        self.context.try_shutdown()
        for thread in self._threads:
            thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.node.destroy_node()


# ----------------------------------------------------------------------------------- the graph
class TrialGraph:
    """The trial's node processes and the observer; waits that fail with the nodes' log tails.

    The trial's bag goes to ``work_dir/trial``, the node logs and parameters to
    ``work_dir/graph``. A context manager: leaving it closes the graph.
    """

    def __init__(
        self,
        work_dir: Path,
        domain_id: int,
        duration_s: float,
        node_overrides: Mapping[str, Mapping[str, Any]] | None = None,
        rate_hz: float = RATE_HZ,
        realtime_priority: int = REALTIME_PRIORITY,
    ) -> None:
        overrides: dict[str, dict[str, Any]] = {"perturbation": dict(SHORT_TIMELINE)}
        for name, values in (node_overrides or {}).items():
            overrides.setdefault(name, {}).update(values)
        self.options = TrialOptions(
            trial_dir=work_dir / "trial",
            duration_s=duration_s,
            rate_hz=rate_hz,
            domain_id=domain_id,
            realtime_priority=realtime_priority,
            node_overrides=overrides,
        )
        self.graph = ProcessGraph(
            trial_node_specs(self.options),
            work_dir / "graph",
            graph_environment(domain_id=domain_id),
        )
        self.observer = Observer(domain_id)
        self.expected_exits: set[str] = set()
        self.bring_up_s = float("nan")
        self.exit_codes: dict[str, int] | None = None

    @property
    def bag_dir(self) -> Path:
        return Path(self.options.trial_dir)

    def logs(self, lines: int = 15) -> str:
        """The last ``lines`` of every node's log, with its pid and exit code."""
        return "\n".join(
            f"--- {name} (pid {p.pid}, exit {p.returncode()}):\n{p.log_tail(lines)}"
            for name, p in self.graph.processes.items()
        )

    def check_alive(self) -> None:
        """Fail if a node exited that the test did not mean to stop (``expected_exits``)."""
        died = {n: c for n, c in self.graph.exited().items() if n not in self.expected_exits}
        assert not died, f"nodes exited unexpectedly: {died}\n{self.logs()}"

    def wait_for(
        self, condition: Callable[[], bool], what: str, timeout_s: float = WAIT_TIMEOUT_S
    ) -> None:
        """Wait until ``condition`` while every node lives; fail with the log tails."""
        wait_until(condition, what, timeout_s, self.check_alive, self.logs)

    def fri(self) -> dict[str, str]:
        """The newest FRI state of the robot."""
        return self.observer.latest(FRI_STATE_TOPIC)

    def bring_up(self, mid_trial_s: float = MID_TRIAL_S) -> None:
        """As experiment.run_trial: recorder, sim_bridge, iiwa_ik; wait until ready; perturbation.

        Then wait until the robot is commanded and the perturbation is ``mid_trial_s`` in; the
        robot must not have stopped.
        """
        obs = self.observer
        started = time.monotonic()
        for name in ("recorder", "sim_bridge", "iiwa_ik"):
            self.graph.start(name)
        self.wait_for(
            lambda: int(obs.latest(RECORDER_STATUS_TOPIC).get("/iiwa/ee_pose", "0")) > 0,
            "the recorder records the robot",
            START_TIMEOUT_S,
        )
        self.wait_for(
            lambda: self.fri().get("session_state") in READY_STATES,
            "the robot is ready for commands",
            START_TIMEOUT_S,
        )
        self.wait_for(
            lambda: bool(obs.latest(IK_DIAGNOSTICS_TOPIC)), "the IK node reports", START_TIMEOUT_S
        )
        # the observer's deep queues must be matched before anything is counted
        self.wait_for(
            lambda: (
                all(obs.subs[t].get_publisher_count() >= 1 for t in (JOINT_STATES, COMMANDS))
                and obs.injector.get_subscription_count() >= 2
            ),
            "the observer is matched",
        )
        self.graph.start("perturbation")
        self.wait_for(
            lambda: self.fri().get("session_state") == "COMMANDING_ACTIVE",
            "the robot is commanded",
            START_TIMEOUT_S,
        )
        self.wait_for(
            lambda: (
                obs.latest(PERTURBATION_DIAGNOSTICS_TOPIC).get("phase") == "perturbing"
                and float(obs.latest(PERTURBATION_DIAGNOSTICS_TOPIC)["elapsed_s"]) >= mid_trial_s
            ),
            "the perturbation is mid-trial",
        )
        self.bring_up_s = time.monotonic() - started
        assert_no_spurious_stop(self, 0, "before the fault")
        fri = self.fri()
        assert fri["safety_stops"] == "0" and fri["session_state"] == "COMMANDING_ACTIVE", (
            f"the trial stopped before any fault: {fri}\n{self.fri_transitions()}\n{self.logs()}"
        )

    def fri_transitions(self) -> str:
        """The FRI session's changes of state / stop reason so far, one per line (relative)."""
        history = self.observer.history(FRI_STATE_TOPIC)
        lines, previous = [], None
        for t, v in history:
            key = (v["session_state"], v["last_stop_reason"], v["safety_stops"])
            if key != previous:
                lines.append(f"{(t - history[0][0]) * 1e-9:8.3f} s {key}")
                previous = key
        return "\n".join(lines)

    def close(self) -> dict[str, int]:
        """Stop every node (reverse start order) and the observer; the nodes' exit codes.

        Closing again returns the same codes.
        """
        if self.exit_codes is None:
            try:
                self.exit_codes = self.graph.stop_all(grace_s=3.0)
            finally:
                self.observer.close()
        return self.exit_codes

    def __enter__(self) -> TrialGraph:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def assert_no_spurious_stop(
    graph: TrialGraph, expected_stops: int, when: str, fri: dict[str, str] | None = None
) -> None:
    """No safety stop beyond the ``expected_stops`` the test caused.

    ``fri``: the FRI state taken while the graph ran; default: the newest.
    """
    fri = graph.fri() if fri is None else fri
    assert int(fri.get("safety_stops", "0")) <= expected_stops, (
        f"a safety stop the test did not cause ({when}): {fri.get('last_stop_reason')} "
        f"({fri.get('last_stop_detail', '')}); "
        f"FRI transitions:\n{graph.fri_transitions()}"
    )
