"""A real robot's bag: joint states (KUKA's convention, joints by name) and a force in any frame.

The contract: one synthetic trial of a known asymmetric impedance, computed with the URDF oracle
alone (tests/urdf_oracle.py, tests/data/iiwa14.urdf; no project kinematics), written twice by
independent writers: bag A (rosbags) as a real iiwa with an F/T sensor leaves it (JointState
``lbr_A*`` in shuffled orders with an extra joint, the force in a tilted tool frame, no offset
topic), bag B (mcap-ros2-support) with the tool's pose and the force in the base frame. Both
give the same K, B, I, near the truth. Then the pieces (FK against the oracle, joint names,
frame names) and every bad-input error, as the command prints it.
"""

import json
from pathlib import Path

import numpy as np
import pytest
from stiffness_synthetic import (
    B_ASYMMETRIC,
    I_ARM,
    K_ASYMMETRIC,
    arm_trial,
    joint_state_message,
    pose_message,
    rpy_transform,
    synthetic_trial,
    urdf_frames,
    wrench_message,
    write_mcap_ros2_messages,
    write_rosbags_bag,
    write_rosbags_messages,
)
from urdf_oracle import EE_LINK, URDF

from iiwa_common import kinematics
from stiffness_node import analysis_cli, bag_io, robot_frames
from stiffness_node.analysis import AnalysisError, analyse
from stiffness_node.fit import MATRIX_NAMES
from stiffness_node.robot_frames import FrameKind, ToolFrame

SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "sample_trial"
T0_NS = 1_700_000_000_000_000_000
#: the F/T sensor's frame on the flange: off the flange axis and tilted about all three axes
TOOL_XYZ_M = (0.03, -0.02, 0.12)
TOOL_RPY_RAD = (0.4, -0.6, 1.1)
TOOL_NAME = "ft_sensor"
TRUTH = {"stiffness": K_ASYMMETRIC, "viscosity": B_ASYMMETRIC, "inertia": I_ARM}
JOINTS_TOPIC, SENSOR_TOPIC = "/lbr/joint_states", "/lbr/ft_sensor/wrench"
POSE_TOPIC, BASE_WRENCH_TOPIC = "/lbr/tool_pose", "/lbr/tool_wrench"
# two orders of the joints, each with a joint that is none of the arm's
ORDERS = (
    ["lbr_A3", "lbr_A1", "lbr_gripper", "lbr_A7", "lbr_A5", "lbr_A2", "lbr_A6", "lbr_A4"],
    ["lbr_A6", "lbr_gripper", "lbr_A2", "lbr_A4", "lbr_A1", "lbr_A7", "lbr_A3", "lbr_A5"],
)


def relative_difference(a, b):
    return np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b))


def joint_messages(stamps_ns, q_kuka, rng):
    """JointState dicts by name in ORDERS (the second half in the second order)."""
    messages = []
    for i, (stamp, q) in enumerate(zip(stamps_ns, q_kuka, strict=True)):
        names = ORDERS[0] if i < len(stamps_ns) // 2 else ORDERS[1]
        by_name = {f"lbr_A{j + 1}": q[j] for j in range(7)} | {"lbr_gripper": rng.uniform()}
        messages.append((stamp, joint_state_message(stamp, names, [by_name[n] for n in names])))
    return messages


