"""The trial runner's graph per robot, its analysis options and its checks before a perturbation.

The checks run against a fake monitor (the reports a graph would give), so each refusal is
reached on purpose; the whole runner runs against the simulators in ``tests/system``.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from sensor_msgs.msg import JointState

from iiwa_common.kinematics import JOINT_NAMES, iiwa14_flange_model
from stiffness_node import experiment
from stiffness_node.experiment import (
    ROBOTS,
    TrialError,
    TrialOptions,
    analysis_options,
    pre_trial_checks,
    trial_node_specs,
)

LBR_NAMES = [f"lbr_A{i + 1}" for i in range(7)]
#: a comfortable posture, KUKA convention (the simulator's start)
Q_KUKA = np.array([0.0, 0.6, 0.0, -1.3, 0.0, 1.2, 0.0])


def specs_by_name(options: TrialOptions) -> dict:
    return {spec.node_name: spec for spec in trial_node_specs(options)}


def test_the_simulated_trial_runs_four_nodes_in_the_root_namespace():
    specs = specs_by_name(TrialOptions(trial_dir=Path("/tmp/t")))
    assert list(specs) == ["recorder", "sim_bridge", "iiwa_ik", "perturbation"]  # no pre-trial
    assert all(spec.remappings == {} for spec in specs.values())
    assert "measured_source" not in specs["perturbation"].parameters  # the pose topic
    assert "joint_names" not in specs["iiwa_ik"].parameters  # the defaults: iiwa_joint_1..7


def test_beside_the_lbr_stack_no_simulator_runs_and_every_node_speaks_the_stack():
    specs = specs_by_name(TrialOptions(trial_dir=Path("/tmp/t"), robot="lbr", rate_hz=100.0))
    assert list(specs) == ["recorder", "iiwa_ik", "perturbation", "pre_trial"]
    assert all(spec.remappings["__ns"] == "/lbr" for spec in specs.values())
    assert all("__ns:=/lbr" in spec.argv(None) for spec in specs.values())
    ik, perturbation = specs["iiwa_ik"].parameters, specs["perturbation"].parameters
    assert ik["joint_names"] == LBR_NAMES and ik["frame_id"] == "lbr_link_0"
    assert ik["publish_forward_commands"] is True and ik["command_period_s"] == 0.01
    assert perturbation["measured_source"] == "joint_states"
    assert perturbation["joint_names"] == LBR_NAMES and perturbation["frame_id"] == "lbr_link_0"
    # the pre-trial: the same perturbation, short, another seed, its offsets on a topic of its own
    pre_trial = specs["pre_trial"]
    assert pre_trial.executable == "perturbation"
    assert pre_trial.parameters["duration_s"] == experiment.PRE_TRIAL_S
    assert pre_trial.parameters["seed"] != perturbation["seed"]
    assert pre_trial.remappings["perturbation/offset"] == "pre_trial/offset"
    assert pre_trial.parameters == {
        **perturbation,
        "duration_s": experiment.PRE_TRIAL_S,
        "seed": perturbation["seed"] + 1,
        "start_delay_s": 0.5,
        "hold_s": 0.5,
        "fade_s": 0.5,
    }


def test_the_stack_emulation_starts_the_simulator_in_its_stack_profile():
    specs = specs_by_name(TrialOptions(trial_dir=Path("/tmp/t"), robot="lbr_sim", rate_hz=100.0))
    sim = specs["sim_bridge"].parameters
    assert sim["interface_profile"] == "lbr_stack" and sim["joint_names"] == LBR_NAMES
    # the FRI send period matches the controller manager's update_rate, as the stack asks
    assert sim["controller_update_rate_hz"] == 100 and sim["period_s"] == 0.01
    assert specs["sim_bridge"].remappings == {"__ns": "/lbr"}


def test_the_analysis_of_a_stack_trial_reads_joints_and_the_estimated_wrench():
    values = analysis_options(TrialOptions(trial_dir=Path("/tmp/t"), robot="lbr"))
    assert values["topics"] == {
        "displacement": None,
        "joints": "/lbr/joint_states",
        "force": "/lbr/force_torque_broadcaster/wrench",
        "reference": "/lbr/perturbation/offset",
        "ground_truth": "/lbr/sim_bridge/ground_truth",
    }
    assert "topics" not in analysis_options(TrialOptions(trial_dir=Path("/tmp/t")))


def test_a_real_robot_cannot_run_in_lock_step_and_unknown_robots_are_refused():
    for robot in ("lbr", "lbr_sim"):
        with pytest.raises(ValueError, match="lock_step"):
            TrialOptions(trial_dir=Path("/tmp/t"), robot=robot, lock_step=True)
    with pytest.raises(ValueError, match="robot="):
        TrialOptions(trial_dir=Path("/tmp/t"), robot="ur5")


# ------------------------------------------------------------------------- the checks
class FakeMonitor:
    """The recorder's status at 10 Hz with counts growing at given rates, and one joint state."""

    def __init__(self, rates_hz: dict[str, float], joint_state: JointState | None) -> None:
        self.rates_hz, self.joint_state = rates_hz, joint_state
        self.received: dict[str, int] = {}
        self._start = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._report, daemon=True)
        self._thread.start()

    def _report(self) -> None:
        while not self._stop.wait(0.1):
            key = experiment.RECORDER_STATUS_TOPIC
            self.received[key] = self.received.get(key, 0) + 1

    def get(self, topic: str) -> dict[str, str]:
        elapsed = time.monotonic() - self._start
        return {name: str(int(rate * elapsed)) for name, rate in self.rates_hz.items()}

    def wait_for(self, condition, timeout_s, check) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                return True
            time.sleep(0.01)
        return condition()

    def latest_joint_state(self, timeout_s: float):
        return self.joint_state

    def close(self) -> None:
        self._stop.set()


