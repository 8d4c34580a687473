"""declare_config on rclpy nodes: descriptors, overrides, run-time changes, files read by rcl."""

from __future__ import annotations

import inspect
import math
import re
from dataclasses import replace

import pytest
import rclpy
from parameter_demo import Demo
from rcl_interfaces.msg import ParameterType
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter

from iiwa_common.parameters import (
    CONFIG_FILES,
    declare_config,
    parameter_fields,
    parameter_spec,
)
from iiwa_ik_node.ik_node import IKNode
from sim_bridge.bridge_node import SimBridgeNode
from stiffness_node import perturbation_node, recorder_node

INT64_MAX = 2**63 - 1
#: (element type, array) -> what rcl reads from a parameter file
ROS_TYPES = {
    (float, False): ParameterType.PARAMETER_DOUBLE,
    (int, False): ParameterType.PARAMETER_INTEGER,
    (bool, False): ParameterType.PARAMETER_BOOL,
    (str, False): ParameterType.PARAMETER_STRING,
    (float, True): ParameterType.PARAMETER_DOUBLE_ARRAY,
    (str, True): ParameterType.PARAMETER_STRING_ARRAY,
}


@pytest.fixture
def make_node():
    """``make_node(name="demo", args=None, **overrides)``: a plain Node in its own context."""
    made = []

    def make(name="demo", args=None, **overrides):
        ctx = Context()
        rclpy.init(args=args, context=ctx)
        node = Node(
            name,
            context=ctx,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
        )
        made.append(node)
        return node

    yield make
    for node in made:
        node.destroy_node()
        node.context.try_shutdown()


def declare_demo(node):
    """Declare Demo on ``node``: ``(config, changes)``, changes the configs swapped in."""
    changes = []
    return declare_config(node, Demo, on_change=changes.append), changes


# --------------------------------------------------------------------------------------- declaring
def test_ranges_and_modes_land_in_the_descriptors(make_node):
    node = make_node()
    declare_demo(node)
    period, scale, count, mode, gains, names = (
        node.describe_parameter(name)
        for name in ("period_s", "scale", "count", "mode", "gains", "names")
    )
    assert period.read_only and not scale.read_only and not count.read_only
    assert period.dynamic_typing and scale.dynamic_typing and gains.dynamic_typing  # floats
    assert not count.dynamic_typing and count.type == ParameterType.PARAMETER_INTEGER
    # open bounds are closed in the descriptor (it has no open ones); step 0: continuous
    (r,) = period.floating_point_range
    assert (r.from_value, r.to_value, r.step) == (0.0, math.inf, 0.0)
    (r,) = scale.floating_point_range
    assert (r.from_value, r.to_value, r.step) == (0.0, 1.0, 0.0)
    (r,) = count.integer_range
    assert (r.from_value, r.to_value, r.step) == (1, 10, 1)
    assert scale.additional_constraints == "a finite number in (0, 1]"
    assert mode.additional_constraints == "one of ('a', 'b')"
    assert not mode.floating_point_range and not mode.integer_range
    assert period.description == "Period [s]."
    # an empty array is declared with its type: rclpy could not infer it from []
    assert names.type == ParameterType.PARAMETER_STRING_ARRAY


@pytest.mark.parametrize("config_file", CONFIG_FILES, ids=lambda f: f.node_name)
def test_every_range_of_the_node_configs_is_in_its_descriptor(make_node, config_file):
    cls = config_file.config_class()
    node = make_node(config_file.node_name)
    declare_config(node, cls, on_change=lambda config: None)
    for f in parameter_fields(cls):
        spec, descriptor = parameter_spec(f), node.describe_parameter(f.name)
        assert (descriptor.read_only, descriptor.description) == (spec.read_only, spec.description)
        ranges = [*descriptor.floating_point_range, *descriptor.integer_range]
        if spec.range is None:
            assert not ranges, f.name
            continue
        (r,) = ranges
        low = spec.range.low + (spec.range.low_open if isinstance(f.default, int) else 0)
        assert r.from_value == pytest.approx(low), f.name
        assert r.to_value == (
            spec.range.high
            if spec.range.high is not None
            else (INT64_MAX if isinstance(f.default, int) else math.inf)
        ), f.name


