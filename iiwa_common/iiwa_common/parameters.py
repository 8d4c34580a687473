"""Frozen config dataclasses whose fields are ROS parameters: declaration, coercion and the YAML file.

The pattern of :class:`iiwa_ik_node.ik_core.IKConfig`, shared by the simulator, perturbation and
recorder nodes: each field is made with :func:`param` (default + description), the node declares
every field as a read-only parameter (:func:`declare_config`), and ``config/<node>.yaml`` is
generated from the same fields (:func:`parameters_yaml`; a test checks that file against it).

This module imports no rclpy at module level (the cores import :func:`param` from it).
"""

from __future__ import annotations

import json
import math
from dataclasses import Field, field, fields
from typing import Any, Mapping, Sequence, TypeVar

import yaml

__all__ = [
    "param",
    "parameter_fields",
    "coerce_parameter_values",
    "config_from_parameters",
    "parameters_yaml",
    "declare_config",
    "check_finite",
]

C = TypeVar("C")


def param(default: Any, description: str) -> Any:
    """Dataclass field that doubles as a ROS parameter declaration (default and description)."""
    return field(default=default, metadata={"description": description})


def parameter_fields(cls: type) -> tuple[Field, ...]:
    """The fields of a config dataclass that are ROS parameters (those made with :func:`param`)."""
    return tuple(f for f in fields(cls) if f.init and "description" in f.metadata)


def check_finite(
    name: str,
    value: Any,
    *,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
) -> None:
    """``ValueError`` naming ``name`` unless ``value`` is a finite real in ``[low, high]`` (``(low, high]``)."""
    ok = (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and (value > low if low_open else value >= low)
        and value <= high
    )
    if not ok:
        bracket = "(" if low_open else "["
        raise ValueError(
            f"{name}={value!r} must be a finite number in {bracket}{low:g}, {high:g}]"
        )


def coerce_parameter_values(cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
    """Parameter values by name, checked against ``cls``'s parameter names and made field-shaped.

    A float parameter given as an integer (``duration_s:=10``) becomes a float; arrays (ROS gives
    lists or ``array.array``) become tuples, of floats where the default holds floats.
    """
    by_name = {f.name: f for f in parameter_fields(cls)}
    unknown = set(values) - set(by_name)
    if unknown:
        raise ValueError(f"unknown parameters {sorted(unknown)}; known: {sorted(by_name)}")
    return {name: _coerce(by_name[name].default, value) for name, value in values.items()}


def _coerce(default: Any, value: Any) -> Any:
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(default, tuple) and value is not None and not isinstance(value, str):
        items = tuple(value)
        if default and isinstance(default[0], float):
            return tuple(
                float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in items
            )
        return items
    return value


def config_from_parameters(cls: type[C], values: Mapping[str, Any]) -> C:
    """``cls`` from ROS parameter values by name (missing names keep their defaults)."""
    return cls(**coerce_parameter_values(cls, values))


def _yaml_value(value: Any) -> str:
    """YAML of a parameter value; strings always quoted (rcl's YAML 1.1 parser reads a bare y as a bool)."""
    if isinstance(value, tuple):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return json.dumps(value)
    return yaml.safe_dump(value).strip().removesuffix("...").strip()


def parameters_yaml(cls: type, node_name: str, header: Sequence[str]) -> str:
    """The ROS parameter file of ``cls``'s defaults: each parameter under its description."""
    lines = [f"# {line}" if line else "#" for line in header]
    lines += [f"{node_name}:", "  ros__parameters:"]
    for f in parameter_fields(cls):
        lines.append(f"    # {f.metadata['description']}")
        lines.append(f"    {f.name}: {_yaml_value(f.default)}")
    return "\n".join(lines) + "\n"


def declare_config(node: Any, cls: type[C]) -> C:
    """Declare every parameter of ``cls`` on ``node`` (read-only) and return the validated config.

    Raises
    ------
    ValueError
        For an override of an undeclared name (rclpy would drop it silently), a value of the wrong
        type, or a value the config refuses; the message names the parameter.
    """
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
    from rclpy.parameter import Parameter

    names = {f.name for f in parameter_fields(cls)}
    unknown = sorted(set(node._parameter_overrides) - names - {"use_sim_time"})
    if unknown:
        raise ValueError(f"unknown parameters {unknown}; known: {sorted(names)}")
    for f in parameter_fields(cls):
        # floats take integers too (duration_s:=10); the config validates every value
        floats = isinstance(f.default, float) or (
            isinstance(f.default, tuple) and f.default and isinstance(f.default[0], float)
        )
        descriptor = ParameterDescriptor(
            description=f.metadata["description"], read_only=True, dynamic_typing=bool(floats)
        )
        # an empty array has no type rclpy can infer: declare string arrays by type
        default = (
            Parameter.Type.STRING_ARRAY
            if f.default == ()
            else (list(f.default) if isinstance(f.default, tuple) else f.default)
        )
        try:
            node.declare_parameter(f.name, default, descriptor)
        except InvalidParameterTypeException as err:
            raise ValueError(f"{f.name}: {err}") from err
    values = {}
    for f in parameter_fields(cls):
        try:
            values[f.name] = node.get_parameter(f.name).value
        except (
            ParameterUninitializedException
        ):  # an empty array: rcl drops `name: []` of a params file
            values[f.name] = ()
    return config_from_parameters(cls, values)