def joint_state(names, q_kuka) -> JointState:
    return JointState(name=list(names), position=[float(v) for v in q_kuka])


@pytest.fixture
def checks(monkeypatch):
    monkeypatch.setattr(experiment, "RATE_WINDOW_S", 0.5)
    monitors = []

    def run(options, rates_hz=None, q_kuka=Q_KUKA, names=None):
        profile = options.profile
        rates_hz = rates_hz or {
            profile.resolve(profile.joint_state_topic): options.rate_hz,
            profile.resolve(profile.force_topic): options.rate_hz,
        }
        names = profile.joint_names if names is None else names
        monitor = FakeMonitor(rates_hz, joint_state(names, q_kuka))
        monitors.append(monitor)
        return pre_trial_checks(options, trial_node_specs(options), monitor, lambda: None)

    yield run
    for monitor in monitors:
        monitor.close()


def test_a_robot_at_its_rate_in_a_good_posture_passes_and_the_demand_is_reported(checks):
    options = TrialOptions(trial_dir=Path("/tmp/t"), robot="lbr", rate_hz=100.0, duration_s=5.0)
    lines = checks(options)
    assert lines[0].startswith("robot rates: /lbr/joint_states ")
    assert "x its velocity limit" in lines[1]
    demand = float(lines[1].split(" for ")[1].split(" x ")[0])
    assert 0.05 < demand < 1.0


def test_a_slow_robot_stream_is_refused(checks):
    options = TrialOptions(trial_dir=Path("/tmp/t"), robot="lbr", rate_hz=100.0, duration_s=5.0)
    profile = options.profile
    rates = {profile.resolve("joint_states"): 100.0, profile.resolve(profile.force_topic): 50.0}
    only_the_wrench = r"slower than the trial's 100 Hz: \S+/wrench (4\d|5\d)\.\d Hz$"
    with pytest.raises(TrialError, match=only_the_wrench):
        checks(options, rates_hz=rates)


def test_a_posture_outside_the_limits_less_the_margin_is_refused(checks):
    options = TrialOptions(trial_dir=Path("/tmp/t"), duration_s=5.0)
    q = Q_KUKA.copy()
    q[1] = iiwa14_flange_model().q_max[1] - 0.01  # inside the limit, inside the IK's margin
    with pytest.raises(TrialError, match="outside the joint limits less 0.05 rad"):
        checks(options, q_kuka=q)


def test_a_perturbation_beyond_the_velocity_limit_is_refused(checks):
    options = TrialOptions(
        trial_dir=Path("/tmp/t"), duration_s=5.0, rms_m=0.01, cutoff_hz=40.0, rate_hz=500.0
    )
    with pytest.raises(TrialError, match=r"asks joint \d for \d+\.\d\d times its velocity limit"):
        checks(options)


def test_joint_states_without_the_robots_joints_are_refused(checks):
    options = TrialOptions(trial_dir=Path("/tmp/t"), robot="lbr", rate_hz=100.0, duration_s=5.0)
    with pytest.raises(TrialError, match="/lbr/joint_states: .*lbr_A1"):
        checks(options, names=JOINT_NAMES)


def test_the_simulators_default_posture_is_the_one_checked_here():
    """Q_KUKA is the simulator's start (its default), so the passing check is the real one."""
    from sim_bridge.sim_core import DEFAULT_Q_INITIAL_KUKA

    np.testing.assert_array_equal(Q_KUKA, DEFAULT_Q_INITIAL_KUKA)
    assert ROBOTS["sim"].joint_names == JOINT_NAMES
