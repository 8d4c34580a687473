"""The parameter system (iiwa_common.parameters) without ROS: checks, ranges, the YAML files.

Declaring on a node (descriptors, overrides, run-time changes): tests/ros/test_declare_config.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from parameter_demo import Demo

from iiwa_common import parameters
from iiwa_common.parameters import (
    CONFIG_FILES,
    REPOSITORY,
    Range,
    check_parameters,
    check_range,
    config_from_parameters,
    config_yaml,
    param,
    parameter_fields,
    parameter_spec,
    write_config_files,
)


# ------------------------------------------------------------------------------------------ checks
@pytest.mark.parametrize(
    "name, value, message",
    [
        ("period_s", 0.0, "period_s=0.0 must be a finite number > 0"),
        ("period_s", -1e-9, "period_s=-1e-09 must be a finite number > 0"),
        ("period_s", math.nan, "period_s=nan must be a finite number > 0"),
        ("period_s", math.inf, "period_s=inf must be a finite number > 0"),
        ("period_s", True, "period_s=True must be a finite number > 0"),
        ("period_s", "fast", "period_s='fast' must be a finite number > 0"),
        ("period_s", None, "period_s=None must be a finite number > 0"),
        ("scale", 0.0, r"scale=0.0 must be a finite number in \(0, 1\]"),
        ("scale", 1.0000001, r"scale=1.0000001 must be a finite number in \(0, 1\]"),
        ("count", 0, r"count=0 must be an integer in \[1, 10\]"),
        ("count", 11, r"count=11 must be an integer in \[1, 10\]"),
        ("count", 2.0, r"count=2.0 must be an integer in \[1, 10\]"),
        ("count", True, r"count=True must be an integer in \[1, 10\]"),
        ("mode", "c", r"mode='c' must be one of \('a', 'b'\)"),
        ("mode", 1, r"mode=1 must be one of \('a', 'b'\)"),
        ("gains", "12", "gains='12' must be a list of finite numbers"),
        ("gains", (1.0, math.nan), r"gains=\(1.0, nan\) must be a list of finite numbers"),
        ("gains", 3.0, "gains=3.0 must be a list of finite numbers"),
        ("names", ("x", 1), r"names=\('x', 1\) must be a list of strings"),
        ("enabled", 1, "enabled=1 must be a bool"),
        ("label", 5, "label=5 must be a string"),
    ],
)
def test_invalid_values_are_refused_with_the_parameter_and_the_rule(name, value, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        Demo(**{name: value})


@pytest.mark.parametrize(
    "name, value, stored",
    [
        ("period_s", 1e-300, 1e-300),  # an open bound: anything above it
        ("period_s", 2, 2.0),  # an integer for a float becomes the float
        ("scale", 1.0, 1.0),  # a closed bound is in
        ("scale", 1, 1.0),
        ("count", 1, 1),
        ("count", 4, 4),
        ("mode", "b", "b"),
        ("gains", [1, 2.5], (1.0, 2.5)),  # ROS gives lists (or array.array): tuples of floats
        ("gains", np.array([3.0]), (3.0,)),
        ("gains", (), ()),
        ("names", ["x", "y"], ("x", "y")),
        ("enabled", True, True),
    ],
)
def test_valid_values_are_kept_in_the_fields_form(name, value, stored):
    kept = getattr(Demo(**{name: value}), name)
    assert kept == stored and type(kept) is type(stored)
    if isinstance(stored, tuple):
        assert [type(v) for v in kept] == [type(v) for v in stored]


def test_the_config_checks_across_fields_after_the_parameters():
    with pytest.raises(ValueError, match="count x scale = 5 must be <= 4"):
        Demo(count=10)
    with pytest.raises(ValueError, match="count=20"):  # the parameter's own rule comes first
        Demo(count=20)
    assert replace(Demo(), count=8, scale=0.5).count == 8


@pytest.mark.parametrize(
    "bounds, inside, outside, text",
    [
        (Range(0.0, None, low_open=True), [1e-300, 1e300], [0.0, -1.0], "> 0"),
        (Range(0.0), [0.0, 5.0], [-1e-300], ">= 0"),
        (Range(None, 60.0), [-1e300, 60.0], [60.000001], "<= 60"),
        (Range(None, 60.0, high_open=True), [59.999], [60.0], "< 60"),
        (Range(1e-4, 0.1), [1e-4, 0.1], [9.9e-5, 0.10001], "in [0.0001, 0.1]"),
        (Range(0.0, 1.0, low_open=True, high_open=True), [0.5], [0.0, 1.0], "in (0, 1)"),
    ],
)
def test_a_range_holds_its_bounds(bounds, inside, outside, text):
    assert all(v in bounds for v in inside) and not any(v in bounds for v in outside)
    assert str(bounds) == text


def test_check_range_is_the_same_rule_for_bounds_known_only_at_run_time():
    check_range("fade_s", 22.5, ge=0.0, le=22.5)
    with pytest.raises(ValueError, match=r"^fade_s=22.6 must be a finite number in \[0, 22.5\]$"):
        check_range("fade_s", 22.6, ge=0.0, le=22.5)
    with pytest.raises(ValueError, match="hold_s=True"):
        check_range("hold_s", True, ge=0.0)


def test_declarations_that_cannot_hold_are_refused():
    with pytest.raises(ValueError, match="open bound needs a value"):
        Range(None, 1.0, low_open=True)
    with pytest.raises(ValueError, match="a range or choices, not both"):
        param(1, "x", ge=0, choices=(1, 2))
    with pytest.raises(ValueError, match="one lower and one upper bound at most"):
        param(1.0, "x", ge=0.0, gt=0.0)

    @dataclass(frozen=True)
    class Unsupported:
        impedance: complex = param(1j, "A complex number is no ROS parameter.")

    with pytest.raises(TypeError, match="Unsupported.impedance"):
        check_parameters(Unsupported())


def test_unknown_names_are_refused_with_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown parameters \['cuont'\]; known: \['count', "):
        config_from_parameters(Demo, {"cuont": 3})
    assert config_from_parameters(Demo, {"count": 4, "gains": [1, 2]}) == Demo(count=4)


# ------------------------------------------------------------------------------------------ YAML
@pytest.mark.parametrize(
    "value, text",
    [
        (5e-05, "5.0e-05"),  # PyYAML (YAML 1.1) reads 5e-05 as a string
        (1e16, "1.0e+16"),
        (1.5e-3, "0.0015"),
        (2.0, "2.0"),  # rcl reads 2 as an integer
        (-1.3, "-1.3"),
        (3, "3"),
        (True, "true"),
        ("y", '"y"'),  # bare, YAML 1.1 reads a bool
        ("", '""'),
        ((), "[]"),
        ((0.0, 1.0), "[0.0, 1.0]"),
        (("x", "y"), '["x", "y"]'),
    ],
)
def test_yaml_values_read_back_as_the_same_type(value, text):
    assert parameters._yaml_value(value) == text
    read = yaml.safe_load(f"v: {text}")["v"]
    expected = list(value) if isinstance(value, tuple) else value
    assert read == expected and type(read) is type(expected)


def test_random_floats_read_back_exactly_as_floats():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.standard_normal(200), 10.0 ** rng.uniform(-300, 300, 200)])
    for value in map(float, values):
        read = yaml.safe_load(f"v: {parameters._yaml_value(value)}")["v"]
        assert type(read) is float and read == value


def test_the_file_of_a_config_lists_every_parameter_under_its_description():
    text = config_yaml(Demo, "demo", ["Demo parameters.", "Second line."])
    lines = text.splitlines()
    assert lines[:2] == ["# Demo parameters.", "# Second line."]
    assert "python -m iiwa_common.parameters --write" in lines[2]
    assert lines[3:5] == ["demo:", "  ros__parameters:"]
    names = [f.name for f in parameter_fields(Demo)]
    assert lines[5::2] == [
        f"    # {parameter_spec(f).description}" + (" (read-only)" * parameter_spec(f).read_only)
        for f in parameter_fields(Demo)
    ]  # read-only marked: Demo has writable parameters too
    assert [line.split(":")[0].strip() for line in lines[6::2]] == names
    values = yaml.safe_load(text)["demo"]["ros__parameters"]
    assert config_from_parameters(Demo, values) == Demo()


def test_every_config_file_of_the_repository_is_listed():
    on_disk = {str(p.relative_to(REPOSITORY)) for p in REPOSITORY.glob("*/config/*.yaml")}
    assert on_disk == {f.path for f in CONFIG_FILES}


@pytest.mark.parametrize("config_file", CONFIG_FILES, ids=lambda f: f.node_name)
def test_config_file_equals_what_its_class_generates(config_file):
    on_disk = (REPOSITORY / config_file.path).read_text()
    assert on_disk == config_file.text(), "regenerate: python -m iiwa_common.parameters --write"


@pytest.mark.parametrize("config_file", CONFIG_FILES, ids=lambda f: f.node_name)
def test_config_file_reads_back_as_the_defaults(config_file):
    cls = config_file.config_class()
    document = yaml.safe_load((REPOSITORY / config_file.path).read_text())
    values = document[config_file.node_name]["ros__parameters"]
    defaults = {f.name: f.default for f in parameter_fields(cls)}
    assert values == {k: list(v) if isinstance(v, tuple) else v for k, v in defaults.items()}
    for name, default in defaults.items():  # with the types: 0.0 stays a float, "1" a string
        items = (
            zip(values[name], default, strict=True)
            if isinstance(default, tuple)
            else [(values[name], default)]
        )
        assert all(type(read) is type(d) for read, d in items), name
    assert config_from_parameters(cls, values) == cls()
    assert all(parameter_spec(f).description for f in parameter_fields(cls))


def test_write_config_files_writes_what_differs_and_check_writes_nothing(tmp_path: Path):
    for config_file in CONFIG_FILES:
        (tmp_path / config_file.path).parent.mkdir(parents=True, exist_ok=True)
    first = CONFIG_FILES[0]
    (tmp_path / first.path).write_text(first.text())
    expected = [tmp_path / f.path for f in CONFIG_FILES[1:]]
    assert write_config_files(tmp_path, check=True) == expected
    assert not (tmp_path / CONFIG_FILES[1].path).exists()
    assert parameters.main(["--root", str(tmp_path)]) == 1
    assert parameters.main(["--root", str(tmp_path), "--write"]) == 0
    assert write_config_files(tmp_path, check=True) == []
    assert parameters.main(["--root", str(tmp_path)]) == 0
    assert all((tmp_path / f.path).read_text() == f.text() for f in CONFIG_FILES)
