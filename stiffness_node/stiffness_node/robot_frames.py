"""The iiwa's joints and frames for the analysis: joint names, frame names, a tool, FK of samples.

Imports no rclpy. :mod:`iiwa_common.kinematics` (and with it numba, about 1 s to import) is
imported only when joint positions are turned into poses.

Joint names
-----------
A JointState's joints are found by name, never by order; joints of other names are ignored.
A name is ``<prefix><joint>`` with ``<joint>`` one of

* ``joint_N``, N = 1..7 (``iiwa_joint_1``, ``kinematics.JOINT_NAMES``; ``lbr_joint_1``),
* ``AN``, N = 1..7 (``lbr_A1``, lbr_fri_ros2_stack; ``A1``),
* ``joint_N``, N = 0..6 when the names hold ``joint_0`` and no ``joint_7`` (``lbr_joint_0``,
  older lbr_fri_ros2_stack releases),

and ``<prefix>`` empty or ending in ``_`` or ``/`` (``lbr_``, ``iiwa_``, ``robot1/``). The seven
joints share one prefix and one form; a message with two complete sets is refused as ambiguous.
Positions are in KUKA's joint convention (controller, FRI, URDF, every joint topic).

Frames
------
* base: ``<prefix>link_0`` (``iiwa_link_0`` = ``kinematics.BASE_FRAME``, ``lbr_link_0``) and any
  other names the caller declares for the base,
* flange: ``<prefix>link_ee`` (``iiwa_link_ee``, ``lbr_link_ee``): KUKA's flange, 0.126 m past
  the wrist centre, ``T_base_flange = forward_kinematics(dh_from_kuka(q)) @ T_FLANGE_DH_TO_URDF``,
* tool: a :class:`ToolFrame`, fixed in the flange frame (``T_flange_tool``).

Forward kinematics of many samples
----------------------------------
:func:`frame_poses` uses :func:`iiwa_common.kinematics.forward_kinematics_many` (numpy, vectorised
over the samples) with the nodes' model :func:`iiwa_common.kinematics.iiwa14_flange_model` (its end
effector is the flange), then the tool.
"""

from __future__ import annotations

import enum
import math
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "EXPECTED_FRAMES",
    "EXPECTED_JOINT_NAMES",
    "FrameKind",
    "JointNameError",
    "ToolFrame",
    "classify_frame",
    "frame_poses",
    "interpolate_joint_positions",
    "joint_columns",
    "rotate_into_base",
]

N_JOINTS = 7
#: What a JointState must name, for error messages.
EXPECTED_JOINT_NAMES = (
    "iiwa_joint_1..7 or lbr_A1..A7 (any prefix ending in '_' or '/' before joint_N or AN; "
    "also joint_0..6)"
)
#: What a frame_id may be, for error messages.
EXPECTED_FRAMES = (
    "the base (<prefix>link_0: iiwa_link_0, lbr_link_0), the flange (<prefix>link_ee)"
)
# <prefix><form><index>; the prefix is empty or ends in '_' or '/'
_JOINT_NAME = re.compile(r"^(?P<prefix>(?:.*[_/])?)(?P<form>joint_|A)(?P<index>\d+)$")
_BASE_FRAME = re.compile(r"^(?:.*[_/])?link_0$")
_FLANGE_FRAME = re.compile(r"^(?:.*[_/])?link_ee$")


class JointNameError(ValueError):
    """A JointState's names hold no complete set of the iiwa's seven joints (or two)."""


class FrameKind(str, enum.Enum):
    """What a frame_id is to the kinematics."""

    BASE = "base"
    FLANGE = "flange"
    TOOL = "tool"


@dataclass(frozen=True)
class ToolFrame:
    """A frame fixed to KUKA's flange: where the displacement is measured, and a force's frame.

    Attributes
    ----------
    name : frame_id of a force measured in this frame (an F/T sensor's frame), or None when no
        topic uses it.
    xyz_m : origin of the tool frame in the flange frame [m].
    rpy_rad : orientation of the tool frame in the flange frame [rad], URDF convention: roll about
        x, then pitch about y, then yaw about z, all about the flange's fixed axes
        (``R = Rz(yaw) Ry(pitch) Rx(roll)``).

    Raises
    ------
    ValueError
        If a vector is not 3 finite numbers or the name is empty or a base or flange name.
    """

    name: str | None = None
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for field_name in ("xyz_m", "rpy_rad"):
            values = tuple(float(v) for v in getattr(self, field_name))
            if len(values) != 3 or not all(math.isfinite(v) for v in values):
                raise ValueError(
                    f"tool {field_name}={getattr(self, field_name)!r} must be 3 finite numbers"
                )
            object.__setattr__(self, field_name, values)
        if self.name is not None and (
            not self.name or _BASE_FRAME.match(self.name) or _FLANGE_FRAME.match(self.name)
        ):
            raise ValueError(
                f"tool name={self.name!r} must be a frame name other than the base and flange"
            )

    def transform(self) -> NDArray[np.float64]:
        """Return the 4x4 pose ``T_flange_tool`` of the tool frame in the flange frame."""
        (cr, cp, cy), (sr, sp, sy) = np.cos(self.rpy_rad), np.sin(self.rpy_rad)
        roll = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        pitch = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        T_flange_tool = np.eye(4)
        T_flange_tool[:3, :3] = yaw @ pitch @ roll
        T_flange_tool[:3, 3] = self.xyz_m
        return T_flange_tool