def write_trial_bags(directory, *, fs_hz, force_offset_samples, seed):
    """Bag A (joints + tool-frame force, rosbags) and B (pose + base force, mcap-ros2) of one
    trial. The trial is computed at ``fs_hz``; joints and poses are every second sample, forces
    every second sample from ``force_offset_samples`` on (0: the same stamps, 1: halfway)."""
    T_flange_tool = rpy_transform(TOOL_XYZ_M, TOOL_RPY_RAD)
    trial = arm_trial(T_flange_tool, seed=seed, fs_hz=fs_hz)
    stamps = T0_NS + np.round(np.arange(len(trial["x"])) * 1e9 / fs_hz).astype(np.int64)
    motion = slice(0, None, 2)
    forces = slice(force_offset_samples, None, 2)
    R_base_tool = trial["T_base_tool"][:, :3, :3]
    force_tool = np.einsum("nji,nj->ni", R_base_tool, trial["force_base"])  # R^T F
    rng = np.random.default_rng(seed)
    torque = rng.standard_normal(force_tool.shape)  # ignored: only the force counts
    bag_a, bag_b = directory / "robot_bag", directory / "pose_bag.mcap"
    write_rosbags_messages(
        bag_a,
        {
            JOINTS_TOPIC: (
                "sensor_msgs/msg/JointState",
                joint_messages(stamps[motion], trial["q_kuka"][motion], rng),
            ),
            SENSOR_TOPIC: (
                "geometry_msgs/msg/WrenchStamped",
                [
                    (t, wrench_message(t, TOOL_NAME, f, m))
                    for t, f, m in zip(
                        stamps[forces], force_tool[forces], torque[forces], strict=True
                    )
                ],
            ),
        },
    )
    write_mcap_ros2_messages(
        bag_b,
        {
            POSE_TOPIC: (
                "geometry_msgs/msg/PoseStamped",
                [
                    (t, pose_message(t, "lbr_link_0", T))
                    for t, T in zip(stamps[motion], trial["T_base_tool"][motion], strict=True)
                ],
            ),
            BASE_WRENCH_TOPIC: (
                "geometry_msgs/msg/WrenchStamped",
                [
                    (t, wrench_message(t, "lbr_link_0", f))
                    for t, f in zip(stamps[forces], trial["force_base"][forces], strict=True)
                ],
            ),
        },
    )
    return bag_a, bag_b


ROBOT_CLI = [
    "--topics",
    f"joints={JOINTS_TOPIC}",
    f"force={SENSOR_TOPIC}",
    "--tool-xyz",
    *map(str, TOOL_XYZ_M),
    "--tool-rpy",
    *map(str, TOOL_RPY_RAD),
    "--tool-frame",
    TOOL_NAME,
]
POSE_TOPICS = {"displacement": POSE_TOPIC, "force": BASE_WRENCH_TOPIC}


@pytest.fixture(scope="module")
def same_stamp_bags(tmp_path_factory):
    return write_trial_bags(
        tmp_path_factory.mktemp("same"), fs_hz=500.0, force_offset_samples=0, seed=5
    )


def cli_report(bag, out_dir, *options):
    argv = [str(bag), "--out", str(out_dir), "--no-plots", "--quiet", *options]
    assert analysis_cli.main(argv) == 0
    return json.loads((out_dir / "report.json").read_text())


# --------------------------------------------------------------------------------- the contract
def test_a_robot_bag_gives_the_k_b_i_of_the_pose_bag_and_the_truth(same_stamp_bags, tmp_path):
    bag_a, bag_b = same_stamp_bags
    robot = cli_report(bag_a, tmp_path / "a", *ROBOT_CLI)
    pose = analyse(bag_b, topics=POSE_TOPICS, plots=False)
    assert robot["data_quality"]["frames"] == {
        "displacement_from": "joints",
        "displacement_point": "tool",
        "force_frame_id": TOOL_NAME,
        "force_frame": "tool",
        "tool": {"name": TOOL_NAME, "xyz_m": list(TOOL_XYZ_M), "rpy_rad": list(TOOL_RPY_RAD)},
    }
    assert set(robot["data_quality"]["topics"]) == {"joints", "force"}
    for name in MATRIX_NAMES:
        from_robot = np.array(robot["fit"][name]["value"])
        from_pose = getattr(pose.fit, name)
        # the same trial: the two bags differ by the kinematics only (DH vs URDF, ~1e-16 m)
        assert relative_difference(from_robot, from_pose) < 1e-6, name
        # near the truth (white force noise of 0.2 N)
        assert relative_difference(from_robot, TRUTH[name]) < 0.03, name


def test_the_robot_bag_signals_are_the_pose_bag_signals(same_stamp_bags):
    bag_a, bag_b = same_stamp_bags
    tool = ToolFrame(TOOL_NAME, TOOL_XYZ_M, TOOL_RPY_RAD)
    robot = bag_io.read_trial(
        bag_a,
        topics=bag_io.TrialTopics(displacement=None, joints=JOINTS_TOPIC, force=SENSOR_TOPIC),
        tool=tool,
    )
    pose = bag_io.read_trial(
        bag_b, topics=bag_io.TrialTopics(displacement=POSE_TOPIC, force=BASE_WRENCH_TOPIC)
    )
    assert robot.reference_m is None and robot.ground_truth is None
    assert robot.t0_ns == pose.t0_ns and robot.t_s.size == pose.t_s.size
    np.testing.assert_allclose(robot.rest_position_m, pose.rest_position_m, atol=1e-12)
    np.testing.assert_allclose(robot.displacement_m, pose.displacement_m, atol=1e-12)
    np.testing.assert_allclose(robot.force_n, pose.force_n, atol=1e-9)


