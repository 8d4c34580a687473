"""Message conversions, named QoS profiles and diagnostics for the nodes.

Everything here converts between ROS messages and numpy arrays and holds no robot logic, so the
simulator and the recorder reuse it. Times are integer nanoseconds; poses are 4x4
``T_frame_child``; quaternions ``(x, y, z, w)``.

Serialized messages (templates to publish as bytes, values read in place from ``raw=True`` takes)
are :mod:`iiwa_common.cdr`'s; taking messages without an executor is
:mod:`iiwa_common.direct_take`'s.
"""

from __future__ import annotations

import array
from typing import Any, Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseStamped
from numpy.typing import NDArray
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from .cdr import joint_positions_by_name
from .kinematics import matrix_to_quaternion, quaternion_to_matrix

__all__ = [
    "REALTIME_QOS",
    "RELIABLE_REALTIME_QOS",
    "RECORDER_QOS",
    "DIAGNOSTICS_QOS",
    "realtime_qos",
    "ns_to_stamp",
    "stamp_to_ns",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "pose_to_arrays",
    "pose_to_matrix",
    "matrix_to_pose",
    "pose_stamped",
    "point_to_array",
    "joint_state",
    "joint_positions",
    "float64_multi_array",
    "diagnostic_array",
]

# --------------------------------------------------------------------------------------------- QoS
_RELIABILITY = {
    "best_effort": ReliabilityPolicy.BEST_EFFORT,
    "reliable": ReliabilityPolicy.RELIABLE,
}


def realtime_qos(reliability: str = "best_effort", depth: int = 1) -> QoSProfile:
    """Keep-last volatile QoS of a real-time stream (``reliability``: best_effort, reliable)."""
    if reliability not in _RELIABILITY:
        raise ValueError(f"{reliability=} must be one of {sorted(_RELIABILITY)}")
    if depth < 1:
        raise ValueError(f"{depth=} must be >= 1")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=_RELIABILITY[reliability],
        durability=DurabilityPolicy.VOLATILE,
    )


#: Real-time streams (targets, commands, joint states): a stale sample is worthless.
REALTIME_QOS = realtime_qos("best_effort")
#: The same stream where every sample counts (e.g. a reliable driver link).
RELIABLE_REALTIME_QOS = realtime_qos("reliable")
#: Recorder: reliable with a deep queue, taken in batches; nothing may be dropped.
RECORDER_QOS = realtime_qos("reliable", depth=1000)
#: Diagnostics at 1-10 Hz.
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE
)


# -------------------------------------------------------------------------------------------- time
def stamp_to_ns(stamp: Time) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(t_ns: int) -> Time:
    """builtin_interfaces/Time of integer nanoseconds (>= 0)."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


# ------------------------------------------------------------------------------------------- poses
def pose_to_arrays(pose: Pose) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(position (3,) [m], quaternion (4,) (x, y, z, w))`` of a Pose, unchecked (NaN stays)."""
    p, o = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w])


def pose_to_matrix(pose: Pose) -> NDArray[np.float64]:
    """4x4 transform of a Pose; the quaternion is normalised (``ValueError`` if it cannot be)."""
    position, quaternion = pose_to_arrays(pose)
    if not np.all(np.isfinite(position)):
        raise ValueError(f"position {position!r} is not finite")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(quaternion)
    T[:3, 3] = position
    return T


def matrix_to_pose(T: NDArray[np.float64]) -> Pose:
    """Pose of a 4x4 transform (quaternion with w >= 0)."""
    x, y, z, w = matrix_to_quaternion(T[:3, :3])
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(x),
        float(y),
        float(z),
        float(w),
    )
    return pose


def pose_stamped(T: NDArray[np.float64], frame_id: str, stamp_ns: int) -> PoseStamped:
    """PoseStamped of a 4x4 transform ``T_frame_child`` in ``frame_id``."""
    msg = PoseStamped()
    msg.header.frame_id = frame_id
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.pose = matrix_to_pose(T)
    return msg


def point_to_array(point: Point) -> NDArray[np.float64]:
    """(3,) array [m] of a Point, unchecked."""
    return np.array([point.x, point.y, point.z])


# ------------------------------------------------------------------------------------------ joints
def joint_state(
    names: Sequence[str], positions: NDArray[np.float64], stamp_ns: int, frame_id: str = ""
) -> JointState:
    """JointState with ``names`` and ``positions`` [rad] (no velocities or efforts)."""
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = array.array("d", np.asarray(positions, dtype=np.float64).tobytes())
    return msg


def joint_positions(msg: JointState, names: Sequence[str]) -> NDArray[np.float64]:
    """Positions [rad] of ``names`` from a JointState whose joints may come in any order.

    Raises
    ------
    ValueError
        If a joint of ``names`` is missing, a name appears twice, or names and positions differ
        in length.
    """
    return joint_positions_by_name(msg.name, msg.position, names)


def float64_multi_array(values: NDArray[np.float64]) -> Float64MultiArray:
    """Float64MultiArray of ``values``, no layout: what ros2_control's forward controller takes."""
    msg = Float64MultiArray()
    msg.data = array.array("d", np.asarray(values, dtype=np.float64).tobytes())
    return msg


# ------------------------------------------------------------------------------------- diagnostics
_LEVELS = {
    "OK": DiagnosticStatus.OK,
    "WARN": DiagnosticStatus.WARN,
    "ERROR": DiagnosticStatus.ERROR,
    "STALE": DiagnosticStatus.STALE,
}


def diagnostic_array(
    stamp_ns: int, name: str, hardware_id: str, level: str, message: str, values: Mapping[str, Any]
) -> DiagnosticArray:
    """DiagnosticArray with one status; ``level``: OK, WARN, ERROR or STALE; values as strings."""
    status = DiagnosticStatus(
        level=_LEVELS[level], name=name, message=message, hardware_id=hardware_id
    )
    status.values = [
        KeyValue(key=str(key), value=f"{value:.6g}" if isinstance(value, float) else str(value))
        for key, value in values.items()
    ]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg
