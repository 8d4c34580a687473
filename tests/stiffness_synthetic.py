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