def test_overrides_become_the_config_and_integers_floats(make_node):
    node = make_node(period_s=1, gains=[3, 4], names=["x"], mode="b", use_sim_time=False)
    config, _ = declare_demo(node)
    assert config == Demo(period_s=1.0, gains=(3.0, 4.0), names=("x",), mode="b")
    assert type(config.period_s) is float and all(type(g) is float for g in config.gains)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"count": 11}, r"^count=11 must be an integer in \[1, 10\]$"),  # rclpy's range
        ({"count": 2.5}, r"^count=2.5 must be an integer in \[1, 10\]$"),  # rclpy's type
        ({"mode": 3}, r"^mode=3 must be one of \('a', 'b'\)$"),  # rclpy's type
        ({"scale": 0.0}, r"^scale=0.0 must be a finite number in \(0, 1\]$"),  # the open bound
        ({"scale": 1.5}, r"^scale=1.5 must be a finite number in \(0, 1\]$"),
        ({"period_s": "fast"}, r"^period_s='fast' must be a finite number > 0$"),
        ({"period_s": math.nan}, r"^period_s=nan must be a finite number > 0$"),
        ({"names": [1, 2]}, "names"),
        ({"count": 10}, "count x scale = 5 must be <= 4"),  # the config's own check
        ({"cuont": 3}, r"^unknown parameters \['cuont'\]; known: \['count', 'enabled', "),
    ],
)
def test_invalid_overrides_are_refused_with_the_parameter(make_node, overrides, message):
    with pytest.raises(ValueError, match=message):
        declare_demo(make_node(**overrides))


def test_writable_parameters_need_someone_to_take_the_changes(make_node):
    with pytest.raises(TypeError, match=r"writable parameters \['scale', 'count', 'mode'\]"):
        declare_config(make_node(), Demo)


# ----------------------------------------------------------------------------------------- changes
def test_changes_are_checked_as_a_whole_and_swapped_in_at_once(make_node):
    node = make_node()
    config, changes = declare_demo(node)
    # alone, count 9 breaks count x scale <= 4; together with scale 0.25 it holds
    refused = node.set_parameters([Parameter("count", value=9)])[0]
    assert not refused.successful and "count x scale = 4.5 must be <= 4" in refused.reason
    assert node.get_parameter("count").value == 3 and changes == []
    result = node.set_parameters_atomically(
        [Parameter("count", value=9), Parameter("scale", value=0.25)]
    )
    assert result.successful
    assert changes == [replace(config, count=9, scale=0.25)]  # one swap, both changes
    assert node.get_parameter("count").value == 9 and node.get_parameter("scale").value == 0.25
    assert not node.set_parameters([Parameter("scale", value=1)])[0].successful  # 9 x 1 > 4
    assert node.set_parameters([Parameter("mode", value="b")])[0].successful
    assert changes[-1] == replace(config, count=9, scale=0.25, mode="b")
    assert node.set_parameters([Parameter("use_sim_time", value=False)])[0].successful
    assert len(changes) == 2  # not ours: no swap


@pytest.mark.parametrize(
    "parameter, reason",
    [
        (Parameter("scale", value=0.0), r"scale=0.0 must be a finite number in \(0, 1\]"),
        (Parameter("scale", value=2.0), "scale out of range"),  # rclpy's range check, its words
        (Parameter("count", value=12), "count out of range"),
        (Parameter("count", value=2.5), "Wrong parameter type"),  # rclpy's words: no name
        (Parameter("mode", value="c"), r"mode='c' must be one of"),
        (Parameter("period_s", value=0.5), "read-only"),
    ],
)
def test_invalid_changes_are_refused_and_change_nothing(make_node, parameter, reason):
    node = make_node()
    _, changes = declare_demo(node)
    before = node.get_parameter(parameter.name).value
    result = node.set_parameters([parameter])[0]
    assert not result.successful and re.search(reason, result.reason), result.reason
    assert node.get_parameter(parameter.name).value == before and changes == []


# ------------------------------------------------------------------------------------------ files
@pytest.mark.parametrize("config_file", CONFIG_FILES, ids=lambda f: f.node_name)
def test_rcl_reads_each_config_file_as_the_defaults_with_their_types(
    make_node, config_file, tmp_path
):
    """rcl's own YAML parser: floats come as doubles (never integers), strings as strings."""
    path = tmp_path / "parameters.yaml"
    path.write_text(config_file.text())
    node = make_node(config_file.node_name, args=["--ros-args", "--params-file", str(path)])
    cls = config_file.config_class()
    fields = parameter_fields(cls)
    assert set(node._parameter_overrides) == {f.name for f in fields}
    for f in fields:
        read = node._parameter_overrides[f.name].get_parameter_value().type
        if f.default == ():  # rcl reads an empty array as no value: the declared default holds
            assert read == ParameterType.PARAMETER_NOT_SET, f.name
        else:
            array = isinstance(f.default, tuple)
            assert read == ROS_TYPES[type(f.default[0] if array else f.default), array], f.name
    assert declare_config(node, cls, on_change=lambda config: None) == cls()


@pytest.mark.parametrize(
    "node_class, config_file",
    [
        (IKNode, "iiwa_ik"),
        (SimBridgeNode, "sim_bridge"),
        (perturbation_node.PerturbationNode, "perturbation"),
        (recorder_node.RecorderNode, "recorder"),
    ],
)
def test_the_files_name_the_nodes_by_their_default_names(node_class, config_file):
    assert inspect.signature(node_class).parameters["node_name"].default == config_file
    assert config_file in {f.node_name for f in CONFIG_FILES}
