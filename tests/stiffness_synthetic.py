"""Test helpers for the stiffness analysis: a cross-coupled limb simulated independently of
stiffness_node (frequency-domain synthesis, exact derivatives), and bags written with rosbags
and with mcap-ros2-support."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# ground truth: the defaults
K_TRUE = np.array([[300.0, -60.0, 20.0], [-60.0, 150.0, 15.0], [20.0, 15.0, 200.0]])
B_TRUE = 0.05 * K_TRUE + 2.0 * np.eye(3)
I_TRUE = np.array([[1.5, -0.4, 0.05], [-0.4, 1.2, 0.0], [0.05, 0.0, 1.0]])
FRAME = "iiwa_link_0"


def band_limited_motion(n, fs_hz, rms_m, band_hz, rng):
    """Periodic random x (n, 3) with a flat spectrum in band_hz, and its exact v, a."""
    f = np.fft.rfftfreq(n, 1.0 / fs_hz)
    in_band = (f >= band_hz[0]) & (f <= band_hz[1])
    spectrum = (
        rng.standard_normal((f.size, 3)) + 1j * rng.standard_normal((f.size, 3))
    ) * in_band[:, None]
    jw = (2j * np.pi * f)[:, None]
    x, v, a = (np.fft.irfft(spectrum * jw**k, n=n, axis=0) for k in range(3))
    scale = rms_m / x.std(axis=0)
    return x * scale, v * scale, a * scale


def limb_force(x, v, a, inertia=I_TRUE, viscosity=B_TRUE, stiffness=K_TRUE):
    """Force of the hand on the robot, F = -(I a + B v + K x), arrays (n, 3)."""
    return -(a @ inertia.T + v @ viscosity.T + x @ stiffness.T)


def synthetic_trial(
    seed=0,
    duration_s=45.0,
    fs_hz=500.0,
    rms_m=1.5e-3,
    band_hz=(0.2, 20.0),
    force_noise_n=0.0,
    displacement_noise_m=0.0,
):
    """x_measured, F_measured (n, 3) and the true x (the 'commanded' reference) of a trial."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * fs_hz))
    x, v, a = band_limited_motion(n, fs_hz, rms_m, band_hz, rng)
    force = limb_force(x, v, a) + force_noise_n * rng.standard_normal((n, 3))
    x_measured = x + displacement_noise_m * rng.standard_normal((n, 3))
    return x_measured, force, x


def ground_truth_json(rest_position=(0.5, 0.0, 0.6)):
    return json.dumps(
        {
            "convention": (
                "F_hand_on_robot = -(I a + B v + K x), x = ee position - rest position, base frame"
            ),
            "inertia": I_TRUE.tolist(),
            "viscosity": B_TRUE.tolist(),
            "stiffness": K_TRUE.tolist(),
            "rest_position": list(rest_position),
            "force_noise_std": 0.5,
            "force_drift_std": 0.3,
            "position_noise_std": 0.0,
            "seed": 0,
            "period_s": 0.002,
            "extra_key": "ignored",
        }
    )


