"""Fault survival of the whole graph (issue 7, "Faults, each a test"), separate processes.

Each test brings the trial's graph up with the ``trial_graph`` fixture (``graph_harness``: the
node processes as ``experiment.run_trial`` starts them, on a ROS_DOMAIN_ID of their own, and an
observer node), waits until the trial is mid-perturbation, injects one fault and checks what the
robot, the IK node and the bag do:

1. a safety stop of the sim bridge (a jump command injected on /iiwa/joint_command): reported, the
   robot holds, the IK node does not run away; a restart through /iiwa/start_commanding follows
   again without a jump;
2. the IK node SIGKILLed and started again: command timeout, re-seed from /joint_states, no jump;
3. the recorder SIGKILLed: the truncated bag is still analysable; how much was lost (a recorder
   held off the CPU: ``test_recorder_stall.py``);
4. the target stream flooded with garbage at 5 times the robot's rate for 5 s: no unsafe
   command, valid targets still served with bounded latency, rejections counted, no memory growth
   of the IK process.

Node logs go to ``tmp_path/graph0/graph/logs``; assertion messages carry their tails. Measured
numbers are printed (``pytest -s`` or ``-rP``).
"""

from __future__ import annotations

import signal
import time
from typing import NamedTuple

import numpy as np
from garbage_flood import GARBAGE, GarbageFlood, rss_bytes
from graph_harness import (
    COMMANDS,
    JOINT_STATES,
    PERIOD_S,
    RATE_HZ,
    START_TIMEOUT_S,
    WAIT_TIMEOUT_S,
    TrialGraph,
    assert_no_spurious_stop,
)

from iiwa_common.kinematics import IIWA14
from iiwa_ik_node.ik_core import IKConfig
from sim_bridge.sim_core import SimConfig
from stiffness_node import analysis, bag_io
from stiffness_node.experiment import (
    FRI_STATE_TOPIC,
    IK_DIAGNOSTICS_TOPIC,
    PERTURBATION_DIAGNOSTICS_TOPIC,
)
from stiffness_node.perturbation import DEFAULT_CUTOFF_HZ
from stiffness_node.recorder import RecorderConfig

SIM = SimConfig()  # the sim's defaults, as the trial runs it (only period_s and seed are set)
START_TOLERANCE_RAD = SIM.start_tolerance_rad
COMMAND_TIMEOUT_S = SIM.command_timeout_periods * PERIOD_S
#: |q(k+1) - q(k)| of a joint may not exceed its velocity limit times the time between the samples.
V_MAX = IIWA14.v_max
#: Round-off and stamp jitter allowance of the per-sample velocity checks (relative).
VELOCITY_SLACK = 1e-6
#: a robot that follows reaches each command within this time of its publication
FOLLOW_LAG_S = 0.1


# ------------------------------------------------------------------------------------------ checks
def velocity_violations(
    stream: dict[str, np.ndarray], time_key: str = "stamp", min_dt_s: float = 0.0
) -> tuple[float, int]:
    """Largest |dq| / (v_max dt) over consecutive samples, and the index of the worst sample.

    ``dt`` is of the ``time_key`` times, at least ``min_dt_s``.
    """
    q, t = stream["q"], stream[time_key]
    if len(q) < 2:
        return 0.0, -1
    dt = np.maximum(np.diff(t) * 1e-9, min_dt_s)
    assert np.all(dt > 0), f"{time_key} times do not increase"
    ratio = np.max(np.abs(np.diff(q, axis=0)) / (V_MAX * dt[:, None]), axis=1)
    worst = int(np.argmax(ratio))
    return float(ratio[worst]), worst


def measured_at(states: dict[str, np.ndarray], t_ns: np.ndarray) -> np.ndarray:
    """The newest measured joints stamped at or before each time.

    That is the robot's state when a command went out.
    """
    index = np.clip(
        np.searchsorted(states["stamp"], t_ns, side="right") - 1, 0, len(states["stamp"]) - 1
    )
    return states["q"][index]