def test_a_force_sensor_on_its_own_clock_is_turned_at_its_own_stamps(tmp_path):
    """Forces stamped halfway between joint states: the joints are interpolated to them.

    The two bags then differ by the orientation error of interpolating the joints linearly over
    4 ms, |q''| dt^2 / 8 ~ 1e-4 rad for the 20 Hz perturbation (measured: K 1.8e-4 relative, B and
    I 1e-5). Both fits are as far from the truth as each other (K about 25 %): the grid lies on
    the joint stamps and linear interpolation of the force halfway between its samples
    attenuates it by cos(2 pi f dt / 2), which the inertia's 24 kN/m at 20 Hz turns into a
    stiffness error; that is the resampling's, for any force topic, not the rotation's.
    """
    bag_a, bag_b = write_trial_bags(tmp_path, fs_hz=500.0, force_offset_samples=1, seed=6)
    robot = analyse(
        bag_a,
        topics={"joints": JOINTS_TOPIC, "force": SENSOR_TOPIC},
        tool=ToolFrame(TOOL_NAME, TOOL_XYZ_M, TOOL_RPY_RAD),
        plots=False,
    )
    pose = analyse(bag_b, topics=POSE_TOPICS, plots=False)
    assert robot.trial.t0_ns == T0_NS + 2_000_000  # the first force stamp
    for name in MATRIX_NAMES:
        from_robot, from_pose = robot.fit.matrices()[name], pose.fit.matrices()[name]
        assert relative_difference(from_robot, from_pose) < 1e-3, name


