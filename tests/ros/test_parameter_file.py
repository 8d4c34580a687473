"""The graph's parameter file as rcl reads it (the ``--params-file`` of every node process)."""

from __future__ import annotations

import rclpy
import yaml
from rclpy.context import Context

from stiffness_node.graph import write_parameter_file


def test_a_value_shared_by_nodes_is_written_at_each_as_rcl_reads_it(tmp_path):
    """One list object in two nodes' parameters (the trial's joint names): YAML would write an
    anchor and an alias, which rcl's parameter-file parser refuses."""
    names = [f"lbr_A{i + 1}" for i in range(7)]
    path = write_parameter_file(
        tmp_path / "parameters.yaml", {"a": {"joint_names": names}, "b": {"joint_names": names}}
    )
    assert yaml.safe_load(path.read_text())["b"]["ros__parameters"]["joint_names"] == names
    context = Context()
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(path)])
    context.try_shutdown()
