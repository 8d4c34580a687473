"""An iiwa 14 URDF as an independent kinematic oracle (tests/data/iiwa14.urdf).

Parses the URDF with ``xml.etree`` and chains joint origins (xyz, rpy) and axis rotations itself;
it shares no code with ``iiwa_common.kinematics``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

URDF_PATH = Path(__file__).resolve().parent / "data" / "iiwa14.urdf"
BASE_LINK = "iiwa_link_0"
EE_LINK = "iiwa_link_ee"


def _floats(text: str | None, default: str) -> np.ndarray:
    return np.array([float(v) for v in (text if text is not None else default).split()])


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF rpy: fixed-axis roll about x, then pitch about y, then yaw about z (R = Rz Ry Rx)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


class UrdfChain:
    """Serial chain from the root link to ``tip`` of a URDF; FK in the URDF's joint convention."""

    def __init__(self, path: Path, tip: str):
        root = ET.parse(path).getroot()
        by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
        joints = []
        link = tip
        while link in by_child:
            joints.insert(0, by_child[link])
            link = by_child[link].find("parent").get("link")
        self.root_link = link
        self.joints = []  # (name, type, origin 4x4, axis, child link, lower, upper)
        for j in joints:
            origin = j.find("origin")
            xyz = _floats(origin.get("xyz") if origin is not None else None, "0 0 0")
            rpy = _floats(origin.get("rpy") if origin is not None else None, "0 0 0")
            t = np.eye(4)
            t[:3, :3] = _rpy_matrix(*rpy)
            t[:3, 3] = xyz
            axis_el = j.find("axis")
            axis = _floats(axis_el.get("xyz") if axis_el is not None else None, "1 0 0")
            limit = j.find("limit")
            lower = float(limit.get("lower")) if limit is not None else math.nan
            upper = float(limit.get("upper")) if limit is not None else math.nan
            self.joints.append(
                (j.get("name"), j.get("type"), t, axis, j.find("child").get("link"), lower, upper)
            )
        self.revolute = [jt for jt in self.joints if jt[1] == "revolute"]

    def link_poses(self, q_kuka) -> dict[str, np.ndarray]:
        """Pose of every link of the chain in the root link's frame."""
        q = iter(np.asarray(q_kuka, dtype=float))
        t = np.eye(4)
        poses = {self.root_link: t.copy()}
        for _name, jtype, origin, axis, child, _lo, _hi in self.joints:
            t = t @ origin
            if jtype in ("revolute", "continuous"):
                m = np.eye(4)
                m[:3, :3] = _axis_angle(axis, next(q))
                t = t @ m
            poses[child] = t.copy()
        return poses

    def joint_axes_world(self, q_kuka) -> np.ndarray:
        """(7, 3) unit axes of the revolute joints in the root frame (positive rotation sense)."""
        q = np.asarray(q_kuka, dtype=float)
        poses = self.link_poses(q)
        out = []
        for _name, _jtype, _origin, axis, child, _lo, _hi in self.revolute:
            out.append(poses[child][:3, :3] @ (axis / np.linalg.norm(axis)))
        return np.array(out)


URDF = UrdfChain(URDF_PATH, EE_LINK)