def assert_follows(system: TrialGraph, since_ns: int, what: str) -> dict[str, float]:
    """After ``since_ns`` the robot is commanded and tracks the IK's commands again; numbers."""
    obs = system.observer
    system.wait_for(
        lambda: len(obs.joint_stream(JOINT_STATES, since_ns)["stamp"]) >= int(0.6 * RATE_HZ),
        f"0.6 s of joint states after {what}",
    )
    states = obs.joint_stream(JOINT_STATES, since_ns)
    commands = obs.joint_stream(COMMANDS, since_ns, by="source")
    # the IK node answers most periods (one command per target it takes; it skips a target it
    # took late)
    assert len(commands["stamp"]) >= int(0.3 * RATE_HZ), (
        f"{len(commands['stamp'])} commands in 0.6 s after {what}\n{system.logs()}"
    )
    # servo transient of the first 0.1 s excluded; each command is reached within FOLLOW_LAG_S
    # of its publication (however late a loaded machine delivered it)
    settled = (commands["source"] >= since_ns + int(0.1e9)) & (
        commands["source"] <= states["stamp"][-1] - int(FOLLOW_LAG_S * 1e9)
    )
    tracking = reach_errors(states, commands["source"][settled], commands["q"][settled])
    motion = float(np.ptp(states["q"], axis=0).max())
    return {"tracking_error_max_rad": float(tracking.max()), "motion_ptp_rad": motion}


def reach_errors(
    states: dict[str, np.ndarray], t_ns: np.ndarray, q: np.ndarray, lag_s: float = FOLLOW_LAG_S
) -> np.ndarray:
    """Per command: the smallest largest-joint error of the states stamped within ``lag_s`` of
    its time (how close the robot came to it) [rad]."""
    first = np.searchsorted(states["stamp"], t_ns, side="left")
    last = np.searchsorted(states["stamp"], t_ns + int(lag_s * 1e9), side="right")
    return np.array(
        [
            np.abs(states["q"][i:j] - qi).max(axis=1).min() if j > i else np.inf
            for i, j, qi in zip(first, last, q, strict=True)
        ]
    )


class Restart(NamedTuple):
    """What commanding did after a call of /iiwa/start_commanding."""

    t_active: int  #: stamp of the first COMMANDING_ACTIVE after the call [ns]
    follow: dict[str, float]  #: assert_follows' numbers
    states: dict[str, np.ndarray]  #: joint states since the window's start
    worst: float  #: largest joint step over the states, in v_max * dt
    index: int  #: where that step is
    first_gap: float  #: first command after the call vs the measured joints [rad]


def restart_commanding(system: TrialGraph, expected_stops: int, window_ns: int) -> Restart:
    """Restart commanding; wait until the robot follows, with no stop beyond ``expected_stops``.

    The joint steps are checked over the states stamped from ``window_ns`` on.
    """
    obs = system.observer
    t_call = time.time_ns()
    # the reports received from here on: their stamps are sample times, which run behind the
    # wall clock of the call while the simulator catches up
    n_before = len(obs.history(FRI_STATE_TOPIC))
    response = obs.start_commanding()
    assert response.success and "COMMANDING_WAIT" in response.message, response
    system.wait_for(
        lambda: system.fri()["session_state"] == "COMMANDING_ACTIVE", "commanding restarts"
    )
    t_active = next(
        t
        for t, v in obs.history(FRI_STATE_TOPIC)[n_before:]
        if v["session_state"] == "COMMANDING_ACTIVE"
    )
    follow = assert_follows(system, t_active, "the restart")
    assert_no_spurious_stop(system, expected_stops, "after the restart")
    states = obs.joint_stream(JOINT_STATES, window_ns)
    worst, index = velocity_violations(states)
    first = obs.joint_stream(COMMANDS, t_call, by="source")
    first_gap = float(np.abs(first["q"][0] - measured_at(states, first["source"][:1])[0]).max())
    return Restart(t_active, follow, states, worst, index, first_gap)


