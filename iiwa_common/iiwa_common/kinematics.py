"""Kinematics of the KUKA LBR iiwa 14 R820: DH model, forward kinematics, Jacobians, elbow point.

The hot functions are numba kernels (``cache=True``) on the model's arrays, so that a Python node
can solve IK every FRI cycle; the public functions wrap them. The module imports no rclpy.

Notes
-----
* Standard Denavit-Hartenberg as in the thesis (Table 2.1):
  ``T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, ``T_base_ee = T_1 ... T_7``. Joint ``i`` turns
  about the z axis of frame ``i - 1``.
* Frame 0 is the robot base ``iiwa_link_0``; frame 7 is the thesis's end-effector frame plus the
  tool length ``L_EE`` along its z axis. The nodes' end effector is KUKA's flange ``iiwa_link_ee``
  plus a tool (:func:`iiwa14_flange_model`). ``q = 0`` is the arm straight up.
* Angles in radians, lengths in metres (REP 103).
* Joint angles here are in the *DH convention of the thesis table*. KUKA's controller, its URDF
  and every joint topic of this project use *KUKA's convention*; :func:`kuka_from_dh` and
  :func:`dh_from_kuka` convert. ``q_dh = KUKA_JOINT_SIGN * q_kuka`` with signs
  ``[1, -1, 1, -1, 1, -1, 1]`` and no offsets: with the thesis's alpha signs joints 2, 4 and 6
  turn the other way than on the robot (positive A2 and A6 tilt the arm towards base +x,
  positive A4 towards -x). The base ``iiwa_link_0`` is DH frame 0. KUKA's flange
  ``iiwa_link_ee`` lies 0.126 m past the wrist centre, the thesis's frame 7 0.1199 m:
  ``T_base_ee(URDF, q_kuka) = forward_kinematics(dh_from_kuka(q_kuka)) @ T_FLANGE_DH_TO_URDF``
  with ``T_FLANGE_DH_TO_URDF = Tz(FLANGE_OFFSET_M)``, 0.0061 m (a tool length of that much puts
  frame 7 on KUKA's flange: :func:`iiwa14_flange_model`). Checked against an iiwa 14 URDF in
  ``tests/unit/test_kuka_convention.py``.
  The thesis's elbow formula (eq. 3.21) holds for KUKA's q1, q2; with DH angles the elbow is
  ``[-l2 s2 c1, -l2 s2 s1, l1 + l2 c2]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

N_JOINTS = 7
JOINT_NAMES: tuple[str, ...] = tuple(f"iiwa_joint_{i + 1}" for i in range(N_JOINTS))
BASE_FRAME = "iiwa_link_0"
EE_FRAME = "iiwa_link_ee"
ELBOW_FRAME_INDEX = 3  # the elbow point is the origin of DH frame 3 (on the axis of joint 4)
# only q1, q2 move the elbow: joint 3 turns about the upper arm, which passes through it
ELBOW_MOVING_JOINTS = 2

# One row per joint: a [m], alpha [deg], d [m], joint limit +- [deg] (Table 5.1),
# velocity limit [deg/s] (KUKA LBR iiwa 14 R820 data sheet).
IIWA14_DH_TABLE = np.array(
    [
        # a    alpha   d       limit  v_max
        [0.0, 90.0, 0.36, 170.0, 85.0],
        [0.0, -90.0, 0.0, 120.0, 85.0],
        [0.0, -90.0, 0.42, 170.0, 100.0],
        [0.0, 90.0, 0.0, 120.0, 75.0],
        [0.0, 90.0, 0.40, 170.0, 130.0],
        [0.0, -90.0, 0.0, 120.0, 135.0],
        [0.0, 0.0, 0.1199, 175.0, 135.0],
    ]
)

# A quaternion whose norm is below this cannot be normalised meaningfully.
MIN_QUATERNION_NORM = 1e-6

# Sign s_i with q_dh_i = s_i * q_kuka_i (no offsets: in both conventions q = 0 is straight up).
KUKA_JOINT_SIGN = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
KUKA_JOINT_SIGN.flags.writeable = False
#: KUKA's flange iiwa_link_ee lies this far past the thesis's frame 7 along its z axis [m]:
#: 0.126 - 0.1199 m.
FLANGE_OFFSET_M = 0.0061
# Pose of KUKA's flange link iiwa_link_ee in DH frame 7 (tool length 0).
T_FLANGE_DH_TO_URDF = np.eye(4)
T_FLANGE_DH_TO_URDF[2, 3] = FLANGE_OFFSET_M
T_FLANGE_DH_TO_URDF.flags.writeable = False


#: A (7,) float64 array, one entry per joint.
JointVector = NDArray[np.float64]


def _frozen(values) -> NDArray[np.float64]:
    array = np.array(values, dtype=np.float64)
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)  # identity hash: models are shared, never compared by value
class RobotModel:
    """Immutable DH model of a 7-joint zero-offset serial arm (all a = 0, like the iiwa).

    Attributes
    ----------
    a, alpha, d : (7,) arrays
        DH parameters [m, rad, m]; ``d[6]`` includes the tool length.
    q_min, q_max : (7,) arrays
        Joint limits [rad] (already shrunk by any margin the model was built with).
    v_max : (7,) array
        Joint velocity limits [rad/s].
    tool_length_m : float
        Tool length ``L_EE`` [m] added to ``d[6]``.
    name : str
        Name of the model.
    cos_alpha, sin_alpha : (7,) arrays
        ``cos(alpha)``, ``sin(alpha)`` rounded to 15 digits, so that the +-90 deg twists give
        exact zeros (derived, not arguments).

    Raises
    ------
    ValueError
        If an array is not (7,), an ``a`` is not 0, ``q_min >= q_max`` or ``v_max <= 0``.
    """

    a: JointVector
    alpha: JointVector
    d: JointVector
    q_min: JointVector
    q_max: JointVector
    v_max: JointVector
    tool_length_m: float = 0.0
    name: str = "iiwa14"
    cos_alpha: JointVector = field(init=False, repr=False)
    sin_alpha: JointVector = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("a", "alpha", "d", "q_min", "q_max", "v_max"):
            array = _frozen(getattr(self, name))
            if array.shape != (N_JOINTS,):
                raise ValueError(f"{name} must have shape ({N_JOINTS},), got {array.shape}")
            object.__setattr__(self, name, array)
        if np.any(self.a != 0.0):
            # the elbow point and its Jacobian (q1, q2 only) rely on it, like the iiwa
            raise ValueError(f"this kinematics is for zero-offset arms (a = 0), got {self.a=}")
        if not np.all(self.q_min < self.q_max):
            raise ValueError(
                f"joint limits must satisfy q_min < q_max, got {self.q_min=} {self.q_max=}"
            )
        if not np.all(self.v_max > 0):
            raise ValueError(f"velocity limits must be positive, got {self.v_max=}")
        # exact zeros for the +-90 deg twists keep q = 0 poses exact
        object.__setattr__(self, "cos_alpha", _frozen(np.round(np.cos(self.alpha), 15)))
        object.__setattr__(self, "sin_alpha", _frozen(np.round(np.sin(self.alpha), 15)))

    def within_limits(self, q: NDArray[np.float64], slack: float = 0.0) -> bool:
        """Tell whether every joint of ``q`` lies within the limits (plus ``slack`` [rad])."""
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= self.q_min - slack) and np.all(q <= self.q_max + slack))

    def clip(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return ``q`` clamped into the joint limits."""
        return np.clip(np.asarray(q, dtype=np.float64), self.q_min, self.q_max)


