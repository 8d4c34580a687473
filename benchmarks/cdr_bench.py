"""Cost of the CDR paths of the 1 kHz loops and of bag decoding (iiwa_common.cdr), as a table.

Each row is the best of ``--repeat`` timings [us per call] (the machine is shared: the minimum
is the least disturbed). No rclpy: the inputs are serialized with iiwa_common.cdr itself.

    .venv/bin/python benchmarks/cdr_bench.py [--repeat 15]
"""

from __future__ import annotations

import argparse
import timeit
from functools import partial

import numpy as np

from iiwa_common import cdr
from iiwa_common.kinematics import JOINT_NAMES

JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"
BAG_MESSAGES = 30_000


def cases() -> list[tuple[str, object, int, int]]:
    """(operation, callable, calls per timing, messages per call)."""
    joint_state = cdr.joint_state_template(JOINT_NAMES)
    joint_state.view("position")[:] = np.arange(7.0)
    raw_joint_state = joint_state.to_bytes()
    reader = cdr.JointStateCdrReader(JOINT_NAMES)
    raw_other_order = cdr.serialize(
        {"name": list(reversed(JOINT_NAMES)), "position": np.arange(7.0)}, JOINT_STATE
    )
    pose = {"header": {"frame_id": "iiwa_link_0"}, "pose": {"orientation": {"w": 1.0}}}
    raw_pose = cdr.serialize(pose, POSE_STAMPED)
    pose_template = cdr.CdrTemplate(pose, msgtype=POSE_STAMPED)
    pose_view, values = pose_template.view("pose"), np.arange(7.0)
    joint_views = [joint_state.view(name) for name in ("position", "velocity", "effort")]
    q = np.arange(7.0)
    diagnostics = {
        "status": [
            {"level": 0, "name": "fri", "message": "commanding", "hardware_id": "iiwa14_sim"}
            | {"values": [{"key": f"k{i}", "value": str(i)} for i in range(12)]}
        ]
    }

    def fill_joint_state() -> bytes:
        for view in joint_views:
            view[:] = q
        joint_state.set_stamp(1_700_000_000_000_000_000)
        return joint_state.to_bytes()

    def fill_pose() -> bytes:
        pose_view[:] = values
        pose_template.set_stamp(1_700_000_000_000_000_000)
        return pose_template.to_bytes()

    bag = [raw_pose] * BAG_MESSAGES
    return [
        (
            "JointStateCdrReader.positions, names match",
            partial(reader.positions, raw_joint_state),
            5000,
            1,
        ),
        (
            "JointStateCdrReader.positions, other order (full decode)",
            partial(reader.positions, raw_other_order),
            500,
            1,
        ),
        ("pose_stamped_of_cdr", partial(cdr.pose_stamped_of_cdr, raw_pose), 5000, 1),
        ("stamp_ns_of_cdr", partial(cdr.stamp_ns_of_cdr, raw_pose), 10000, 1),
        ("JointState template: 3 views + set_stamp + to_bytes", fill_joint_state, 5000, 1),
        ("PoseStamped template: view + set_stamp + to_bytes", fill_pose, 5000, 1),
        (
            "CdrTemplate(DiagnosticArray, 12 values)",
            partial(cdr.CdrTemplate, diagnostics, msgtype=DIAGNOSTICS),
            100,
            1,
        ),
        (
            "stamped_values: PoseStamped, per message",
            partial(cdr.stamped_values, bag, POSE_STAMPED, "pose.position"),
            1,
            BAG_MESSAGES,
        ),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    args = parser.parse_args()
    table = cases()
    best = {name: np.inf for name, *_ in table}
    for _ in range(args.repeat):  # interleaved, so a burst of load hits every row alike
        for name, call, number, messages in table:
            seconds = timeit.timeit(call, number=number)
            best[name] = min(best[name], seconds / number / messages * 1e6)
    width = max(len(name) for name in best)
    print(f"| {'operation':{width}} | best [us] |")
    print(f"|{'-' * (width + 2)}|-----------|")
    for name, us in best.items():
        print(f"| {name:{width}} | {us:9.3f} |")


if __name__ == "__main__":
    main()
