"""Cases for the in-place readers of iiwa_common.cdr, shared by the test against rosbags' bytes
(tests/unit) and the test against rclpy's (tests/ros): each layer brings its own serializer."""

from __future__ import annotations

from typing import Callable

import numpy as np
import pytest

JOINT_NAMES = tuple(f"iiwa_joint_{i}" for i in range(1, 8))
#: frame_ids whose ends fall on every alignment modulo 8, one of them not ASCII
FRAME_IDS = ["", "a", "ab", "abc", "abcd", "abcde", "abcdef", "abcdefg", "bâse_ø"]
#: joint name lists with every padding after the names, one of them not ASCII
NAME_SETS = [JOINT_NAMES, ("j",), ("", "b", "cc"), ("gelenk_ä", "x")]
#: (message names, message positions, what JointStateCdrReader(JOINT_NAMES) gives or raises)
FALLBACK_CASES = [
    ([JOINT_NAMES[i] for i in (6, 0, 1, 2, 3, 4, 5)], [6.0, 0, 1, 2, 3, 4, 5], np.arange(7.0)),
    ([*JOINT_NAMES, "gripper"], [*range(7), 9.0], np.arange(7.0)),  # an extra joint
    (["iiwa_joint_1x", *JOINT_NAMES[1:]], range(7), "lacks"),  # a name that starts alike
    (JOINT_NAMES, range(6), "names but 6 positions"),
    (JOINT_NAMES, range(8), "names but 8 positions"),
    (JOINT_NAMES[:6], range(6), "lacks"),
    (["iiwa_joint_2", *JOINT_NAMES], range(8), "twice"),
]


def check_positions(read: Callable[[bytes], np.ndarray], raw: bytes, expected) -> None:
    """``read(raw)`` gives ``expected`` (a new float64 array), or raises it (ValueError match)."""
    if isinstance(expected, str):
        with pytest.raises(ValueError, match=expected):
            read(raw)
        return
    result = read(raw)
    np.testing.assert_array_equal(result, expected)
    assert result.dtype == np.float64 and result.flags.writeable


def check_read_in_place(serialize, frame_id: str, names, monkeypatch) -> None:
    """JointStateCdrReader reads ``serialize(names, positions, frame_id, velocity)`` in place.

    ``serialize`` gives the bytes of a JointState (the layer's serializer); the full decoder
    is blocked, so the positions must come from the fast path.
    """
    from iiwa_common import cdr

    positions = np.linspace(-1.0, 1.0, len(names))
    raw = serialize(names, positions, frame_id, positions * 2)
    reader = cdr.JointStateCdrReader(names)
    monkeypatch.setattr(cdr, "deserialize", lambda *a: pytest.fail("decoded in full"))
    check_positions(reader.positions, raw, positions)
