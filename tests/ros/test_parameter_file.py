"""The graph's parameter file as rcl reads it (the ``--params-file`` of every node process)."""

from __future__ import annotations

import rclpy
import yaml
from rclpy.context import Context

from stiffness_node.graph import NodeSpec, ProcessGraph, write_parameter_file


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


def test_a_node_in_a_namespace_gets_its_parameters(tmp_path):
    """``-r __ns:=/lbr``: the file's key is the node's fully qualified name, else rcl gives the
    node none of its parameters."""
    spec = NodeSpec("iiwa_ik", "iiwa_ik", {"method": "nr"}, {"__ns": "/lbr"})
    assert spec.parameter_key == "/lbr/iiwa_ik"
    graph = ProcessGraph([spec], tmp_path, remove_unused_shm=False)
    context = Context()
    argv = spec.argv(graph.parameter_file)
    rclpy.init(context=context, args=argv[argv.index("--ros-args") :])
    try:
        node = rclpy.create_node(
            "iiwa_ik", context=context, automatically_declare_parameters_from_overrides=True
        )
        assert node.get_fully_qualified_name() == "/lbr/iiwa_ik"
        assert node.get_parameter("method").value == "nr"
        node.destroy_node()
    finally:
        context.try_shutdown()