# ---------------------------------------------------------------------------------- 1. safety stop
def test_safety_stop_holds_and_restart_follows_without_a_jump(trial_graph):
    with trial_graph() as system:
        obs = system.observer
        stops_before = int(system.fri()["safety_stops"])
        t_inject = time.time_ns()
        q_jump = obs.measured_now()
        # > max_command_deviation_rad 0.2, within the joint 7 limit: the guard's "jump"
        q_jump[6] += 0.3

        def stopped() -> bool:
            # the IK commands every period too: re-inject until one is the newest
            obs.inject(q_jump)
            return int(system.fri().get("safety_stops", "0")) > stops_before

        system.wait_for(stopped, "the injected jump command stops the robot", timeout_s=2.0)
        fri = system.fri()
        assert (
            fri["session_state"],
            fri["commanding"],
            fri["last_stop_reason"],
            fri["safety_stops"],
        ) == ("MONITORING_READY", "false", "jump", str(stops_before + 1)), fri
        assert fri["_level"] == "1", f"a safety stop is a WARN: {fri}"
        injected = len(obs.joint_stream(COMMANDS, t_inject, by="source", injected=True)["stamp"])
        t_stop = next(
            t for t, v in obs.history(FRI_STATE_TOPIC) if int(v["safety_stops"]) > stops_before
        )

        # hold: 0.6 s of joint states after the stop
        system.wait_for(
            lambda: obs.joint_stream(JOINT_STATES, t_stop)["stamp"].size >= int(0.6 * RATE_HZ),
            "0.6 s of joint states after the stop",
        )
        held = obs.joint_stream(JOINT_STATES, t_stop + int(0.1e9))  # after the brake's transient
        hold_ptp = float(np.ptp(held["q"], axis=0).max())
        assert hold_ptp < 1e-4, f"the stopped robot moved {hold_ptp:.2e} rad"
        # the IK node, unaware, keeps commanding the perturbation near where the robot stands
        ik_during = obs.joint_stream(COMMANDS, t_stop + int(0.1e9), by="source")
        # most periods (the IK merges two targets when it takes them late): > 0.3 of 0.5 s
        assert ik_during["stamp"].size > 0.3 * 0.5 * RATE_HZ, (
            f"{ik_during['stamp'].size} IK commands in 0.5 s"
        )
        ik_offset = float(np.abs(ik_during["q"] - held["q"].mean(axis=0)).max())
        assert ik_offset < START_TOLERANCE_RAD, (
            f"IK commands ran {ik_offset:.3f} rad from the held robot: "
            f"a restart would be refused or jump"
        )

        t_active, follow, states, worst, index, first_gap = restart_commanding(
            system, stops_before + 1, t_inject - int(0.5e9)
        )
        print(
            f"\nsafety stop (bring-up {system.bring_up_s:.1f} s): {injected} injected jump "
            f"commands until the stop; hold ptp {hold_ptp:.2e} rad; IK commands within "
            f"{ik_offset * 1e3:.2f} mrad of the held robot; first command after the restart "
            f"{first_gap * 1e3:.2f} mrad from measured; stop->active "
            f"{(t_active - t_stop) * 1e-9:.2f} s; joint steps <= {worst:.3f} x v_max*dt; after "
            f"restart {follow}"
        )
        assert first_gap < START_TOLERANCE_RAD
        assert worst <= 1.0 + VELOCITY_SLACK, (
            f"joint step {worst:.2f} x v_max*dt at stamp "
            f"{states['stamp'][index + 1]} (stop {t_stop}, active {t_active})"
        )
        assert (
            follow["tracking_error_max_rad"] < 0.01 and follow["motion_ptp_rad"] > 10 * hold_ptp
        ), follow
        assert system.fri()["safety_stops"] == str(stops_before + 1), system.fri()


# ----------------------------------------------------------------------------------- 2. IK restart
def test_ik_node_restart_reseeds_from_joint_states_without_a_jump(trial_graph):
    with trial_graph() as system:
        obs = system.observer
        system.expected_exits.add("iiwa_ik")
        t_kill = time.time_ns()
        assert system.graph.processes["iiwa_ik"].kill() == -signal.SIGKILL
        system.wait_for(
            lambda: system.fri()["last_stop_reason"] == "command_timeout",
            "the robot drops out on its command timeout",
            timeout_s=2.0,
        )
        fri = system.fri()
        assert (fri["session_state"], fri["commanding"], fri["safety_stops"]) == (
            "MONITORING_READY",
            "false",
            "1",
        ), fri
        t_stop = next(t for t, v in obs.history(FRI_STATE_TOPIC) if v["safety_stops"] == "1")
        last_old = int(obs.joint_stream(COMMANDS, by="source")["source"].max())
        timeout_s = (t_stop - last_old) * 1e-9
        assert COMMAND_TIMEOUT_S - 2 * PERIOD_S <= timeout_s <= COMMAND_TIMEOUT_S + 0.1, (
            f"stopped {timeout_s:.3f} s after the last command, the timeout is "
            f"{COMMAND_TIMEOUT_S} s"
        )

        system.expected_exits.discard("iiwa_ik")
        t_restart = time.time_ns()
        system.graph.start("iiwa_ik")
        system.wait_for(
            lambda: obs.joint_stream(COMMANDS, t_restart, by="source")["stamp"].size >= 20,
            "the new IK process commands",
            START_TIMEOUT_S,
        )
        restart_s = (time.time_ns() - t_restart) * 1e-9
        states = obs.joint_stream(JOINT_STATES, t_kill - int(0.5e9))
        new = obs.joint_stream(COMMANDS, t_restart, by="source")
        # seeded from /joint_states: its first commands are where the (held) robot is
        seed_gap = float(np.abs(new["q"][:20] - measured_at(states, new["source"][:20])).max())
        # its n-th command (publication sequence number; the first ones can go out before the
        # observer's reader is matched) is the measured position plus at most n rate-limited steps
        first_step = np.abs(new["q"][0] - measured_at(states, new["source"][:1])[0])
        n_first = int(new["sequence"][0])
        ik_parameters = next(
            spec.parameters for spec in system.graph.specs if spec.node_name == "iiwa_ik"
        )
        # the trial's rate limit (velocity_limit_scale, command_period_s)
        max_step = IKConfig(
            **{k: v for k, v in ik_parameters.items() if k in IKConfig.__dataclass_fields__}
        ).max_step_rad
        assert 1 <= n_first and np.all(first_step <= n_first * max_step * (1 + VELOCITY_SLACK)), (
            f"command {n_first} of the new process {first_step} rad from measured, one step is "
            f"{max_step}"
        )
        held = obs.joint_stream(JOINT_STATES, t_stop + int(0.1e9))
        hold_ptp = float(np.ptp(held["q"], axis=0).max())
        assert system.fri()["session_state"] == "MONITORING_READY", (
            "commands must not restart the robot by themselves"
        )
        assert seed_gap <= START_TOLERANCE_RAD, (
            f"the new IK process's first commands are {seed_gap:.3f} rad from "
            f"the measured joints\n{system.logs()}"
        )
        assert hold_ptp < 1e-4, f"the robot moved {hold_ptp:.2e} rad while nobody commanded it"

        t_active, follow, states, worst, index, first_gap = restart_commanding(
            system, 1, t_kill - int(0.5e9)
        )
        ik = obs.latest(IK_DIAGNOSTICS_TOPIC)
        print(
            f"\nIK restart (bring-up {system.bring_up_s:.1f} s): command timeout after "
            f"{timeout_s:.3f} s; new process commanding {restart_s:.1f} s after its start, its "
            f"first command seen (no. {n_first}) {first_step.max() * 1e3:.2f} mrad from measured "
            f"(one step {max_step.min() * 1e3:.2f}-{max_step.max() * 1e3:.2f} mrad), its first 20 "
            f"within {seed_gap * 1e3:.2f} mrad of measured; hold ptp {hold_ptp:.2e} rad; first "
            f"command after the restart {first_gap * 1e3:.2f} mrad from measured; joint steps <= "
            f"{worst:.3f} x v_max*dt; after restart {follow}; IK: {ik.get('status')}"
        )
        assert worst <= 1.0 + VELOCITY_SLACK, (
            f"joint step {worst:.2f} x v_max*dt at stamp "
            f"{states['stamp'][index + 1]} (stop {t_stop}, active {t_active})"
        )
        assert first_gap < START_TOLERANCE_RAD
        assert (
            follow["tracking_error_max_rad"] < 0.01 and follow["motion_ptp_rad"] > 10 * hold_ptp
        ), follow
        assert system.fri()["safety_stops"] == "1", system.fri()