def test_without_an_offset_topic_the_offset_reference_says_why(same_stamp_bags, tmp_path, capsys):
    bag_a, _ = same_stamp_bags
    argv = [str(bag_a), "--out", str(tmp_path / "o"), "--no-plots", "--quiet", *ROBOT_CLI]
    assert analysis_cli.main([*argv, "--reference", "offset"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "reference topic /perturbation/offset is not in the bag" in err
    assert "the offset reference needs it" in err
    assert not (tmp_path / "o").exists()


def test_the_sample_trial_from_its_joint_states_is_its_pose(tmp_path):
    """The simulator's pose is the thesis's frame 7, 6.1 mm before KUKA's flange."""
    frame_7 = ToolFrame(xyz_m=(0.0, 0.0, -(0.126 - 0.1199)))
    joints = analyse(SAMPLE, topics={"joints": "/joint_states"}, tool=frame_7, plots=False)
    pose = analyse(SAMPLE, plots=False)
    np.testing.assert_allclose(joints.trial.displacement_m, pose.trial.displacement_m, atol=1e-12)
    for name in MATRIX_NAMES:
        np.testing.assert_allclose(
            joints.fit.matrices()[name], pose.fit.matrices()[name], rtol=1e-9
        )
    # at the flange itself the point is 6.1 mm further out: another displacement
    flange = bag_io.read_trial(
        SAMPLE, topics=bag_io.TrialTopics(displacement=None, joints="/joint_states")
    )
    offset_m = np.abs(flange.displacement_m - pose.trial.displacement_m).max()
    assert 1e-7 < offset_m < 0.0061
    assert "frames: displacement of the origin of the tool frame" in joints.summary_lines()[2]


# ------------------------------------------------------------------------------------ the pieces
def test_frame_poses_are_the_urdf_oracle_and_the_project_fk():
    rng = np.random.default_rng(7)
    lower = np.array([joint[5] for joint in URDF.revolute])
    upper = np.array([joint[6] for joint in URDF.revolute])
    q_kuka = rng.uniform(lower, upper, size=(300, 7))
    tool = ToolFrame("tcp", (0.01, -0.03, 0.15), (0.3, 0.2, -1.2))
    T_tool = urdf_frames(q_kuka, rpy_transform(tool.xyz_m, tool.rpy_rad))
    # the vectorised oracle is the oracle
    for q, T in zip(q_kuka[:10], T_tool[:10], strict=True):
        expected = URDF.link_poses(q)[EE_LINK] @ rpy_transform(tool.xyz_m, tool.rpy_rad)
        np.testing.assert_allclose(T, expected, atol=1e-12)
    np.testing.assert_allclose(tool.transform(), rpy_transform(tool.xyz_m, tool.rpy_rad))
    rotation, origin = robot_frames.frame_poses(q_kuka, tool.transform())
    np.testing.assert_allclose(rotation, T_tool[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(origin, T_tool[:, :3, 3], atol=1e-12)
    flange_rotation, flange_origin = robot_frames.frame_poses(q_kuka)
    for q, R, p in zip(q_kuka[:20], flange_rotation, flange_origin, strict=False):
        T = kinematics.forward_kinematics(kinematics.dh_from_kuka(q)) @ (
            kinematics.T_FLANGE_DH_TO_URDF
        )
        np.testing.assert_array_equal(R, T[:3, :3])
        np.testing.assert_allclose(p, T[:3, 3], atol=1e-15)
    with pytest.raises(ValueError, match=r"q_kuka must have shape \(n, 7\)"):
        robot_frames.frame_poses(q_kuka[:, :6])


def test_forces_turn_into_the_base_frame_and_joints_interpolate():
    R = np.array([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.eye(3)])
    forces = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(
        robot_frames.rotate_into_base(forces, R), [[-2.0, 1.0, 3.0], [1.0, 2.0, 3.0]]
    )
    stamps = np.array([10, 20, 30], np.int64)
    positions = np.array([[0.0, 1.0], [1.0, 3.0], [2.0, 5.0]])
    np.testing.assert_allclose(
        robot_frames.interpolate_joint_positions(stamps, positions, np.array([5, 15, 27, 40])),
        [[0.0, 1.0], [0.5, 2.0], [1.7, 4.4], [2.0, 5.0]],
    )


LBR = [f"lbr_A{i}" for i in range(1, 8)]


@pytest.mark.parametrize(
    "names, expected",
    [
        (list(kinematics.JOINT_NAMES), (0, 1, 2, 3, 4, 5, 6)),
        (ORDERS[0], (1, 5, 0, 7, 4, 6, 3)),
        ([f"A{i}" for i in range(7, 0, -1)], (6, 5, 4, 3, 2, 1, 0)),
        (["gripper_finger", *[f"robot1/joint_{i}" for i in range(1, 8)]], (1, 2, 3, 4, 5, 6, 7)),
        ([f"lbr_joint_{i}" for i in range(7)], (0, 1, 2, 3, 4, 5, 6)),  # older lbr stack
        ([*LBR, "lbr_A8", "gripper_joint_1"], (0, 1, 2, 3, 4, 5, 6)),
        (["shoulder", "elbow", "wrist"], "names no iiwa joint (['shoulder', 'elbow', 'wrist'])"),
        (["xjoint_1", "iiwa_joint1"], "names no iiwa joint"),
        (LBR[:6], "lacks joints ['lbr_A7']"),
        ([LBR[0], *LBR[2:], "lbr_gripper"], "lacks joints ['lbr_A2']"),
        (
            [*LBR, *kinematics.JOINT_NAMES],
            "names 2 sets of iiwa joints (lbr_AN, iiwa_joint_N): ambiguous",
        ),
        ([*LBR, "lbr_A3"], "joint 'lbr_A3' is named twice"),
    ],
)
def test_joints_are_found_by_name(names, expected):
    if isinstance(expected, tuple):
        assert robot_frames.joint_columns(names) == expected
    else:
        with pytest.raises(robot_frames.JointNameError) as caught:
            robot_frames.joint_columns(names)
        assert expected in str(caught.value)


TOOL = ToolFrame("ati_sensor", (0.0, 0.0, 0.05))


@pytest.mark.parametrize(
    "frame_id, tool, base_frames, kind",
    [
        ("iiwa_link_0", None, (), FrameKind.BASE),
        ("lbr_link_0", None, (), FrameKind.BASE),
        (kinematics.BASE_FRAME, None, (), FrameKind.BASE),
        ("world", None, ("world",), FrameKind.BASE),
        ("iiwa_link_ee", None, (), FrameKind.FLANGE),
        ("lbr_link_ee", TOOL, (), FrameKind.FLANGE),
        ("ati_sensor", TOOL, (), FrameKind.TOOL),
        ("ati_sensor", None, (), None),
        ("world", None, (), None),
        ("lbr_link_7", TOOL, (), None),
        ("", None, (), None),
    ],
)
def test_frames_are_known_by_name(frame_id, tool, base_frames, kind):
    assert robot_frames.classify_frame(frame_id, tool, base_frames) is kind


@pytest.mark.parametrize(
    "options, message",
    [
        ({"xyz_m": (0.0, 0.1)}, "xyz_m=(0.0, 0.1) must be 3 finite numbers"),
        ({"rpy_rad": (0.0, float("nan"), 0.0)}, "rpy_rad="),
        ({"name": "lbr_link_ee"}, "other than the base and flange"),
        ({"name": ""}, "other than the base and flange"),
    ],
)
def test_a_malformed_tool_frame_is_refused(options, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        ToolFrame(**options)


# ---------------------------------------------------------------------------- bad input, one line
N_SHORT = 300


def short_robot_bag(path, *, names=LBR, force_frame="lbr_link_ee", later_names=None):
    """A short bag of joint states and a wrench in ``force_frame`` (rosbags)."""
    stamps = T0_NS + np.arange(N_SHORT) * 4_000_000
    q = np.deg2rad([10.0, 35.0, -15.0, -75.0, 20.0, 50.0, 30.0])[: len(names)]
    joints = []
    for i, stamp in enumerate(stamps):
        message_names = later_names if later_names is not None and i > N_SHORT // 2 else names
        joints.append((stamp, joint_state_message(stamp, message_names, q[: len(message_names)])))
    frames = force_frame if isinstance(force_frame, tuple) else (force_frame,)
    wrenches = [
        (s, wrench_message(s, frames[i % len(frames)], (1.0, 2.0, 3.0)))
        for i, s in enumerate(stamps)
    ]
    write_rosbags_messages(
        path,
        {
            JOINTS_TOPIC: ("sensor_msgs/msg/JointState", joints),
            "/lbr/wrench": ("geometry_msgs/msg/WrenchStamped", wrenches),
        },
    )
    return path


def short_pose_bag(path, frame_id):
    x, force, _ = synthetic_trial(0, duration_s=N_SHORT / 250.0, fs_hz=250.0)
    stamps = T0_NS + np.arange(N_SHORT) * 4_000_000
    write_rosbags_bag(path, stamps, x, force, frame_id=frame_id)
    return path


ROBOT_TOPICS = ["--topics", f"joints={JOINTS_TOPIC}", "force=/lbr/wrench"]


@pytest.mark.parametrize(
    "bag_options, cli_options, expected",
    [
        (
            {"names": ["shoulder", "elbow", "wrist", "a", "b", "c", "d"]},
            ROBOT_TOPICS,
            "joints topic /lbr/joint_states: names no iiwa joint (['shoulder', 'elbow', 'wrist',"
            " 'a', 'b', 'c', 'd']); expected iiwa_joint_1..7 or lbr_A1..A7",
        ),
        (
            {"names": LBR[:6]},
            ROBOT_TOPICS,
            "joints topic /lbr/joint_states: lacks joints ['lbr_A7']",
        ),
        (
            {"later_names": LBR[1:]},
            ROBOT_TOPICS,
            "joints topic /lbr/joint_states: message 151: JointState lacks joints ['lbr_A1']",
        ),
        (
            {"force_frame": "world"},
            ROBOT_TOPICS,
            "force topic /lbr/wrench has frame_id 'world'; expected the base (<prefix>link_0: "
            "iiwa_link_0, lbr_link_0), the flange (<prefix>link_ee) or the tool frame "
            "(none given: tool name)",
        ),
        (
            {"force_frame": "ft_sensor"},
            [*ROBOT_TOPICS, "--tool-frame", "tcp"],
            "force topic /lbr/wrench has frame_id 'ft_sensor'; expected the base",
        ),
        (
            {"force_frame": ("lbr_link_ee", "lbr_link_0")},
            ROBOT_TOPICS,
            "force topic /lbr/wrench changes frame_id during the trial "
            "(['lbr_link_0', 'lbr_link_ee']); expected one frame",
        ),
        (
            {},
            ["--topics", f"joints={JOINTS_TOPIC}", f"force={JOINTS_TOPIC}"],
            "topic /lbr/joint_states: msgtype='sensor_msgs/msg/JointState' has no known 3-vector",
        ),
        (
            {},
            ["--topics", "joints=/lbr/wrench", "force=/lbr/wrench"],
            "joints topic /lbr/wrench has type geometry_msgs/msg/WrenchStamped; "
            "expected sensor_msgs/msg/JointState",
        ),
        (
            {},
            [*ROBOT_TOPICS, "--tool-xyz", "0", "0"],
            None,  # argparse: exit 2 by SystemExit
        ),
    ],
)
def test_bad_robot_bags_are_one_line_errors(bag_options, cli_options, expected, tmp_path, capsys):
    bag = short_robot_bag(tmp_path / "bag", **bag_options)
    argv = [str(bag), "--out", str(tmp_path / "out"), "--no-plots", "--quiet", *cli_options]
    if expected is None:
        with pytest.raises(SystemExit) as caught:
            analysis_cli.main(argv)
        assert caught.value.code == 2
        return
    assert analysis_cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("stiffness: error: ") and err.count("\n") == 1, err
    assert expected in err, err
    assert not (tmp_path / "out").exists()


def test_frames_of_pose_bags(tmp_path):
    in_flange = short_pose_bag(tmp_path / "flange", "lbr_link_ee")
    with pytest.raises(AnalysisError) as caught:
        analyse(in_flange, plots=False)
    assert isinstance(caught.value.__cause__, bag_io.UnknownFrameError)
    assert str(caught.value).endswith(
        "flange: displacement topic /iiwa/ee_pose has frame_id 'lbr_link_ee'; expected the base "
        "frame (<prefix>link_0: iiwa_link_0, lbr_link_0)"
    )
    world = short_pose_bag(tmp_path / "world", "world")
    with pytest.raises(bag_io.UnknownFrameError, match="frame_id 'world'; expected the base"):
        bag_io.read_trial(world)
    trial = bag_io.read_trial(world, base_frames=("world",))
    assert trial.quality.frames.force_frame == "base"
    assert trial.quality.frames.displacement_from == "pose"
    # a force in the flange frame beside a pose topic needs the joints to be turned
    stamps = T0_NS + np.arange(N_SHORT) * 4_000_000
    T = np.eye(4)
    write_rosbags_messages(
        tmp_path / "mixed",
        {
            "/pose": (
                "geometry_msgs/msg/PoseStamped",
                [(t, pose_message(t, "lbr_link_0", T)) for t in stamps],
            ),
            "/wrench": (
                "geometry_msgs/msg/WrenchStamped",
                [(t, wrench_message(t, "lbr_link_ee", (1.0, 0.0, 0.0))) for t in stamps],
            ),
        },
    )
    pose_and_flange = bag_io.TrialTopics(displacement="/pose", force="/wrench")
    with pytest.raises(bag_io.MissingTopicError, match="flange frame 'lbr_link_ee': turning it"):
        bag_io.read_trial(tmp_path / "mixed", topics=pose_and_flange)


def test_joint_states_decode_by_name_and_rotate_a_flange_force(tmp_path):
    from rosbags.highlevel import AnyReader

    bag = short_robot_bag(tmp_path / "bag", names=LBR[::-1])
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == JOINTS_TOPIC]
        raw = [message for _, _, message in reader.messages(connections=connections)]
    stamps, names, positions = bag_io.decode_joint_states(raw)
    assert names == tuple(LBR[::-1]) and positions.shape == (N_SHORT, 7)
    assert stamps[0] == T0_NS and np.all(np.diff(stamps) == 4_000_000)
    trial = bag_io.read_trial(
        bag, topics=bag_io.TrialTopics(displacement=None, joints=JOINTS_TOPIC, force="/lbr/wrench")
    )
    q = np.deg2rad([10.0, 35.0, -15.0, -75.0, 20.0, 50.0, 30.0])[::-1]  # written reversed
    T_flange = urdf_frames(q, np.eye(4))[0]
    np.testing.assert_allclose(trial.force_n, np.tile(T_flange[:3, :3] @ [1, 2, 3], (N_SHORT, 1)))
    np.testing.assert_allclose(trial.rest_position_m, T_flange[:3, 3], atol=1e-12)
