"""Message conversions, named QoS profiles and direct (executor-free) message taking for the nodes.

Everything here converts between ROS messages and numpy arrays and holds no robot logic, so the
simulator and the recorder reuse it. Times are integer nanoseconds; poses are 4x4 ``T_frame_child``;
quaternions ``(x, y, z, w)``.

Taking messages without the executor
------------------------------------
A ``SingleThreadedExecutor`` wake-up costs about 0.5 ms of CPU here (FEASIBILITY.md, section 8),
so the 1 kHz paths run in their own threads and take messages directly, the way rclpy's executor
does internally (``executors.py``, ``_take_subscription``)::

    with sub.handle:
        msg_info = sub.handle.take_message(sub.msg_type, sub.raw)   # (msg, info) or None

``info`` is a dict with ``source_timestamp`` and ``received_timestamp`` [ns, system clock],
``publication_sequence_number`` and ``reception_sequence_number``. Subscriptions used this way are
created with a no-op callback and must not be spun by an executor as well (it would take the
messages first: put them in a :class:`DirectTakeCallbackGroup`); :func:`take_newest` and
:func:`take_all` wrap this; :class:`SubscriptionWaiter` blocks a thread until a message is there.
"""
from __future__ import annotations

import array
from typing import Any, Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseStamped
from numpy.typing import NDArray
from rclpy.callback_groups import CallbackGroup
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from .kinematics import matrix_to_quaternion, quaternion_to_matrix

__all__ = [
    "REALTIME_QOS", "RELIABLE_REALTIME_QOS", "RECORDER_QOS", "DIAGNOSTICS_QOS", "realtime_qos",
    "ns_to_stamp", "stamp_to_ns", "quaternion_to_matrix", "matrix_to_quaternion",
    "pose_to_arrays", "pose_to_matrix", "matrix_to_pose", "pose_stamped", "point_to_array",
    "joint_state", "joint_positions", "float64_multi_array", "diagnostic_array",
    "DirectTakeCallbackGroup", "take_newest", "take_all", "SubscriptionWaiter",
]

# ------------------------------------------------------------------------------------------ QoS
#: Real-time streams (targets, commands, joint states): a stale sample is worthless.
REALTIME_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)
#: The same stream where every sample counts (e.g. a reliable driver link).
RELIABLE_REALTIME_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                   reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: Recorder: reliable with a deep queue, taken in batches; nothing may be dropped.
RECORDER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
#: Diagnostics at 1-10 Hz.
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)

_RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}


def realtime_qos(reliability: str = "best_effort", depth: int = 1) -> QoSProfile:
    """Keep-last, volatile profile for a real-time stream; ``reliability`` 'best_effort' or 'reliable'."""
    if reliability not in _RELIABILITY:
        raise ValueError(f"{reliability=} must be one of {sorted(_RELIABILITY)}")
    if depth < 1:
        raise ValueError(f"{depth=} must be >= 1")
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=_RELIABILITY[reliability],
                      durability=DurabilityPolicy.VOLATILE)


# ------------------------------------------------------------------------------------------ time
def stamp_to_ns(stamp: Time) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(t_ns: int) -> Time:
    """builtin_interfaces/Time of integer nanoseconds (>= 0)."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


# ------------------------------------------------------------------------------------------ poses
def pose_to_arrays(pose: Pose) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(position (3,) [m], quaternion (4,) (x, y, z, w))`` of a Pose, unchecked (may hold NaN)."""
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
        float(x), float(y), float(z), float(w))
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
def joint_state(names: Sequence[str], positions: NDArray[np.float64], stamp_ns: int,
                frame_id: str = "") -> JointState:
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
    if len(msg.position) != len(msg.name):
        raise ValueError(f"JointState has {len(msg.name)} names but {len(msg.position)} positions")
    positions = np.asarray(msg.position, dtype=np.float64)
    if list(msg.name) == list(names):
        return positions.copy()
    index = {name: i for i, name in enumerate(msg.name)}
    if len(index) != len(msg.name):
        raise ValueError(f"JointState names a joint twice: {list(msg.name)}")
    missing = [name for name in names if name not in index]
    if missing:
        raise ValueError(f"JointState lacks joints {missing}")
    return positions[[index[name] for name in names]]


def float64_multi_array(values: NDArray[np.float64]) -> Float64MultiArray:
    """Float64MultiArray with ``values`` (no layout: what ros2_control's forward command controller takes)."""
    msg = Float64MultiArray()
    msg.data = array.array("d", np.asarray(values, dtype=np.float64).tobytes())
    return msg


# ------------------------------------------------------------------------------------------ diagnostics
_LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN, "ERROR": DiagnosticStatus.ERROR,
           "STALE": DiagnosticStatus.STALE}


def diagnostic_array(stamp_ns: int, name: str, hardware_id: str, level: str, message: str,
                     values: Mapping[str, Any]) -> DiagnosticArray:
    """DiagnosticArray with one status; ``level`` 'OK', 'WARN', 'ERROR' or 'STALE'; values as strings."""
    status = DiagnosticStatus(level=_LEVELS[level], name=name, message=message, hardware_id=hardware_id)
    status.values = [KeyValue(key=str(key), value=f"{value:.6g}" if isinstance(value, float) else str(value))
                     for key, value in values.items()]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


# ------------------------------------------------------------------------------------------ taking
class DirectTakeCallbackGroup(CallbackGroup):
    """Callback group no executor waits on or runs: its subscriptions are taken directly.

    Executors gather only entities whose group ``can_execute`` (rclpy ``executors.py``), so a
    subscription in this group costs the executor nothing and its messages stay queued for
    :func:`take_newest` / :func:`take_all`.
    """

    def can_execute(self, entity: Any) -> bool:
        return False

    def beginning_execution(self, entity: Any) -> bool:
        return False

    def ending_execution(self, entity: Any) -> None:
        pass


def take_all(sub: Subscription, max_messages: int | None = None) -> list[tuple[Any, dict[str, Any]]]:
    """Take every queued message of ``sub`` without an executor: ``[(msg, info), ...]``, oldest first.

    ``max_messages`` bounds one call under a flood. Raises ``rclpy.exceptions.InvalidHandle`` if the
    subscription was destroyed.
    """
    taken = []
    with sub.handle:
        while max_messages is None or len(taken) < max_messages:
            msg_info = sub.handle.take_message(sub.msg_type, sub.raw)
            if msg_info is None:
                break
            taken.append(msg_info)
    return taken


def take_newest(sub: Subscription) -> tuple[Any, dict[str, Any]] | None:
    """Drain ``sub`` and return only the newest ``(msg, info)``, or None if nothing was queued."""
    newest = None
    with sub.handle:
        while True:
            msg_info = sub.handle.take_message(sub.msg_type, sub.raw)
            if msg_info is None:
                return newest
            newest = msg_info


class SubscriptionWaiter:
    """Block the calling thread until a subscription has a message (an rcl wait set, no executor).

    The wait releases the GIL and returns as soon as DDS delivers, or after the timeout. Use it
    from one thread only, and stop that thread before the subscription is destroyed.
    """

    def __init__(self, sub: Subscription, context: Any) -> None:
        self._sub = sub
        self._wait_set = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, context.handle)

    def wait(self, timeout_s: float) -> None:
        """Return when the subscription has data or after ``timeout_s`` [s]."""
        wait_set = self._wait_set
        wait_set.clear_entities()
        with self._sub.handle:  # held across the wait: the subscription cannot be destroyed under it
            wait_set.add_subscription(self._sub.handle)
            wait_set.wait(max(0, int(timeout_s * 1e9)))