# ------------------------------------------------------------------------------ 3. recorder killed
#: perturbation elapsed time (0.5 s pre-roll, 0.5 s fade-in) at the kill: ~24 s at 200 Hz hold
#: as many robot samples as 10 s at 500 Hz (the force noise is white per sample)
KILL_RECORDER_AT_S = 25.0
#: 1 s segments (1 Hz bins, 9 in the perturbation's 10 Hz band); ~24 s give 47 averages
ANALYSIS_NPERSEG = int(RATE_HZ)


def test_killed_recorder_leaves_an_analysable_bag(tmp_path, trial_graph):
    recorder = RecorderConfig()
    with trial_graph() as system:
        obs = system.observer
        system.wait_for(
            lambda: (
                float(obs.latest(PERTURBATION_DIAGNOSTICS_TOPIC)["elapsed_s"])
                >= KILL_RECORDER_AT_S
            ),
            f"{KILL_RECORDER_AT_S} s into the perturbation",
            KILL_RECORDER_AT_S + WAIT_TIMEOUT_S,
        )
        system.expected_exits.add("recorder")
        t_kill = time.time_ns()
        assert system.graph.processes["recorder"].kill() == -signal.SIGKILL
        # the robot does not depend on the recorder: commanding goes on
        system.wait_for(
            lambda: obs.joint_stream(JOINT_STATES, t_kill)["stamp"].size >= int(0.2 * RATE_HZ),
            "0.2 s after the kill",
        )
        assert_no_spurious_stop(system, 0, "around the recorder's kill")
        assert (
            system.fri()["session_state"] == "COMMANDING_ACTIVE"
            and system.fri()["safety_stops"] == "0"
        ), system.fri()
    bag = system.bag_dir
    assert not (bag / "metadata.yaml").exists(), (
        "a SIGKILLed recorder cannot have finalised the bag"
    )
    trial = bag_io.read_trial(bag, recover=True)
    quality = trial.quality
    assert quality.recovered and quality.recovery is not None, quality
    last_ns = trial.t0_ns + int(round(trial.t_s[-1] * 1e9))
    lost_s = (t_kill - last_ns) * 1e-9
    # + scheduling on 2 shared cores
    bound_s = recorder.chunk_period_s + recorder.take_period_s + 0.2
    output = analysis.analyse(
        bag,
        out_dir=tmp_path / "analysis",
        plots=False,
        nperseg=ANALYSIS_NPERSEG,
        band_hz=(1.0, DEFAULT_CUTOFF_HZ),
        symmetric=True,
    )
    k = np.array(output.report["fit"]["stiffness"]["value"], dtype=float)
    k_true = np.array(trial.ground_truth["stiffness"], dtype=float)
    k_error = float(np.linalg.norm(k - k_true) / np.linalg.norm(k_true))
    recovery = quality.recovery
    print(
        f"\nrecorder killed (bring-up {system.bring_up_s:.1f} s): {quality.duration_s:.2f} s of "
        f"trial recovered ({recovery.bytes_recovered} of {recovery.bytes_total} bytes, "
        f"{recovery.complete_chunks} chunks); lost {lost_s * 1e3:.0f} ms before the kill (bound "
        f"{bound_s * 1e3:.0f} ms); K diag {np.round(np.diag(k)).tolist()} vs truth "
        f"{np.diag(k_true).tolist()}, relative (Frobenius) error {k_error:.1%}"
    )
    assert 0 <= lost_s < bound_s, (
        f"the bag ends {lost_s:.3f} s before the kill (bound {bound_s:.3f} s)"
    )
    assert np.all(np.isfinite(k)) and np.all(np.linalg.eigvalsh(0.5 * (k + k.T)) > 0), k
    # an estimate from ~24 s, recovered from a killed recorder: the diagonal within 35 %
    diagonal_error = np.abs(np.diag(k) / np.diag(k_true) - 1)
    assert np.all(diagonal_error < 0.35), f"K = {k.tolist()} vs the truth {k_true.tolist()}"


