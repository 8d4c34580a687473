"""Config dataclasses whose fields are ROS parameters: declaration, validation and the YAML files.

A node's configuration is a frozen dataclass. Each field made with :func:`param` is one ROS
parameter (field name = parameter name) with its default, its description, whether it may change
at run time, and optionally a range or a set of choices. The config's ``__post_init__`` calls
:func:`check_parameters` first (type, range, choices of every field), then makes its own checks
across fields. :func:`declare_config` declares every field on a node and returns the validated
config; :func:`config_yaml` is the parameter file of the defaults. ``python -m
iiwa_common.parameters --write`` regenerates every ``config/*.yaml`` of the repository
(:data:`CONFIG_FILES`) and a unit test checks that they agree.

Types
-----
The ROS type of a field comes from its annotation: ``float``, ``int``, ``bool``, ``str`` or a
tuple of one of them (``tuple[float, ...]``, an array). A float takes an integer
(``duration_s:=10``) and becomes a float; arrays become tuples. Floats, and the elements of float
arrays, must be finite; booleans are no numbers.

This module imports no rclpy at module level (the numerical cores import :func:`param`).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from dataclasses import Field, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence, TypeVar

from .kinematics import FLANGE_OFFSET_M, JOINT_NAMES, N_JOINTS

__all__ = [
    "Range",
    "ParameterSpec",
    "param",
    "realtime_priority_param",
    "joint_names_param",
    "tool_length_param",
    "check_joint_names",
    "parameter_fields",
    "parameter_spec",
    "check_parameters",
    "check_range",
    "config_from_parameters",
    "declare_config",
    "config_yaml",
    "ConfigFile",
    "CONFIG_FILES",
    "write_config_files",
]

C = TypeVar("C")

#: The repository (an editable install): where :data:`CONFIG_FILES` are.
REPOSITORY = Path(__file__).resolve().parents[2]
_INT64 = (-(2**63), 2**63 - 1)
_SCALARS: dict[str, type] = {"float": float, "int": int, "bool": bool, "str": str}
_KIND_TEXT = {float: "a finite number", int: "an integer", bool: "a bool", str: "a string"}
_ARRAY_TEXT = {
    float: "a list of finite numbers",
    int: "a list of integers",
    bool: "a list of bools",
    str: "a list of strings",
}


@dataclass(frozen=True)
class Range:
    """Bounds of a number: ``low``, ``high`` (None: unbounded), each closed unless ``*_open``."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def __post_init__(self) -> None:
        if (self.low is None and self.low_open) or (self.high is None and self.high_open):
            raise ValueError(f"{self}: an open bound needs a value")

    def __contains__(self, value: float) -> bool:
        low, high = self.low, self.high
        return (low is None or (value > low if self.low_open else value >= low)) and (
            high is None or (value < high if self.high_open else value <= high)
        )

    def __str__(self) -> str:
        """``in (0, 1]``, ``> 0``, ``<= 60``: the words of an error message."""
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            return f"in {left}{self.low:g}, {self.high:g}{right}"
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        if self.high is not None:
            return f"{'<' if self.high_open else '<='} {self.high:g}"
        return ""


@dataclass(frozen=True)
class ParameterSpec:
    """What :func:`param` knows of a parameter beside its default (the field's metadata)."""

    description: str
    read_only: bool = True
    range: Range | None = None
    choices: tuple[Any, ...] | None = None


def param(
    default: Any,
    description: str,
    *,
    read_only: bool = True,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: Sequence[Any] | None = None,
) -> Any:
    """Dataclass field that is a ROS parameter.

    Parameters
    ----------
    default : the default value (a tuple for an array).
    description : one line; it becomes the descriptor's description and the YAML comment.
    read_only : False: the node takes changes at run time (``declare_config(on_change=...)``).
    ge, gt, le, lt : the range of a number: >=, >, <=, < a bound. It goes into the descriptor
        (``floating_point_range`` / ``integer_range``, which are closed: an open bound of a float
        is checked by :func:`check_parameters` only).
    choices : the values allowed (instead of a range).
    """
    bounds = _range(ge, gt, le, lt)
    if bounds is not None and choices is not None:
        raise ValueError(f"{description!r}: a range or choices, not both")
    spec = ParameterSpec(
        description, read_only, bounds, None if choices is None else tuple(choices)
    )
    return field(default=default, metadata={"parameter": spec})