def iiwa14_model(tool_length_m: float = 0.0, limit_margin_rad: float = 0.0) -> RobotModel:
    """Build the iiwa 14 R820 of the thesis with a tool and joint limits shrunk by a margin.

    Parameters
    ----------
    tool_length_m : tool length ``L_EE`` [m] added to ``d[6]``, >= 0.
    limit_margin_rad : margin [rad] taken off both ends of every joint's range, >= 0 and less
        than the smallest limit.
    """
    if not math.isfinite(tool_length_m) or tool_length_m < 0.0:
        raise ValueError(f"{tool_length_m=} must be finite and >= 0")
    table = IIWA14_DH_TABLE
    limit = np.deg2rad(table[:, 3])
    if not (math.isfinite(limit_margin_rad) and 0.0 <= limit_margin_rad < float(limit.min())):
        raise ValueError(f"{limit_margin_rad=} must be in [0, {float(limit.min()):.3f}) rad")
    d = table[:, 2].copy()
    d[-1] += tool_length_m
    return RobotModel(
        a=table[:, 0],
        alpha=np.deg2rad(table[:, 1]),
        d=d,
        q_min=-(limit - limit_margin_rad),
        q_max=limit - limit_margin_rad,
        v_max=np.deg2rad(table[:, 4]),
        tool_length_m=float(tool_length_m),
    )


