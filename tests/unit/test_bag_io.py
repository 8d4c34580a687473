"""stiffness_node.bag_io: bags from rosbags and mcap-ros2-support, the decoding of the signals
against the rosbags deserializer, uniform resampling and data quality, every bad-input error, and
the recovery of a bag whose recorder was killed (no metadata.yaml, .mcap cut at several offsets).
"""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from stiffness_synthetic import (
    ground_truth_json,
    synthetic_trial,
    write_mcap_ros2_file,
    write_rosbags_bag,
)

from stiffness_node import bag_io

T0_NS = 1_700_000_000_123_000_000
REST = np.array([0.5, 0.0, 0.6])
TS = get_typestore(Stores.ROS2_JAZZY)
SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "sample_trial"


def arrays(n=2500, fs_hz=500.0, seed=0):
    x, force, x_true = synthetic_trial(seed, duration_s=n / fs_hz, fs_hz=fs_hz, force_noise_n=0.5)
    t_ns = T0_NS + np.round(np.arange(n) * 1e9 / fs_hz).astype(np.int64)
    return t_ns, x + REST, force, x_true


@pytest.fixture(scope="module")
def rosbags_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "trial"
    t_ns, pos, force, offset = arrays()
    write_rosbags_bag(path, t_ns, pos, force, offset, ground_truth_json(tuple(REST)))
    return path, (t_ns, pos, force, offset)


@pytest.mark.parametrize("frame_id", ["", "a", "iiwa_link_0", "abcdefgh", "abcdefghijklm"])
@pytest.mark.parametrize("msgtype", sorted(bag_io.VECTOR_FIELDS))
def test_cdr_decoding_equals_rosbags(msgtype, frame_id):
    rng = np.random.default_rng(len(frame_id))
    cls = TS.types[msgtype]
    T = TS.types
    raws, expected = [], []
    for i in range(7):
        vec = rng.standard_normal(3)
        stamp = T["builtin_interfaces/msg/Time"](
            sec=int(1e9) + i, nanosec=int(rng.integers(0, 10**9))
        )
        header = T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
        v3 = T["geometry_msgs/msg/Vector3"](x=vec[0], y=vec[1], z=vec[2])
        point = T["geometry_msgs/msg/Point"](x=vec[0], y=vec[1], z=vec[2])
        if msgtype.endswith("PoseStamped"):
            msg = cls(
                header=header,
                pose=T["geometry_msgs/msg/Pose"](
                    position=point,
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.1, y=0.2, z=0.3, w=0.9),
                ),
            )
        elif msgtype.endswith("WrenchStamped"):
            msg = cls(header=header, wrench=T["geometry_msgs/msg/Wrench"](force=v3, torque=v3))
        elif msgtype.endswith("PointStamped"):
            msg = cls(header=header, point=point)
        else:
            msg = cls(header=header, vector=v3)
        raw = bytes(TS.serialize_cdr(msg, msgtype))
        decoded = TS.deserialize_cdr(raw, msgtype)
        raws.append(raw)
        expected.append((decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec, vec))
    stamps, values = bag_io.decode_vector_stamped(raws, msgtype)
    np.testing.assert_array_equal(stamps, [e[0] for e in expected])
    np.testing.assert_array_equal(values, [e[1] for e in expected])


def test_big_endian_and_other_layouts_are_decoded_too():
    msgtype = "geometry_msgs/msg/Vector3Stamped"
    T = TS.types
    raws = []
    for k, frame_id in enumerate(["f", "frame", ""]):
        msg = T[msgtype](
            header=T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=k), frame_id=frame_id
            ),
            vector=T["geometry_msgs/msg/Vector3"](x=1.0, y=2.0, z=float(k)),
        )
        raws.append(bytes(TS.serialize_cdr(msg, msgtype, little_endian=k != 1)))
    stamps, values = bag_io.decode_vector_stamped(raws, msgtype, TS)
    assert stamps.tolist() == [3_000_000_000, 3_000_000_001, 3_000_000_002]
    assert values.tolist() == [[1.0, 2.0, 0.0], [1.0, 2.0, 1.0], [1.0, 2.0, 2.0]]
    with pytest.raises(ValueError, match="no known 3-vector"):
        bag_io.decode_vector_stamped(raws, "sensor_msgs/msg/JointState")
    with pytest.raises(ValueError, match="not a serialized"):
        bag_io.decode_vector_stamped([raws[0][:-3]], msgtype)