# -------------------------------------------------------------------------------- 4. garbage flood
#: five invalid targets for each valid one (the recorder records them all, the IK validates them
#: all: on two shared cores ten times the robot's rate starved the graph of CPU)
FLOOD_RATE_HZ = 5 * RATE_HZ
#: the flood must outnumber the valid targets at least this many times, whatever the machine lets
#: the flooding thread achieve
FLOOD_MIN_RATIO = 3.0
FLOOD_S = 5.0
#: p99 of target stamp -> command publication for valid targets under the flood: answered before
#: they would count as stale (the IK's stale timeout). The flood shares two loaded cores with the
#: graph; the latency a free machine gives is measured in benchmarks/ik_node_bench.py.
LATENCY_P99_BOUND_S = IKConfig().stale_timeout_s
#: p99 time until every valid target is answered, by its own command or a newer target's (the IK
#: serves the newest; a target superseded while the IK was held off the CPU counts its
#: successor's delay), and the longest pause of the command stream: both within half of the
#: sim's command timeout / the IK's stale timeout (0.2 s), so that the robot never notices.
SERVICE_DELAY_P99_BOUND_S = 0.5 * COMMAND_TIMEOUT_S
COMMAND_GAP_BOUND_S = 0.5 * COMMAND_TIMEOUT_S
#: VmRSS growth of the IK process over the flood. The IK keeps no per-message state (fixed
#: counters, newest sample only) and DDS preallocates its history: a leak of 1 kB per garbage
#: sample would be 25 MB; allocator and DDS buffer warm-up stay well below the bound.
RSS_GROWTH_BOUND_B = 20 * 2**20