def joint_columns(names: Sequence[str]) -> tuple[int, ...]:
    """Return the indices into ``names`` of the iiwa's joints 1..7 (module docstring).

    Raises
    ------
    JointNameError
        If no name is an iiwa joint, a joint is missing (the message names the nearest set), two
        complete sets are present, or a joint is named twice.
    """
    # (prefix, form) -> {index as written: position in names}
    sets: dict[tuple[str, str], dict[int, int]] = {}
    for column, name in enumerate(names):
        match = _JOINT_NAME.match(name)
        if match is None:
            continue
        joints = sets.setdefault((match["prefix"], match["form"]), {})
        index = int(match["index"])
        if index in joints:
            raise JointNameError(f"joint {name!r} is named twice")
        joints[index] = column
    complete: list[tuple[str, str, tuple[int, ...]]] = []
    nearest: tuple[int, str, str, list[int]] | None = None
    for (prefix, form), joints in sets.items():
        for first in (1, 0) if form == "joint_" else (1,):
            if first == 0 and N_JOINTS in joints:
                continue  # joint_7 present: 1-based
            wanted = range(first, first + N_JOINTS)
            present = [i for i in wanted if i in joints]
            if len(present) == N_JOINTS:
                complete.append((prefix, form, tuple(joints[i] for i in wanted)))
                break
            missing = [i for i in wanted if i not in joints]
            if nearest is None or len(present) > nearest[0]:
                nearest = (len(present), prefix, form, missing)
    if len(complete) == 1:
        return complete[0][2]
    if len(complete) > 1:
        sets_named = ", ".join(f"{prefix}{form}N" for prefix, form, _ in complete)
        raise JointNameError(
            f"names {len(complete)} sets of iiwa joints ({sets_named}): ambiguous"
        )
    if nearest is None:
        raise JointNameError(
            f"names no iiwa joint ({list(names)}); expected {EXPECTED_JOINT_NAMES}"
        )
    _, prefix, form, missing = nearest
    raise JointNameError(
        f"lacks joints {[f'{prefix}{form}{i}' for i in missing]} (names {list(names)}); "
        f"expected {EXPECTED_JOINT_NAMES}"
    )


def classify_frame(
    frame_id: str, tool: ToolFrame | None = None, base_frames: Sequence[str] = ()
) -> FrameKind | None:
    """Return what ``frame_id`` is (base, flange, the tool's frame), or None if none of them.

    ``base_frames`` are further names of the robot's base (e.g. ``world`` where the robot stands
    at the origin of the world frame).
    """
    if frame_id in base_frames or _BASE_FRAME.match(frame_id):
        return FrameKind.BASE
    if _FLANGE_FRAME.match(frame_id):
        return FrameKind.FLANGE
    if tool is not None and tool.name is not None and frame_id == tool.name:
        return FrameKind.TOOL
    return None


def interpolate_joint_positions(
    stamps_ns: NDArray[np.int64], positions: NDArray[np.float64], at_ns: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Return joint positions (m, J) at ``at_ns`` interpolated linearly between samples.

    ``stamps_ns`` (n,) strictly increasing, ``positions`` (n, J). Before the first and after the
    last stamp the end values are held.
    """
    t0 = stamps_ns[0]
    t = (stamps_ns - t0).astype(np.float64)
    query = (np.asarray(at_ns) - t0).astype(np.float64)
    return np.stack([np.interp(query, t, column) for column in positions.T], axis=1)


def frame_poses(
    q_kuka: NDArray[np.float64], T_flange_frame: NDArray[np.float64] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return the orientation (n, 3, 3) and origin (n, 3) [m] of a flange-fixed frame, base frame.

    Parameters
    ----------
    q_kuka : (n, 7) joint positions [rad], KUKA's convention, joints 1..7.
    T_flange_frame : 4x4 pose of the frame in KUKA's flange frame ``<prefix>link_ee``
        (:meth:`ToolFrame.transform`); None: the flange itself.

    Notes
    -----
    ``T_base_frame = forward_kinematics(dh_from_kuka(q), iiwa14_flange_model()) @ T_flange_frame``
    for every sample (the nodes' model, whose end effector is the flange).
    """
    import iiwa_common.kinematics as kinematics

    q_kuka = np.asarray(q_kuka, dtype=np.float64)
    if q_kuka.ndim != 2 or q_kuka.shape[1] != kinematics.N_JOINTS:
        raise ValueError(f"q_kuka must have shape (n, {kinematics.N_JOINTS}), got {q_kuka.shape}")
    # the nodes' model: its end effector is the flange
    rotation, origin = kinematics.forward_kinematics_many(
        kinematics.dh_from_kuka(q_kuka), kinematics.iiwa14_flange_model()
    )
    if T_flange_frame is None:
        return rotation, origin
    T = np.asarray(T_flange_frame, dtype=np.float64)
    return rotation @ T[:3, :3], origin + rotation @ T[:3, 3]


def rotate_into_base(
    vectors: NDArray[np.float64], R_base_frame: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Return vectors (n, 3) of a moving frame in the base frame: ``R_base_frame[k] @ v[k]``."""
    return np.einsum("nij,nj->ni", R_base_frame, vectors)