def realtime_priority_param() -> Any:
    """Return the ``realtime_priority`` parameter of a node with a loop thread (0, read-only)."""
    return param(
        0,
        "SCHED_FIFO priority (1-99) of the loop thread and, when the node runs as its own "
        "process, of all its threads (DDS's too); 0: normal scheduling. Needs CAP_SYS_NICE or an "
        "rtprio limit; if refused, the node warns and runs with normal scheduling.",
        ge=0,
        le=99,
    )


def joint_names_param() -> Any:
    """Return the ``joint_names`` parameter: the robot's seven joint names (read-only)."""
    return param(
        tuple(JOINT_NAMES),
        "Names of the seven joints, base to flange, in joint states (matched by name) and "
        "commands (in this order); lbr_fri_ros2_stack: lbr_A1 .. lbr_A7.",
    )


def tool_length_param(read_only: bool = True) -> Any:
    """Return the ``tool_length_m`` parameter: the end effector past KUKA's flange [m].

    The nodes' model is :func:`iiwa_common.kinematics.iiwa14_flange_model` of it.
    """
    return param(
        0.0,
        "Tool length past KUKA's flange <prefix>link_ee along its z axis [m]: the end effector "
        "(targets, measured pose, the hand) is that frame (-0.0061: the thesis's frame 7).",
        read_only=read_only,
        ge=-FLANGE_OFFSET_M,
    )


def check_joint_names(names: Sequence[str]) -> None:
    """Raise ``ValueError`` unless ``names`` are seven distinct, non-empty joint names."""
    if len(names) != N_JOINTS or len(set(names)) != N_JOINTS or not all(names):
        raise ValueError(f"joint_names={list(names)} must be {N_JOINTS} distinct, non-empty names")


def _range(ge: float | None, gt: float | None, le: float | None, lt: float | None) -> Range | None:
    if (ge is not None and gt is not None) or (le is not None and lt is not None):
        raise ValueError("one lower and one upper bound at most")
    low, high = (gt if ge is None else ge), (lt if le is None else le)
    if low is None and high is None:
        return None
    return Range(low, high, low_open=gt is not None, high_open=lt is not None)


def parameter_fields(cls: type) -> tuple[Field, ...]:
    """Return the fields of a config dataclass that are ROS parameters (made by :func:`param`)."""
    return tuple(f for f in fields(cls) if f.init and "parameter" in f.metadata)


def parameter_spec(f: Field) -> ParameterSpec:
    """Return the :class:`ParameterSpec` of a field of :func:`parameter_fields`."""
    return f.metadata["parameter"]