def test_reads_a_rosbags_bag(rosbags_bag):
    path, (t_ns, pos, force, offset) = rosbags_bag
    trial = bag_io.read_trial(path)
    assert trial.quality.source == "rosbag2" and not trial.quality.recovered
    assert trial.sample_rate_hz == pytest.approx(500.0)
    assert trial.t0_ns == t_ns[0] and trial.t_s.size == t_ns.size
    np.testing.assert_allclose(trial.displacement_m, pos - REST, atol=1e-12)
    np.testing.assert_allclose(trial.force_n, force)
    np.testing.assert_allclose(trial.reference_m, offset)
    np.testing.assert_array_equal(trial.rest_position_m, REST)
    assert trial.ground_truth["stiffness"][0][0] == 300.0
    q = trial.quality.topics["displacement"]
    assert q.n_messages == t_ns.size and q.n_gaps == 0 and q.jitter_max_s < 1e-9


def test_reads_a_bare_mcap_from_mcap_ros2(tmp_path):
    t_ns, pos, force, _ = arrays(n=1500)
    path = tmp_path / "trial.mcap"
    write_mcap_ros2_file(path, t_ns, pos, force, ground_truth_json(tuple(REST)))
    trial = bag_io.read_trial(path)
    assert trial.quality.source == "mcap" and trial.reference_m is None
    np.testing.assert_allclose(trial.force_n, force)
    np.testing.assert_allclose(trial.displacement_m, pos - REST, atol=1e-12)


def test_jitter_and_gaps_are_resampled_and_reported(tmp_path):
    t_ns, pos, force, _ = arrays(n=2000)
    rng = np.random.default_rng(3)
    jittered = t_ns + rng.integers(-100_000, 100_000, t_ns.size)  # +-0.1 ms
    keep = np.ones(t_ns.size, bool)
    keep[1000:1010] = False  # a 22 ms gap
    write_rosbags_bag(
        tmp_path / "b",
        jittered[keep],
        pos[keep],
        force[keep],
        topics={"pose": "/robot/pose", "wrench": "/ft/wrench"},
    )
    trial = bag_io.read_trial(
        tmp_path / "b",
        topics=bag_io.TrialTopics(
            displacement="/robot/pose", force="/ft/wrench", reference=None, ground_truth=None
        ),
    )
    q = trial.quality.topics["force"]
    assert q.n_gaps == 1 and q.longest_gap_s == pytest.approx(0.022, abs=3e-4)
    assert 2e-5 < q.jitter_rms_s < 1e-4
    assert np.allclose(np.diff(trial.t_s), 1 / trial.sample_rate_hz)
    # resampled values are the straight line between neighbouring stamps
    i = 500
    t_query = int(round(trial.t_s[i] * 1e9))  # relative ns: float64 holds them exactly
    expected = np.interp(t_query, (jittered[keep] - trial.t0_ns).astype(float), force[keep][:, 0])
    assert trial.force_n[i, 0] == pytest.approx(expected, rel=1e-9)


def test_missing_topic_is_named(rosbags_bag):
    path, _ = rosbags_bag
    with pytest.raises(
        bag_io.MissingTopicError, match=r"trial: force topic /nope is not in the bag"
    ):
        bag_io.read_trial(path, topics=bag_io.TrialTopics(force="/nope"))
    with pytest.raises(bag_io.MissingTopicError, match="reference topic /perturbation/missing"):
        bag_io.read_trial(
            path,
            topics=bag_io.TrialTopics(reference="/perturbation/missing"),
            require_reference=True,
        )


def test_too_little_data_for_the_resolution(rosbags_bag):
    path, _ = rosbags_bag
    with pytest.raises(
        bag_io.InsufficientDataError, match=r"trial: topics /iiwa/ee_pose.*needs at least 100000"
    ):
        bag_io.read_trial(path, min_samples=100_000)