def write_rosbags_bag(
    path, t_ns, position, force, offset=None, ground_truth=None, *, frame_id=FRAME, topics=None
):
    """rosbag2 (version 9, MCAP) with PoseStamped, WrenchStamped, Vector3Stamped, String."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    topics = {
        "pose": "/iiwa/ee_pose",
        "wrench": "/iiwa/ee_wrench",
        "offset": "/perturbation/offset",
        "truth": "/sim_bridge/ground_truth",
        **(topics or {}),
    }
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Vector3, Point, Quat = (
        T["geometry_msgs/msg/Vector3"],
        T["geometry_msgs/msg/Point"],
        T["geometry_msgs/msg/Quaternion"],
    )
    Pose, PoseStamped = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/PoseStamped"]
    Wrench, WrenchStamped = T["geometry_msgs/msg/Wrench"], T["geometry_msgs/msg/WrenchStamped"]
    Vector3Stamped, String = T["geometry_msgs/msg/Vector3Stamped"], T["std_msgs/msg/String"]

    def header(stamp):
        return Header(
            stamp=Time(sec=int(stamp // 1_000_000_000), nanosec=int(stamp % 1_000_000_000)),
            frame_id=frame_id,
        )

    with Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c_pose = writer.add_connection(topics["pose"], PoseStamped.__msgtype__, typestore=ts)
        c_wrench = writer.add_connection(topics["wrench"], WrenchStamped.__msgtype__, typestore=ts)
        c_offset = (
            writer.add_connection(topics["offset"], Vector3Stamped.__msgtype__, typestore=ts)
            if offset is not None
            else None
        )
        if ground_truth is not None:
            c_truth = writer.add_connection(topics["truth"], String.__msgtype__, typestore=ts)
            writer.write(
                c_truth,
                int(t_ns[0]),
                ts.serialize_cdr(String(data=ground_truth), String.__msgtype__),
            )
        for i, stamp in enumerate(t_ns):
            stamp = int(stamp)
            pose = PoseStamped(
                header=header(stamp),
                pose=Pose(
                    position=Point(
                        x=float(position[i, 0]), y=float(position[i, 1]), z=float(position[i, 2])
                    ),
                    orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            )
            writer.write(c_pose, stamp, ts.serialize_cdr(pose, PoseStamped.__msgtype__))
            wrench = WrenchStamped(
                header=header(stamp),
                wrench=Wrench(
                    force=Vector3(
                        x=float(force[i, 0]), y=float(force[i, 1]), z=float(force[i, 2])
                    ),
                    torque=Vector3(x=0.0, y=0.0, z=0.0),
                ),
            )
            writer.write(c_wrench, stamp, ts.serialize_cdr(wrench, WrenchStamped.__msgtype__))
            if c_offset is not None:
                vec = Vector3Stamped(
                    header=header(stamp),
                    vector=Vector3(
                        x=float(offset[i, 0]), y=float(offset[i, 1]), z=float(offset[i, 2])
                    ),
                )
                writer.write(c_offset, stamp, ts.serialize_cdr(vec, Vector3Stamped.__msgtype__))


def write_mcap_ros2_file(path, t_ns, position, force, ground_truth=None, *, frame_id=FRAME):
    """A bare .mcap written with mcap-ros2-support (zstd chunks)."""
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with open(path, "wb") as f:
        writer = Writer(f)
        schemas = {
            name: writer.register_msgdef(name, ts.generate_msgdef(name, ros_version=2)[0])
            for name in (
                "geometry_msgs/msg/PoseStamped",
                "geometry_msgs/msg/WrenchStamped",
                "std_msgs/msg/String",
            )
        }
        if ground_truth is not None:
            writer.write_message(
                "/sim_bridge/ground_truth",
                schemas["std_msgs/msg/String"],
                {"data": ground_truth},
                log_time=int(t_ns[0]),
                publish_time=int(t_ns[0]),
            )
        for i, stamp in enumerate(t_ns):
            stamp = int(stamp)
            hdr = {
                "stamp": {"sec": stamp // 1_000_000_000, "nanosec": stamp % 1_000_000_000},
                "frame_id": frame_id,
            }
            writer.write_message(
                "/iiwa/ee_pose",
                schemas["geometry_msgs/msg/PoseStamped"],
                {
                    "header": hdr,
                    "pose": {
                        "position": dict(zip("xyz", map(float, position[i]), strict=True)),
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    },
                },
                log_time=stamp,
                publish_time=stamp,
            )
            writer.write_message(
                "/iiwa/ee_wrench",
                schemas["geometry_msgs/msg/WrenchStamped"],
                {
                    "header": hdr,
                    "wrench": {
                        "force": dict(zip("xyz", map(float, force[i]), strict=True)),
                        "torque": {"x": 0.0, "y": 0.0, "z": 0.0},
                    },
                },
                log_time=stamp,
                publish_time=stamp,
            )
        writer.finish()


# --------------------------------------------------------------------------------------------
# a trial seen by a real robot: joint states, a tool frame, a force sensor in that frame

#: cross-coupled and asymmetric: a transposed or sign-flipped K, B or I shows
K_ASYMMETRIC = np.array([[300.0, -60.0, 20.0], [-25.0, 150.0, 15.0], [45.0, -5.0, 200.0]])
B_ASYMMETRIC = 0.05 * K_ASYMMETRIC + np.array([[2.0, 0.0, 0.5], [-0.5, 2.0, 0.0], [0.0, 0.3, 2.0]])
I_ARM = I_TRUE
#: a pose in front of the robot, KUKA convention [deg]
Q_NOMINAL_KUKA_DEG = (10.0, 35.0, -15.0, -75.0, 20.0, 50.0, 30.0)


def urdf_frames(q_kuka, T_flange_frame):
    """T_base_frame (n, 4, 4) of a frame fixed to the URDF's iiwa_link_ee at joints (n, 7).

    The chain of the URDF oracle (its parsed joint origins and axes, KUKA's convention), here
    vectorised over samples: ``UrdfChain.link_poses`` evaluated sample by sample, with
    Rodrigues' formula for every revolute joint (tests check the two agree).
    """
    from urdf_oracle import URDF

    q_kuka = np.atleast_2d(np.asarray(q_kuka, dtype=float))
    n = q_kuka.shape[0]
    T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    q_columns = iter(q_kuka.T)
    for _name, joint_type, origin, axis, _child, _lower, _upper in URDF.joints:
        T = T @ origin
        if joint_type in ("revolute", "continuous"):
            angle = next(q_columns)
            k = axis / np.linalg.norm(axis)
            kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            turn = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
            turn[:, :3, :3] = (
                np.eye(3)
                + np.sin(angle)[:, None, None] * kx
                + (1 - np.cos(angle))[:, None, None] * (kx @ kx)
            )
            T = T @ turn
    return T @ np.asarray(T_flange_frame, dtype=float)


def rpy_transform(xyz, rpy):
    """4x4 transform of a URDF origin (xyz, rpy): the oracle's own rpy convention."""
    from urdf_oracle import _rpy_matrix

    T = np.eye(4)
    T[:3, :3] = _rpy_matrix(*rpy)
    T[:3, 3] = xyz
    return T


def arm_trial(
    T_flange_tool,
    *,
    seed=0,
    duration_s=30.0,
    fs_hz=250.0,
    rms_m=1.5e-3,
    band_hz=(0.2, 20.0),
    wrist_turn_rad=0.4,
    wrist_cycles=3,
    force_noise_n=0.2,
    inertia=I_ARM,
    viscosity=B_ASYMMETRIC,
    stiffness=K_ASYMMETRIC,
):
    """A hand on a tool of the iiwa, computed with the URDF oracle only (no project code).

    The joints move the tool origin by a band-limited random displacement (mapped to joints by
    the oracle's position Jacobian at the nominal pose) while A7 turns the wrist slowly by
    ``wrist_turn_rad`` (``wrist_cycles`` periods over the trial), so the tool frame turns far.
    Everything is periodic over the trial, so the tool origin's velocity and acceleration are
    exact spectral derivatives. Returns a dict: ``q_kuka`` (n, 7), ``T_base_tool`` (n, 4, 4),
    ``force_base`` (n, 3) the force of the hand on the robot ``-(I a + B v + K x)`` plus white
    noise, base frame, ``x`` (n, 3) the tool origin minus its mean.
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * fs_hz))
    q_nominal = np.deg2rad(Q_NOMINAL_KUKA_DEG)
    T_flange_tool = np.asarray(T_flange_tool, dtype=float)

    def tool_origin(q):
        return urdf_frames(q, T_flange_tool)[0, :3, 3]

    step = 1e-6
    jacobian = np.stack(
        [
            (tool_origin(q_nominal + step * e) - tool_origin(q_nominal - step * e)) / (2 * step)
            for e in np.eye(7)
        ],
        axis=1,
    )
    x_wanted, _, _ = band_limited_motion(n, fs_hz, rms_m, band_hz, rng)
    q_kuka = q_nominal + x_wanted @ np.linalg.pinv(jacobian).T
    t = np.arange(n) / fs_hz
    q_kuka[:, 6] += wrist_turn_rad * np.sin(2 * np.pi * wrist_cycles * t / duration_s)
    T_base_tool = urdf_frames(q_kuka, T_flange_tool)
    position = T_base_tool[:, :3, 3]
    # exact derivatives of the periodic trajectory
    f = np.fft.rfftfreq(n, 1.0 / fs_hz)
    jw = (2j * np.pi * f)[:, None]
    spectrum = np.fft.rfft(position - position.mean(axis=0), axis=0)
    x, v, a = (np.fft.irfft(spectrum * jw**k, n=n, axis=0) for k in range(3))
    force = limb_force(x, v, a, inertia, viscosity, stiffness)
    force += force_noise_n * rng.standard_normal((n, 3))
    return {"q_kuka": q_kuka, "T_base_tool": T_base_tool, "force_base": force, "x": x}


def _stamp(stamp_ns):
    stamp_ns = int(stamp_ns)
    return {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}


def joint_state_message(stamp_ns, names, positions, frame_id=""):
    """A sensor_msgs/JointState as a dict (velocity and effort as a driver fills them)."""
    return {
        "header": {"stamp": _stamp(stamp_ns), "frame_id": frame_id},
        "name": list(names),
        "position": [float(p) for p in positions],
        "velocity": [0.0] * len(names),
        "effort": [0.0] * len(names),
    }


def wrench_message(stamp_ns, frame_id, force, torque=(0.0, 0.0, 0.0)):
    """A geometry_msgs/WrenchStamped as a dict."""
    return {
        "header": {"stamp": _stamp(stamp_ns), "frame_id": frame_id},
        "wrench": {
            "force": dict(zip("xyz", map(float, force), strict=True)),
            "torque": dict(zip("xyz", map(float, torque), strict=True)),
        },
    }


def pose_message(stamp_ns, frame_id, T):
    """A geometry_msgs/PoseStamped of a 4x4 pose as a dict (quaternion by scipy)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()
    return {
        "header": {"stamp": _stamp(stamp_ns), "frame_id": frame_id},
        "pose": {
            "position": dict(zip("xyz", map(float, np.asarray(T)[:3, 3]), strict=True)),
            "orientation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)},
        },
    }


def _rosbags_message(ts, msgtype, value):
    """A rosbags message object of ``msgtype`` from nested dicts and lists."""
    cls = ts.types[msgtype]
    fields = {}
    for name, (kind, detail) in ts.fielddefs[msgtype][1]:
        item = value[name]
        if kind == 2:  # a nested message
            fields[name] = _rosbags_message(ts, detail, item)
        elif kind == 4 and detail[0][0] == 1 and detail[0][1][0] in ("float64", "float32"):
            fields[name] = np.asarray(item, dtype=np.float64)
        else:
            fields[name] = item
    return cls(**fields)


def write_rosbags_messages(path, streams):
    """A rosbag2 directory (MCAP) written with rosbags: ``{topic: (msgtype, [(t_ns, dict)])}``.

    Log time = header stamp; messages are written in time order across topics.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {
            topic: writer.add_connection(topic, msgtype, typestore=ts)
            for topic, (msgtype, _) in streams.items()
        }
        ordered = sorted(
            (int(t_ns), topic, value)
            for topic, (_, messages) in streams.items()
            for t_ns, value in messages
        )
        for t_ns, topic, value in ordered:
            msgtype = streams[topic][0]
            raw = ts.serialize_cdr(_rosbags_message(ts, msgtype, value), msgtype)
            writer.write(connections[topic], t_ns, raw)


def write_mcap_ros2_messages(path, streams):
    """A bare .mcap written with mcap-ros2-support: ``{topic: (msgtype, [(t_ns, dict)])}``."""
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with open(path, "wb") as f:
        writer = Writer(f)
        schemas = {
            msgtype: writer.register_msgdef(msgtype, ts.generate_msgdef(msgtype, ros_version=2)[0])
            for msgtype, _ in streams.values()
        }
        ordered = sorted(
            (int(t_ns), topic, value)
            for topic, (_, messages) in streams.items()
            for t_ns, value in messages
        )
        for t_ns, topic, value in ordered:
            writer.write_message(
                topic, schemas[streams[topic][0]], value, log_time=t_ns, publish_time=t_ns
            )
        writer.finish()