@dataclass(frozen=True)
class _Parameter:
    """A parameter field with its type resolved: ``element`` (float, int, bool, str), ``array``."""

    name: str
    default: Any
    spec: ParameterSpec
    element: type
    array: bool

    def normalised(self, value: Any) -> Any:
        """Return ``value`` in the field's form (floats, tuples); ``ValueError`` if invalid."""
        spec, element = self.spec, self.element
        if self.array:
            items = None if isinstance(value, (str, bytes)) else _tuple_or_none(value)
            if items is None or not all(_is_a(element, v) for v in items):
                raise ValueError(f"{self.name}={value!r} must be {_ARRAY_TEXT[element]}")
            return tuple(float(v) for v in items) if element is float else items
        if spec.choices is not None:
            if _is_a(element, value) and value in spec.choices:
                return float(value) if element is float else value
            raise ValueError(f"{self.name}={value!r} must be one of {spec.choices}")
        if _is_a(element, value) and (spec.range is None or value in spec.range):
            return float(value) if element is float else value
        what = f"{_KIND_TEXT[element]} {spec.range or ''}".rstrip()
        raise ValueError(f"{self.name}={value!r} must be {what}")

    def descriptor(self) -> Any:
        """Return the rcl_interfaces ParameterDescriptor of this parameter."""
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

        spec, bounds = self.spec, self.spec.range
        # floats take integers too (duration_s:=10): rclpy then checks no type, the config does
        descriptor = ParameterDescriptor(
            description=spec.description,
            read_only=spec.read_only,
            dynamic_typing=self.element is float and self.default != (),
        )
        if spec.choices is not None:
            descriptor.additional_constraints = f"one of {spec.choices}"
        elif bounds is not None:
            descriptor.additional_constraints = f"{_KIND_TEXT[self.element]} {bounds}"
            if self.element is float:  # step 0: continuous; an open bound stays the config's
                descriptor.floating_point_range = [
                    FloatingPointRange(
                        from_value=-math.inf if bounds.low is None else float(bounds.low),
                        to_value=math.inf if bounds.high is None else float(bounds.high),
                        step=0.0,
                    )
                ]
            elif self.element is int:  # integer bounds close exactly
                low = _INT64[0] if bounds.low is None else math.ceil(bounds.low) + bounds.low_open
                high = (
                    _INT64[1]
                    if bounds.high is None
                    else math.floor(bounds.high) - bounds.high_open
                )
                descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
        return descriptor

    def ros_default(self) -> Any:
        """Return the default as rclpy declares it: a list for an array, its type if empty."""
        if self.default == ():
            from rclpy.parameter import Parameter

            # an empty array has no type rclpy could infer
            return {
                float: Parameter.Type.DOUBLE_ARRAY,
                int: Parameter.Type.INTEGER_ARRAY,
                bool: Parameter.Type.BOOL_ARRAY,
                str: Parameter.Type.STRING_ARRAY,
            }[self.element]
        return list(self.default) if self.array else self.default


def _is_a(element: type, value: Any) -> bool:
    if element is float:
        return (
            isinstance(value, (int, float))
            and not isinstance(value, bool)
            and math.isfinite(value)
        )
    if element is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, element)


def _tuple_or_none(value: Any) -> tuple[Any, ...] | None:
    try:
        return tuple(value)
    except TypeError:
        return None


def _parameters(cls: type) -> tuple[_Parameter, ...]:
    cached = _PARAMETERS.get(cls)
    if cached is not None:
        return cached
    parameters = []
    for f in parameter_fields(cls):
        annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        array = annotation.startswith("tuple[") and annotation.endswith(", ...]")
        element = _SCALARS.get(annotation[len("tuple[") : -len(", ...]")] if array else annotation)
        if element is None:
            raise TypeError(
                f"{cls.__name__}.{f.name}: a parameter is float, int, bool, str or a "
                f"tuple[..., ...] of one of them, not {f.type!r}"
            )
        parameters.append(_Parameter(f.name, f.default, parameter_spec(f), element, array))
    _PARAMETERS[cls] = tuple(parameters)
    return _PARAMETERS[cls]


_PARAMETERS: dict[type, tuple[_Parameter, ...]] = {}  # by config class


def check_parameters(config: Any) -> None:
    """Check every parameter field of ``config`` (type, range, choices) and normalise it in place.

    Called first in a config's ``__post_init__``: integers given for floats become floats, arrays
    tuples (``object.__setattr__``, so frozen dataclasses too).

    Raises
    ------
    ValueError
        Naming the first invalid parameter, e.g. ``period_s=0.0 must be a finite number > 0``.
    """
    for parameter in _parameters(type(config)):
        value = getattr(config, parameter.name)
        normal = parameter.normalised(value)
        if normal is not value:
            object.__setattr__(config, parameter.name, normal)