def test_non_monotonic_stamps_are_named(tmp_path):
    t_ns, pos, force, _ = arrays(n=300)
    t_ns[150] = t_ns[148]
    write_rosbags_bag(tmp_path / "b", t_ns, pos, force)
    with pytest.raises(
        bag_io.NonMonotonicStampsError, match=r"b: topic /iiwa/ee_pose: header stamps not strictly"
    ):
        bag_io.read_trial(tmp_path / "b")


def test_corrupt_files(tmp_path, rosbags_bag):
    not_mcap = tmp_path / "junk.mcap"
    not_mcap.write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(bag_io.CorruptBagError, match="junk.mcap: not an MCAP file"):
        bag_io.read_trial(not_mcap)
    empty_dir = tmp_path / "empty"
    empty_dir.mkdir()
    with pytest.raises(bag_io.CorruptBagError, match="empty: neither metadata.yaml"):
        bag_io.read_trial(empty_dir)
    with pytest.raises(bag_io.BagError, match="no such file"):
        bag_io.read_trial(tmp_path / "absent")
    # a complete file with garbage inside its data section
    src, _ = rosbags_bag
    bag = tmp_path / "garbled"
    shutil.copytree(src, bag)
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    data[100:400] = b"\xff" * 300
    mcap.write_bytes(bytes(data))
    with pytest.raises(bag_io.CorruptBagError, match="garbled"):
        bag_io.read_trial(bag)


@pytest.fixture
def killed_bag(tmp_path):
    """A 5000-sample bag (3 chunks of 1 MiB) as a killed recorder leaves it: no metadata.yaml."""
    t_ns, pos, force, offset = arrays(n=5000)
    bag = tmp_path / "killed"
    write_rosbags_bag(bag, t_ns, pos, force, offset, ground_truth_json(tuple(REST)))
    (bag / "metadata.yaml").unlink()
    return bag, next(bag.glob("*.mcap")), (t_ns, force)


@pytest.mark.parametrize("keep_fraction", [1.0, 0.95, 0.8, 0.7])
def test_killed_recorder_bag_is_recovered_to_the_last_complete_chunk(killed_bag, keep_fraction):
    bag, mcap, (t_ns, force) = killed_bag
    size = mcap.stat().st_size
    if keep_fraction < 1.0:
        with mcap.open("r+b") as f:
            f.truncate(int(size * keep_fraction))
    trial = bag_io.read_trial(bag)
    assert trial.quality.recovered and trial.quality.source == "recovered"
    rec = trial.quality.recovery
    assert 0 < rec.bytes_recovered <= mcap.stat().st_size and rec.complete_chunks >= 1
    n = trial.t_s.size
    # what was read is exact, and a cut loses at most the last chunk (1 MiB ~ 3000 messages here)
    np.testing.assert_allclose(trial.force_n, force[:n])
    assert trial.t0_ns == t_ns[0]
    if keep_fraction == 1.0:
        assert n == t_ns.size
    else:
        assert n >= t_ns.size * keep_fraction - 3500
    assert trial.ground_truth is not None
    assert any("recovered" in note for note in trial.quality.notes)


def test_truncated_file_without_recovery_or_complete_chunk(killed_bag, tmp_path):
    bag, mcap, _ = killed_bag
    with mcap.open("r+b") as f:
        f.truncate(mcap.stat().st_size // 2)
    bare = tmp_path / "cut.mcap"
    shutil.copy(mcap, bare)
    with pytest.raises(bag_io.TruncatedBagError, match="cut.mcap: file ends early"):
        bag_io.read_trial(bare, recover=False)
    with mcap.open("r+b") as f:
        f.truncate(5000)  # inside the first chunk: nothing can be recovered
    with pytest.raises(bag_io.TruncatedBagError, match="killed: no complete chunk"):
        bag_io.read_trial(bag)


def test_reading_a_trial_imports_no_rclpy_and_no_generated_messages():
    script = (
        "import sys\n"
        "from stiffness_node import bag_io\n"
        f"bag_io.read_trial({str(SAMPLE)!r})\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('rclpy', 'sensor_msgs', 'geometry_msgs', 'std_msgs', 'rosidl_parser')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "[]", out.stdout
