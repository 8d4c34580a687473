"""The whole graph end to end, as the experiment runner brings it up: one process per node (the
console scripts), Fast DDS on loopback, a private ROS_DOMAIN_ID; a 25 s trial at the system tests'
rate (``graph_harness.RATE_HZ``) in lock-step (the simulated robot steps when the IK node has
answered: what the graph does does not depend on how a loaded machine schedules it), recorded,
then analysed. Checks what a lab would: the bag holds every topic at its rate, no command left the
joint limits or the velocity limits, the command stream has no gaps, and the analysis finds the
simulated arm's stiffness.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from graph_harness import RATE_HZ, next_domain_id
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from iiwa_common.kinematics import IIWA14, JOINT_NAMES, dh_from_kuka
from iiwa_ik_node.ik_core import IKConfig
from stiffness_node import bag_io, fit, spectral
from stiffness_node.experiment import TrialOptions, run_trial
from stiffness_node.perturbation import DEFAULT_CUTOFF_HZ

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
#: 5000 robot samples at 200 Hz: the statistical error of the fit is that of 10 s at 500 Hz (the
#: force noise is white per sample, so its density in the band falls with the sample rate)
DURATION_S = 25.0


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    """One trial through the real graph (module scope: the tests below read the same bag)."""
    trial_dir = tmp_path_factory.mktemp("system") / "trial"
    lines: list[str] = []
    result = run_trial(
        TrialOptions(
            trial_dir=trial_dir,
            duration_s=DURATION_S,
            rate_hz=RATE_HZ,
            seed=3,
            analysis=False,
            lock_step=True,
            domain_id=next_domain_id(),  # its own domain: parallel graphs do not mix
        ),
        log=lines.append,
    )
    return result, lines


def read_topics(bag: Path) -> dict[str, tuple[np.ndarray, np.ndarray, list]]:
    """Per topic: log times [ns], header stamps [ns] (or None), decoded messages."""
    topics: dict[str, tuple[list, list, list]] = {}
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        for connection, log_ns, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            header = getattr(msg, "header", None)
            stamp = (
                None if header is None else header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
            )
            entry = topics.setdefault(connection.topic, ([], [], []))
            entry[0].append(log_ns)
            entry[1].append(stamp)
            entry[2].append(msg)
    return {
        topic: (np.asarray(log), np.asarray(stamps), msgs)
        for topic, (log, stamps, msgs) in topics.items()
    }


@pytest.fixture(scope="module")
def recorded(trial):
    return read_topics(trial[0].trial_dir)


def test_the_trial_runs_without_safety_stops_and_reports_progress(trial):
    result, lines = trial
    assert result.node_exit_codes["recorder"] == 0
    assert result.safety_stops == 0
    assert any("perturbing" in line and "IK median" in line for line in lines), lines
    assert (result.trial_dir / "metadata.yaml").is_file() and (
        result.trial_dir / "parameters.yaml"
    ).is_file()
    assert {p.name for p in (result.trial_dir / "logs").iterdir()} == {
        "recorder.log",
        "sim_bridge.log",
        "iiwa_ik.log",
        "perturbation.log",
    }


@pytest.mark.parametrize(
    "topic, rate_hz",
    [
        ("/joint_states", RATE_HZ),
        ("/iiwa/ee_pose", RATE_HZ),
        ("/iiwa/ee_wrench", RATE_HZ),
        ("/teleop/ee_target", RATE_HZ),
        ("/perturbation/offset", RATE_HZ),
        ("/iiwa/fri_state", 10.0),
    ],
)
def test_every_topic_is_recorded_at_its_rate(recorded, topic, rate_hz):
    log_ns, stamps, _ = recorded[topic]
    span_s = (stamps[-1] - stamps[0]) * 1e-9
    assert span_s > DURATION_S
    measured_hz = (len(stamps) - 1) / span_s
    assert (
        measured_hz == pytest.approx(rate_hz, rel=0.05)
        if rate_hz == RATE_HZ
        else measured_hz >= rate_hz * 0.9
    )
    assert np.all(np.diff(stamps) > 0), "stamps are increasing"


def test_robot_samples_are_exactly_periodic_and_share_stamps(recorded):
    stamps = {
        topic: recorded[topic][1]
        for topic in ("/joint_states", "/iiwa/ee_pose", "/iiwa/ee_wrench")
    }
    # The recorder matches each topic on its own (the first samples of one may come before
    # another's match), and the node stopped by SIGINT may have sent only some of its last
    # period's messages: within the window all three cover, they carry the same stamps.
    first, last = max(s[0] for s in stamps.values()), min(s[-1] for s in stamps.values())
    window = {topic: s[(s >= first) & (s <= last)] for topic, s in stamps.items()}
    assert all(np.array_equal(window["/joint_states"], s) for s in window.values()), {
        topic: (s.size, np.setxor1d(s, window["/joint_states"])[:5]) for topic, s in window.items()
    }
    assert (last - first) * 1e-9 > DURATION_S
    periods = np.diff(stamps["/joint_states"])
    # simulated sample times, every one (lock-step never skips ahead)
    assert np.all(periods == int(1e9 / RATE_HZ))


def test_ground_truth_is_in_the_bag(recorded):
    _, _, messages = recorded["/sim_bridge/ground_truth"]
    assert messages and "stiffness" in messages[-1].data


def test_no_command_outside_the_limits_or_faster_than_the_velocity_limits(trial, recorded):
    log_ns, stamps, messages = recorded["/iiwa/joint_command"]
    q = np.array(
        [
            dh_from_kuka(np.array([m.position[list(m.name).index(n)] for n in JOINT_NAMES]))
            for m in messages
        ]
    )
    assert np.all((q >= IIWA14.q_min) & (q <= IIWA14.q_max))
    # The IK node bounds every step by velocity_limit_scale * v_max * dt, dt the time since its
    # previous command capped at the command period (the trial's period); the receive times in a
    # bag jitter too much to stand in for dt, so check the bound per step.
    parameters = yaml.safe_load((trial[0].trial_dir / "parameters.yaml").read_text())["iiwa_ik"][
        "ros__parameters"
    ]
    scale = parameters.get("velocity_limit_scale", IKConfig().velocity_limit_scale)
    step_bound = scale * IIWA14.v_max * parameters["command_period_s"]
    assert scale <= 1.0
    assert np.all(np.abs(np.diff(q, axis=0)) <= step_bound * (1 + 1e-9))
    # the robot itself never moved faster than its limits
    _, joint_stamps, joint_states = recorded["/joint_states"]
    q_measured = np.array(
        [
            dh_from_kuka(np.array([m.position[list(m.name).index(n)] for n in JOINT_NAMES]))
            for m in joint_states
        ]
    )
    velocity = np.abs(np.diff(q_measured, axis=0)) / (np.diff(joint_stamps)[:, None] * 1e-9)
    assert np.all(velocity <= IIWA14.v_max * (1 + 1e-9))


def test_the_command_stream_has_no_gaps(recorded):
    """The IK node answers each robot sample once (command_trigger joint_state), newest target.

    In lock-step the robot waits for each answer (up to 0.5 s), so every sample is answered but
    where the IK node was held off the CPU longer than that.
    """
    target_stamps = recorded["/teleop/ee_target"][1]
    log_ns, command_stamps, _ = recorded["/iiwa/joint_command"]
    state_log_ns = recorded["/joint_states"][0]
    # from 0.5 s after the first command on: before, the robot waits in real time for a first
    # command it accepts, and the first answers may lag by more than a period
    start_ns = log_ns[0] + int(0.5e9)
    answered = log_ns[log_ns >= start_ns]
    in_window = (state_log_ns >= start_ns) & (state_log_ns <= log_ns[-1])
    # a command for (nearly) every robot period, and never more than one (in lock-step one sample
    # at a time waits for its answer: at most one answer in the window is for a sample before it)
    assert len(answered) >= 0.99 * np.count_nonzero(in_window)
    assert len(answered) <= np.count_nonzero(in_window) + 1
    # Never long without a command: between two commands, at most 50 robot samples (half the
    # robot's 0.2 s command timeout). Counted in robot samples received, not in time: the times
    # are the recorder's receive times, and a recorder held off the CPU sees a gap in every stream.
    states_between = np.diff(np.searchsorted(state_log_ns, log_ns))
    assert states_between.max() <= 50
    assert np.mean(states_between > 5) < 0.002  # more than 5 periods without one is rare
    assert np.all(np.isin(command_stamps, target_stamps))  # each answers a target that was sent
    # few targets superseded unanswered
    assert np.mean(np.isin(target_stamps, command_stamps)) > 0.8
    assert command_stamps[-1] == target_stamps[-1]  # the last target was answered


def test_the_analysis_recovers_the_arms_stiffness(trial):
    trial_data = bag_io.read_trial(trial[0].trial_dir)
    # 1 s segments: 49 averages in 25 s
    settings = spectral.WelchSettings.from_overlap(int(RATE_HZ))
    estimate = spectral.estimate_impedance(
        trial_data.displacement_m, trial_data.force_n, trial_data.sample_rate_hz, settings
    )
    result = fit.fit_impedance(estimate, band_hz=(1.0, DEFAULT_CUTOFF_HZ), jackknife_groups=10)
    truth = np.array(trial_data.ground_truth["stiffness"])
    assert fit.relative_frobenius_error(result.stiffness, truth) < 0.15
    assert np.all(np.linalg.eigvalsh((result.stiffness + result.stiffness.T) / 2) > 0)