IIWA14 = iiwa14_model()


def iiwa14_flange_model(tool_length_m: float = 0.0, limit_margin_rad: float = 0.0) -> RobotModel:
    """Build the iiwa 14 whose end-effector frame is KUKA's flange plus a tool (the nodes' model).

    The end-effector frame is ``iiwa_link_ee`` (``<prefix>link_ee``) moved ``tool_length_m``
    along its z axis: :func:`iiwa14_model` with the tool length ``FLANGE_OFFSET_M +
    tool_length_m``. ``tool_length_m`` >= ``-FLANGE_OFFSET_M``; at that bound the frame is the
    thesis's frame 7. ``limit_margin_rad`` as in :func:`iiwa14_model`.
    """
    if not math.isfinite(tool_length_m) or tool_length_m < -FLANGE_OFFSET_M:
        raise ValueError(f"{tool_length_m=} must be finite and >= {-FLANGE_OFFSET_M}")
    return iiwa14_model(FLANGE_OFFSET_M + tool_length_m, limit_margin_rad)


def kuka_from_dh(q_dh: NDArray[np.float64]) -> NDArray[np.float64]:
    """Convert joint angles from the thesis DH convention to KUKA's (topics, controller, URDF)."""
    return np.asarray(q_dh, dtype=np.float64) * KUKA_JOINT_SIGN


def dh_from_kuka(q_kuka: NDArray[np.float64]) -> NDArray[np.float64]:
    """Convert joint angles from KUKA's convention to the thesis DH convention."""
    return np.asarray(q_kuka, dtype=np.float64) * KUKA_JOINT_SIGN


# ----------------------------------------------------------------------------------------------
# Compiled kernels. They take the model's arrays, not the model, so numba sees plain arrays.
# ----------------------------------------------------------------------------------------------
@numba.njit(cache=True, fastmath=False)
def frames_kernel(q, a, cos_alpha, sin_alpha, d, frames):
    """Fill ``frames`` (8, 4, 4) with the base-to-frame-i transforms, i = 0..7."""
    for r in range(4):
        for c in range(4):
            frames[0, r, c] = 1.0 if r == c else 0.0
    for i in range(N_JOINTS):
        ct = math.cos(q[i])
        st = math.sin(q[i])
        ca = cos_alpha[i]
        sa = sin_alpha[i]
        # link transform Rz(q) Tz(d) Tx(a) Rx(alpha): columns x, y, z, origin
        l00, l01, l02, l03 = ct, -st * ca, st * sa, a[i] * ct
        l10, l11, l12, l13 = st, ct * ca, -ct * sa, a[i] * st
        l21, l22, l23 = sa, ca, d[i]
        for r in range(3):
            p0 = frames[i, r, 0]
            p1 = frames[i, r, 1]
            p2 = frames[i, r, 2]
            frames[i + 1, r, 0] = p0 * l00 + p1 * l10
            frames[i + 1, r, 1] = p0 * l01 + p1 * l11 + p2 * l21
            frames[i + 1, r, 2] = p0 * l02 + p1 * l12 + p2 * l22
            frames[i + 1, r, 3] = p0 * l03 + p1 * l13 + p2 * l23 + frames[i, r, 3]
        frames[i + 1, 3, 0] = 0.0
        frames[i + 1, 3, 1] = 0.0
        frames[i + 1, 3, 2] = 0.0
        frames[i + 1, 3, 3] = 1.0