def first_command_latencies(commands: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stamps of the targets the commands answer, and the latency [s] of the first answer."""
    stamps, first = np.unique(commands["stamp"], return_index=True)
    return stamps, (commands["source"][first] - stamps) * 1e-9


def service_delays(valid_ns: np.ndarray, commands: dict[str, np.ndarray]) -> np.ndarray:
    """For each valid target, the time [s] until a command answered it or a newer target.

    The IK node serves the newest: a target superseded within one cycle is served by its
    successor's command.
    """
    order = np.argsort(commands["stamp"], kind="stable")
    stamps, source = commands["stamp"][order], commands["source"][order]
    # the earliest publication among the commands answering a stamp >= v: a suffix minimum
    earliest = np.minimum.accumulate(source[::-1])[::-1]
    index = np.searchsorted(stamps, valid_ns, side="left")
    answered = index < len(stamps)
    delays = np.full(valid_ns.shape, np.inf)
    delays[answered] = (earliest[index[answered]] - valid_ns[answered]) * 1e-9
    return delays


def test_garbage_flood_is_rejected_while_valid_targets_are_served(trial_graph):
    with trial_graph() as system:
        obs = system.observer
        ik_pid = system.graph.processes["iiwa_ik"].pid
        counters_before = obs.latest(IK_DIAGNOSTICS_TOPIC)
        rss_before = rss_bytes(ik_pid)
        flood = GarbageFlood(obs.node, FLOOD_RATE_HZ, FLOOD_S)
        system.wait_for(
            lambda: flood.publisher.get_subscription_count() >= 2,
            "the flood is matched (IK, recorder)",
        )
        t_before = time.time_ns()
        flood.start()
        system.wait_for(lambda: not flood.is_alive(), "the flood ends", FLOOD_S + 5.0)
        t_start, t_end = flood.started_ns, flood.ended_ns
        # the IK's first report after the flood (it reports at 2 Hz) holds the counts of all of it
        system.wait_for(
            lambda: obs.history(IK_DIAGNOSTICS_TOPIC, t_end + int(0.05e9)),
            "an IK report after the flood",
        )
        rss_after = rss_bytes(ik_pid)
        counters = obs.latest(IK_DIAGNOSTICS_TOPIC)
        fri = system.fri()

        commands = obs.joint_stream(COMMANDS, t_start, t_end, by="source")
        answers = obs.joint_stream(COMMANDS, t_start, t_end + int(0.2e9), by="source")
        baseline = obs.joint_stream(COMMANDS, t_before - int(1e9), t_start, by="source")
        with obs.lock:
            offsets = np.array(obs.offset_stamps, dtype=np.int64)
    valid = offsets[(offsets >= t_start) & (offsets < t_end)]
    achieved_hz = flood.sent / ((t_end - t_start) * 1e-9)
    delta = {
        key: int(counters.get(key, "0")) - int(counters_before.get(key, "0"))
        for key in set(counters) | set(counters_before)
        if key.startswith(("target", "inputs_rejected"))
    }
    served, latency = first_command_latencies(commands)
    _, baseline_latency = first_command_latencies(baseline)
    served_fraction = float(np.isin(valid, served).mean())
    delays = service_delays(valid, answers)
    gaps_s = np.diff(commands["source"]) * 1e-9
    in_limits = bool(np.all((commands["q"] >= IIWA14.q_min) & (commands["q"] <= IIWA14.q_max)))
    # the robot takes at most one command per FRI period and its guard counts elapsed time in
    # periods: the publication times of two commands can come closer than their computation (a
    # delayed publish)
    raw_worst, _ = velocity_violations(commands, "source")
    worst, index = velocity_violations(commands, "source", min_dt_s=PERIOD_S)
    p99, delay_p99 = float(np.percentile(latency, 99)), float(np.percentile(delays, 99))
    growth_mb = (rss_after - rss_before) / 2**20
    print(
        f"\ngarbage flood (bring-up {system.bring_up_s:.1f} s): {flood.sent} garbage targets at "
        f"{achieved_hz:.0f} Hz (reliable keep-last 10); IK counters "
        f"{dict(sorted(delta.items()))}; {len(commands['stamp'])} commands; "
        f"{served_fraction:.1%} of {valid.size} valid targets "
        f"answered by their own command, every one answered (or superseded) within p99 "
        f"{delay_p99 * 1e3:.1f} ms, max {delays.max() * 1e3:.1f} ms; longest command gap "
        f"{gaps_s.max() * 1e3:.1f} ms; latency target -> command p50 "
        f"{np.median(latency) * 1e3:.2f} ms p99 {p99 * 1e3:.2f} ms max "
        f"{latency.max() * 1e3:.2f} ms (before the flood: p99 "
        f"{np.percentile(baseline_latency, 99) * 1e3:.2f} ms); steps <= {worst:.3f} x "
        f"v_max*max(dt, period) ({raw_worst:.3f} x v_max*dt of publication); IK RSS "
        f"{rss_before / 2**20:.1f} MB, {growth_mb:+.2f} MB"
    )
    logs = system.logs()
    assert achieved_hz > FLOOD_MIN_RATIO * RATE_HZ and flood.sent == int(
        FLOOD_RATE_HZ * FLOOD_S
    ), f"the flood ran at {achieved_hz:.0f} Hz only"
    # no unsafe command; the robot never stopped
    assert in_limits, "a command outside the joint limits"
    assert worst <= 1.0 + VELOCITY_SLACK, (
        f"command step {worst:.2f} x v_max*dt at {commands['source'][index + 1]}"
    )
    # valid targets still served, with bounded latency; garbage never answered
    assert np.isin(served, offsets).all(), "a command answers a stamp no valid target had"
    assert served_fraction > 0.3, (
        f"only {served_fraction:.1%} of the valid targets were answered\n{logs}"
    )
    assert gaps_s.max() < COMMAND_GAP_BOUND_S, (
        f"commands stopped for {gaps_s.max() * 1e3:.0f} ms\n{logs}"
    )
    assert p99 < LATENCY_P99_BOUND_S, f"latency p99 {p99 * 1e3:.1f} ms under the flood\n{logs}"
    assert delay_p99 < SERVICE_DELAY_P99_BOUND_S, (
        f"service delay p99 {delay_p99 * 1e3:.1f} ms\n{logs}"
    )
    # every kind of garbage counted, and no more rejections than garbage sent
    for reason in sorted({g[5] for g in GARBAGE}):
        assert delta.get(f"target_rejected_{reason}", 0) > 0, (
            f"no {reason} rejection counted: {delta}"
        )
    assert 0.5 * flood.sent <= delta["inputs_rejected"] <= flood.sent, (
        f"{delta['inputs_rejected']} rejections counted for {flood.sent} garbage targets: {delta}"
    )
    assert rss_after - rss_before < RSS_GROWTH_BOUND_B, (
        f"IK RSS grew by {growth_mb:.1f} MB over the flood"
    )
    # the robot's own verdict on the command stream, last: every other check above has passed
    # fri was taken before the graph was stopped
    assert_no_spurious_stop(system, 0, "during the flood", fri)
    assert fri["session_state"] == "COMMANDING_ACTIVE" and fri["safety_stops"] == "0", (
        f"{fri}\n{logs}"
    )