def check_range(
    name: str,
    value: Any,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is a finite number in the range.

    For the bounds that depend on other values (``fade_s <= duration_s``); fixed bounds belong in
    :func:`param`.
    """
    spec = ParameterSpec("", range=_range(ge, gt, le, lt))
    _Parameter(name, value, spec, float, False).normalised(value)


def config_from_parameters(cls: type[C], values: Mapping[str, Any]) -> C:
    """Make ``cls`` from ROS parameter values by name (missing names keep their defaults).

    Raises
    ------
    ValueError
        For an unknown name (``unknown parameters [...]; known: [...]``) or an invalid value.
    """
    _refuse_unknown(cls, values)
    return cls(**values)


def _refuse_unknown(cls: type, names: Iterable[str]) -> None:
    known = {p.name for p in _parameters(cls)}
    unknown = sorted(set(names) - known)
    if unknown:
        raise ValueError(f"unknown parameters {unknown}; known: {sorted(known)}")


def declare_config(node: Any, cls: type[C], *, on_change: Callable[[C], None] | None = None) -> C:
    """Declare every parameter of ``cls`` on ``node`` and return the validated config.

    Parameters
    ----------
    node : an rclpy Node whose ``parameter_overrides`` (and parameter files) give the values.
    cls : the config dataclass; each :func:`param` field becomes a parameter, read-only or not.
    on_change : needed if ``cls`` has writable parameters: a set-parameters callback then checks
        every change as a whole config and, if it is valid, passes the new config to
        ``on_change`` (from the thread that sets the parameters: the executor's) before the node
        takes the values; an invalid change is refused with the reason and changes nothing.

    Raises
    ------
    ValueError
        For an override of an undeclared name (rclpy would drop it silently; ``use_sim_time`` is
        rclpy's own), a value of the wrong type or out of range, or a value the config refuses;
        the message names the parameter.
    """
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.exceptions import (
        InvalidParameterTypeException,
        InvalidParameterValueException,
        ParameterUninitializedException,
    )

    parameters = _parameters(cls)
    writable = [p.name for p in parameters if not p.spec.read_only]
    if writable and on_change is None:
        raise TypeError(f"{cls.__name__} has writable parameters {writable}: pass on_change")
    overrides = node._parameter_overrides
    _refuse_unknown(cls, set(overrides) - {"use_sim_time"})
    values = {}
    for parameter in parameters:
        try:
            node.declare_parameter(parameter.name, parameter.ros_default(), parameter.descriptor())
        except (InvalidParameterTypeException, InvalidParameterValueException) as err:
            if parameter.name in overrides:  # say it in our words where they apply
                parameter.normalised(overrides[parameter.name].value)
            raise ValueError(f"{parameter.name}: {err}") from err
        try:
            values[parameter.name] = node.get_parameter(parameter.name).value
        except ParameterUninitializedException:  # rcl reads `name: []` of a file as no value
            values[parameter.name] = ()
    config = config_from_parameters(cls, values)
    if on_change is not None:
        current: list[Any] = [config]  # the config in force
        names = {p.name for p in parameters}

        def on_set_parameters(changed: list[Any]) -> Any:
            changes = {p.name: p.value for p in changed if p.name in names}
            if not changes:
                return SetParametersResult(successful=True)
            try:
                new = replace(current[0], **changes)
            except (ValueError, TypeError) as err:
                return SetParametersResult(successful=False, reason=str(err))
            current[0] = new
            on_change(new)
            return SetParametersResult(successful=True)

        node.add_on_set_parameters_callback(on_set_parameters)
    return config


# ------------------------------------------------------------------------------------------ YAML
def _yaml_value(value: Any) -> str:
    """Write a parameter value so that rcl's YAML parser and PyYAML read back the same type."""
    if isinstance(value, tuple):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        # a decimal point always: rcl reads 1 as an integer, PyYAML (YAML 1.1) 1e-06 as a string
        mantissa, e, exponent = repr(value).partition("e")
        return f"{mantissa}{'' if '.' in mantissa else '.0'}{e}{exponent}"
    if isinstance(value, str):
        return json.dumps(value)  # quoted: YAML 1.1 reads a bare y, no or 1.0 as no string
    return str(value)


def config_yaml(cls: type, node_name: str, header: Sequence[str]) -> str:
    """Return the parameter file of ``cls``'s defaults: a header, each parameter under its comment.

    In a config with writable parameters the read-only ones say so.
    """
    parameters = _parameters(cls)
    mixed = len({p.spec.read_only for p in parameters}) > 1
    lines = [f"# {line}" for line in header]
    lines.append(
        f"# Generated from {cls.__module__}.{cls.__qualname__}: "
        "python -m iiwa_common.parameters --write"
    )
    lines += [f"{node_name}:", "  ros__parameters:"]
    for p in parameters:
        note = " (read-only)" if mixed and p.spec.read_only else ""
        lines.append(f"    # {p.spec.description}{note}")
        lines.append(f"    {p.name}: {_yaml_value(p.default)}")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class ConfigFile:
    """A generated parameter file: its path in the repository, config class, node name, header."""

    path: str
    config: str  # "module:Class", imported only when the file is generated
    node_name: str
    header: tuple[str, ...]

    def config_class(self) -> type:
        """Return the config dataclass (imports its module)."""
        module, _, name = self.config.partition(":")
        return getattr(importlib.import_module(module), name)

    def text(self) -> str:
        """Return what the file must hold."""
        return config_yaml(self.config_class(), self.node_name, self.header)


#: Every config/*.yaml of the repository and what it is generated from.
CONFIG_FILES = (
    ConfigFile(
        "iiwa_ik_node/config/iiwa_ik.yaml",
        "iiwa_ik_node.ik_core:IKConfig",
        "iiwa_ik",
        (
            "Parameters of the iiwa_ik node (iiwa_ik_node/ik_node.py); the defaults of",
            "IKConfig (ik_core.py). Angles in rad, lengths in m, times in s.",
            "Read-only parameters take effect at start only; the others may change at run time.",
            "Run: iiwa_ik --ros-args --params-file iiwa_ik_node/config/iiwa_ik.yaml",
        ),
    ),
    ConfigFile(
        "sim_bridge/config/sim_bridge.yaml",
        "sim_bridge.sim_core:SimConfig",
        "sim_bridge",
        (
            "Parameters of the sim_bridge node (sim_bridge/bridge_node.py); the defaults of",
            "SimConfig (sim_core.py). Angles in rad, lengths in m, times in s; matrices 3x3",
            "row-major in the base frame iiwa_link_0. All read-only.",
            "Run: sim_bridge --ros-args --params-file sim_bridge/config/sim_bridge.yaml",
        ),
    ),
    ConfigFile(
        "stiffness_node/config/perturbation.yaml",
        "stiffness_node.perturbation:PerturbationNodeConfig",
        "perturbation",
        (
            "Parameters of the perturbation node (stiffness_node/perturbation_node.py); the",
            "defaults of PerturbationNodeConfig (perturbation.py).",
            "Lengths in m, times in s, rates in Hz. All read-only (fixed for the trial).",
            "Run: perturbation --ros-args --params-file stiffness_node/config/perturbation.yaml",
        ),
    ),
    ConfigFile(
        "stiffness_node/config/recorder.yaml",
        "stiffness_node.recorder:RecorderConfig",
        "recorder",
        (
            "Parameters of the recorder node (stiffness_node/recorder_node.py); the defaults of",
            "RecorderConfig (recorder.py). Times in s. All read-only.",
            "The recorded topics are the table EXPERIMENT_TOPICS plus extra_topics.",
            "Run: recorder --ros-args --params-file stiffness_node/config/recorder.yaml \\",
            "       -p output_path:=bags/trial_1",
        ),
    ),
)


def write_config_files(root: Path = REPOSITORY, *, check: bool = False) -> list[Path]:
    """Write every file of :data:`CONFIG_FILES` under ``root``; the paths that changed.

    With ``check`` nothing is written: the paths that differ from what they must hold.
    """
    changed = []
    for config_file in CONFIG_FILES:
        path = root / config_file.path
        text = config_file.text()
        if not path.is_file() or path.read_text() != text:
            changed.append(path)
            if not check:
                path.write_text(text)
    return changed


def main(argv: Sequence[str] | None = None) -> int:
    """Check (exit 1 if one differs) or regenerate (``--write``) the files; the module's CLI."""
    parser = argparse.ArgumentParser(
        prog="python -m iiwa_common.parameters",
        description="Check (default) or regenerate the config/*.yaml files from their classes.",
    )
    parser.add_argument("--write", action="store_true", help="regenerate the files that differ")
    parser.add_argument("--root", type=Path, default=REPOSITORY, help="the repository")
    args = parser.parse_args(argv)
    changed = write_config_files(args.root, check=not args.write)
    for path in changed:
        print(f"{'wrote' if args.write else 'differs from its config class:'} {path}")
    return 1 if changed and not args.write else 0


if __name__ == "__main__":
    sys.exit(main())
