"""A trial beside lbr_fri_ros2_stack, end to end: ``stiffness_experiment --robot lbr`` against the
simulator in its stack profile, started on its own as a lab starts its robot.

The runner starts no simulator; it finds the stack's topics in /lbr, checks the robot's rates and
the controller's subscription, commands the forward position controller, records the stack's
topics (no pose topic) and analyses the joints and the estimated wrench. The simulated stack runs
at its default rate and command smoothing, with the wrench estimate's deadband off, little damping
and its torque filter at 40 Hz (with the defaults the estimate is no force: benchmarks/README.md).
"""

from __future__ import annotations

import json

import numpy as np
from graph_harness import next_domain_id
from rosbags.highlevel import AnyReader

from stiffness_node.experiment import LBR_JOINT_NAMES, TrialOptions, run_trial
from stiffness_node.graph import NodeSpec, ProcessGraph, graph_environment

RATE_HZ = 100.0
#: 2500 robot samples at 100 Hz
DURATION_S = 25.0


def test_a_trial_beside_the_stack_records_its_topics_and_finds_the_arm(tmp_path):
    domain_id = next_domain_id()
    robot = ProcessGraph(
        [
            NodeSpec(
                "sim_bridge",
                "sim_bridge",
                {
                    "interface_profile": "lbr_stack",
                    "joint_names": list(LBR_JOINT_NAMES),
                    "base_frame": "lbr_link_0",
                    "period_s": 1.0 / RATE_HZ,  # the FRI send period matches the update rate
                    "controller_update_rate_hz": int(RATE_HZ),
                    "ft_thresholds": [0.0] * 6,
                    "ft_damping": 0.01,
                    "external_torque_cutoff_hz": 40.0,
                    "seed": 4,
                },
                {"__ns": "/lbr"},
            )
        ],
        tmp_path / "robot",
        graph_environment(domain_id=domain_id),
    )
    lines: list[str] = []
    try:
        robot.start_all()
        result = run_trial(
            TrialOptions(
                trial_dir=tmp_path / "trial",
                duration_s=DURATION_S,
                rate_hz=RATE_HZ,
                seed=4,
                robot="lbr",
                domain_id=domain_id,
            ),
            log=lines.append,
        )
    finally:
        codes = robot.stop_all()
    assert codes == {"sim_bridge": 0}, robot.processes["sim_bridge"].log_tail()
    assert set(result.node_exit_codes) == {"recorder", "iiwa_ik", "perturbation", "pre_trial"}
    assert all(code == 0 for code in result.node_exit_codes.values()), result.node_exit_codes
    # the checks before the perturbation ran and said what they found
    rates = next(line for line in lines if line.startswith("robot rates: "))
    for topic in ("/lbr/joint_states", "/lbr/force_torque_broadcaster/wrench"):
        rate_hz = float(rates.split(f"{topic} ")[1].split(" Hz")[0])
        assert 0.9 * RATE_HZ <= rate_hz <= 1.1 * RATE_HZ, rates
    assert any("x its velocity limit" in line for line in lines), lines
    # the pre-trial measured how far the robot follows: the stack's smoothing (tau 0.04 s) is a
    # first-order low-pass with its corner near 4 Hz, below the perturbation's 10 Hz
    following = next(line for line in lines if line.startswith("pre-trial ("))
    bandwidth_hz = float(following.split(" to ")[1].split(" Hz")[0])
    assert 2.0 <= bandwidth_hz <= 6.0, following
    assert any(line.startswith("warning: the robot follows less") for line in lines)
    # the bag has the stack's topics, by their full names, and no pose topic
    with AnyReader([result.trial_dir]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    for topic in (
        "/lbr/joint_states",
        "/lbr/force_torque_broadcaster/wrench",
        "/lbr/forward_position_controller/commands",
        "/lbr/teleop/ee_target",
        "/lbr/perturbation/offset",
    ):
        assert counts.get(topic, 0) >= 0.9 * DURATION_S * RATE_HZ, (topic, counts)
    assert counts.get("/lbr/iiwa/ee_pose", 0) == 0 and counts.get("/iiwa/ee_pose", 0) == 0
    # the analysis from the joints and the flange-frame wrench finds the simulated arm
    report = json.loads((result.analysis_dir / "report.json").read_text())
    truth = report["ground_truth"]
    assert truth is not None
    errors = {name: truth[name]["relative_frobenius_error"] for name in ("stiffness", "inertia")}
    # 45 s in these settings: K 10.1 %, I 17.8 % (benchmarks/README.md); the defaults, 99 %
    assert errors["stiffness"] < 0.3 and errors["inertia"] < 0.4, errors
    stiffness = np.array(report["fit"]["stiffness"]["value"])
    assert np.all(np.linalg.eigvalsh(0.5 * (stiffness + stiffness.T)) > 0)  # it pushes back