@numba.njit(cache=True)
def _point_jacobian_kernel(frames, point, n_moving, out):
    """Write the linear-velocity Jacobian (3, 7) of ``point`` into ``out``.

    Columns ``z_i x (point - o_i)`` for joints 0..n_moving-1, zero for the others.
    """
    for i in range(N_JOINTS):
        if i < n_moving:
            zx, zy, zz = frames[i, 0, 2], frames[i, 1, 2], frames[i, 2, 2]
            rx = point[0] - frames[i, 0, 3]
            ry = point[1] - frames[i, 1, 3]
            rz = point[2] - frames[i, 2, 3]
            out[0, i] = zy * rz - zz * ry
            out[1, i] = zz * rx - zx * rz
            out[2, i] = zx * ry - zy * rx
        else:
            out[0, i] = 0.0
            out[1, i] = 0.0
            out[2, i] = 0.0


@numba.njit(cache=True)
def geometric_jacobian_kernel(frames, out):
    """Write the 6x7 geometric Jacobian of frame 7 (base frame, rows linear, angular) into out."""
    p = frames[N_JOINTS, :3, 3]
    _point_jacobian_kernel(frames, p, N_JOINTS, out[:3])
    for i in range(N_JOINTS):
        for r in range(3):
            out[3 + r, i] = frames[i, r, 2]


def _as_joint_vector(q) -> NDArray[np.float64]:
    q = np.array(q, dtype=np.float64, order="C")  # writable C copy: numba compiles per layout
    if q.shape != (N_JOINTS,):
        raise ValueError(f"q must have shape ({N_JOINTS},), got {q.shape}")
    return q


def frame_transforms(q: NDArray[np.float64], model: RobotModel = IIWA14) -> NDArray[np.float64]:
    """Return the (8, 4, 4) poses of DH frames 0..7, base frame, at DH joint angles ``q`` [rad]."""
    frames = np.empty((N_JOINTS + 1, 4, 4))
    frames_kernel(_as_joint_vector(q), model.a, model.cos_alpha, model.sin_alpha, model.d, frames)
    return frames


def forward_kinematics(q: NDArray[np.float64], model: RobotModel = IIWA14) -> NDArray[np.float64]:
    """Return the 4x4 pose ``T_base_ee`` of frame 7 (flange + tool) at DH joint angles ``q``."""
    return frame_transforms(q, model)[N_JOINTS]


def forward_kinematics_many(
    q: NDArray[np.float64], model: RobotModel = IIWA14
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return the orientations (n, 3, 3) and origins (n, 3) of frame 7 at DH joint angles (n, 7).

    :func:`forward_kinematics` of every row, vectorised over the rows with numpy (the same
    products in the same order as the compiled kernel, one joint at a time): for the analysis of
    a whole recording, where a loop over the kernel would cost more than the products.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != N_JOINTS:
        raise ValueError(f"q must have shape (n, {N_JOINTS}), got {q.shape}")
    n = q.shape[0]
    rotation = np.broadcast_to(np.eye(3), (n, 3, 3))
    origin = np.zeros((n, 3))
    cos_q, sin_q = np.cos(q), np.sin(q)
    for joint in range(N_JOINTS):
        # T_joint = Rz(q) Tz(d) Tx(a) Rx(alpha), applied to the columns x, y, z of the frame
        c, s = cos_q[:, joint, None], sin_q[:, joint, None]
        x, y, z = rotation[:, :, 0], rotation[:, :, 1], rotation[:, :, 2]
        x_turned = c * x + s * y
        y_turned = c * y - s * x
        origin = origin + model.d[joint] * z + model.a[joint] * x_turned
        cos_alpha, sin_alpha = model.cos_alpha[joint], model.sin_alpha[joint]
        rotation = np.stack(
            [x_turned, cos_alpha * y_turned + sin_alpha * z, cos_alpha * z - sin_alpha * y_turned],
            axis=2,
        )
    return rotation, origin


def geometric_jacobian(q: NDArray[np.float64], model: RobotModel = IIWA14) -> NDArray[np.float64]:
    """Return the 6x7 geometric Jacobian of frame 7, base frame: rows v [m/rad], w [rad/rad]."""
    jacobian = np.empty((6, N_JOINTS))
    geometric_jacobian_kernel(frame_transforms(q, model), jacobian)
    return jacobian


def elbow_position(q: NDArray[np.float64], model: RobotModel = IIWA14) -> NDArray[np.float64]:
    """Return the elbow point [m], base frame: the origin of frame 3, on the axis of joint 4.

    For this zero-offset arm it depends on q1 and q2 only (thesis eq. 3.21).
    """
    return frame_transforms(q, model)[ELBOW_FRAME_INDEX, :3, 3].copy()


def elbow_jacobian(q: NDArray[np.float64], model: RobotModel = IIWA14) -> NDArray[np.float64]:
    """Return the 3x7 Jacobian of :func:`elbow_position` [m/rad].

    Only the columns of joints 1 and 2 are non-zero (joint 3 turns about the upper-arm axis,
    which passes through the elbow).
    """
    frames = frame_transforms(q, model)
    jacobian = np.empty((3, N_JOINTS))
    _point_jacobian_kernel(
        frames, frames[ELBOW_FRAME_INDEX, :3, 3].copy(), ELBOW_MOVING_JOINTS, jacobian
    )
    return jacobian


def rotation_angle(R: NDArray[np.float64]) -> float:
    """Return the angle [rad] of a rotation matrix, accurate near 0 and pi (atan2 of sin, cos)."""
    sin_2 = math.sqrt(
        (R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2 + (R[1, 0] - R[0, 1]) ** 2
    )
    cos_2 = R[0, 0] + R[1, 1] + R[2, 2] - 1.0
    return math.atan2(sin_2, cos_2)


def quaternion_to_matrix(quaternion_xyzw: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return the 3x3 rotation matrix of a quaternion ``(x, y, z, w)``, normalised first.

    Raises
    ------
    ValueError
        If the quaternion is not finite or its norm is below ``MIN_QUATERNION_NORM``.
    """
    q = np.asarray(quaternion_xyzw, dtype=np.float64)
    # math.hypot does not overflow: any finite quaternion of non-negligible norm normalises
    norm = math.hypot(*q) if q.shape == (4,) else math.nan
    if not (math.isfinite(norm) and norm >= MIN_QUATERNION_NORM):
        raise ValueError(f"quaternion {q!r} cannot be normalised ({norm=})")
    x, y, z, w = (float(v) / norm for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return the unit quaternion ``(x, y, z, w)``, ``w >= 0``, of a 3x3 rotation matrix.

    Shepperd's method: the branch on the largest diagonal term keeps the square root away from
    small numbers.
    """
    R = np.asarray(R, dtype=np.float64)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > max(R[0, 0], R[1, 1], R[2, 2]):
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    quaternion = np.array(q)
    quaternion /= np.linalg.norm(quaternion)
    return -quaternion if quaternion[3] < 0 else quaternion


def pose_error(T: NDArray[np.float64], T_target: NDArray[np.float64]) -> tuple[float, float]:
    """Return (position error [m], rotation error [rad]) between two 4x4 poses.

    The rotation error is the geodesic angle of ``R_target^T R``.
    """
    position_error = float(np.linalg.norm(T[:3, 3] - T_target[:3, 3]))
    return position_error, rotation_angle(T_target[:3, :3].T @ T[:3, :3])
