"""Declaring the parameter tables on an rclpy node, with descriptors and ranges."""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rcl_interfaces.msg import Parameter as ParameterMsg
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterUninitializedException,
)
from rclpy.node import Node
from rclpy.parameter import Parameter, get_parameter_value

from mstrack_node.parameters import ParamSpec, is_box

_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
    list: ParameterType.PARAMETER_DOUBLE_ARRAY,
}


class ParameterError(ValueError):
    """A parameter given to a node that it cannot run with."""


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The ParameterDescriptor of a spec: type, description, range."""
    desc = ParameterDescriptor(
        name=spec.name,
        type=_TYPES[spec.kind],
        description=spec.description,
        additional_constraints=f"allowed: {spec.allowed()}",
        read_only=True,
    )
    if spec.kind is float and (spec.low is not None or spec.high is not None):
        desc.floating_point_range = [
            FloatingPointRange(
                from_value=float(spec.low if spec.low is not None else -1e308),
                to_value=float(spec.high if spec.high is not None else 1e308),
                step=0.0,
            )
        ]
    if spec.kind is int and (spec.low is not None or spec.high is not None):
        desc.integer_range = [
            IntegerRange(
                from_value=int(spec.low if spec.low is not None else -(2**62)),
                to_value=int(spec.high if spec.high is not None else 2**62),
                step=1,
            )
        ]
    return desc


def declare_parameters(node: Node, specs: Iterable[ParamSpec]) -> dict[str, Any]:
    """Declare every spec on `node` and return the values; ParameterError names the bad one."""
    values: dict[str, Any] = {}
    for spec in specs:
        default = list(spec.default) if spec.kind is list else spec.default
        # an empty list carries no type: declare such a parameter as a typed, unset double
        # array (its value is then the empty default unless the parameter file sets one)
        untyped = spec.kind is list and not default
        try:
            if node.has_parameter(spec.name):  # use_sim_time: rclpy declares it itself
                value = node.get_parameter(spec.name).value
            elif untyped:
                param = node.declare_parameter(
                    spec.name, Parameter.Type.DOUBLE_ARRAY, descriptor(spec)
                )
                value = param.value if param.type_ != Parameter.Type.NOT_SET else []
            else:
                value = node.declare_parameter(spec.name, default, descriptor(spec)).value
        except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
            # ROS types 30 as an integer, which a double parameter refuses
            hint = (
                " (write a number with a decimal point, e.g. 30.0 for 30)"
                if spec.kind in (float, list) and "of type 'INTEGER" in str(exc)
                else ""
            )
            raise ParameterError(
                f"parameter '{spec.name}': {exc}; allowed: {spec.allowed()}{hint}"
            ) from None
        except ParameterUninitializedException:
            raise ParameterError(
                f"parameter '{spec.name}' is required; allowed: {spec.allowed()}"
            ) from None
        if spec.kind is list:
            value = [float(v) for v in (value or [])]  # an empty list cannot carry its type
            if spec.length is not None and len(value) != spec.length:
                raise ParameterError(
                    f"parameter '{spec.name}': {value} has {len(value)} entries; "
                    f"allowed: {spec.allowed()}"
                )
            if not all(math.isfinite(v) for v in value) or (spec.box and not is_box(value)):
                raise ParameterError(f"parameter '{spec.name}': {value}; allowed: {spec.allowed()}")
        if spec.kind is str and spec.choices and value not in spec.choices:
            raise ParameterError(f"parameter '{spec.name}': {value!r}; allowed: {spec.allowed()}")
        values[spec.name] = value
    return values


def _ros_arguments(argv: list[str]) -> list[list[str]]:
    """The tokens of every `--ros-args ... [--]` block of a command line."""
    blocks: list[list[str]] = []
    inside = False
    for arg in argv:
        if arg == "--ros-args":
            blocks.append([])
            inside = True
        elif arg == "--":
            inside = False
        elif inside:
            blocks[-1].append(arg)
    return blocks


def _options(argv: list[str], names: tuple[str, ...]) -> list[str]:
    """The values of the ROS options `names` (e.g. `-p`, `--param`) in the --ros-args of argv."""
    values = []
    for block in _ros_arguments(argv):
        for flag, value in zip(block, block[1:], strict=False):
            if flag in names:
                values.append(value)
    return values


def parameter_files(argv: list[str]) -> list[str]:
    """The `--params-file`s of the command line `argv`, in order."""
    return _options(argv, ("--params-file",))


def command_line_sources(argv: list[str], node_name: str) -> list[tuple[str, set[str]]]:
    """(where, the parameter names it gives the node) of each `--params-file` of the command
    line `argv` (its section of the node and its `/**`), then of its `-p` assignments ("-p"),
    in the order they apply (`shadowed_command_line_parameters` makes `-p` win)."""
    node = _node_name(argv, node_name)
    sources = [(f, node_section_keys(f, node, wildcard=True)) for f in parameter_files(argv)]
    assigned = {a.partition(":=")[0] for a in _options(argv, ("-p", "--param"))}
    return [*sources, ("-p", assigned)]


def node_section_keys(params_file: str, node_name: str, wildcard: bool = False) -> set[str]:
    """The parameter names that the section of `node_name` (`world:` or `/world:`; with
    `wildcard` also `/**:`) of a ROS 2 parameter file sets; empty if it cannot be read."""
    try:
        doc = yaml.safe_load(Path(params_file).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return set()  # rcl has read it already; what it refuses it names itself
    if not isinstance(doc, dict):
        return set()
    keys: set[str] = set()
    for section, body in doc.items():
        mine = str(section).strip("/") == node_name or (wildcard and section == "/**")
        if not mine or not isinstance(body, dict):
            continue
        params = body.get("ros__parameters")
        if isinstance(params, dict):
            keys.update(str(k) for k in params)
    return keys


def _node_name(argv: list[str], default: str) -> str:
    """The node's name: `default`, or what `-r __node:=NAME` on the command line makes it."""
    node = default
    for remap in _options(argv, ("-r", "--remap")):
        if remap.startswith("__node:="):
            node = remap.split(":=", 1)[1]
    return node


def refuse_unknown_parameters(node: Node, argv: list[str]) -> None:
    """ParameterError naming a parameter that the command line `argv` gives `node` (a `-p`,
    or a key of its own or the wildcard section of a `--params-file`) but that the node
    does not declare: rclpy ignores such a name, so a misspelt `-p step_perod_s:=0.2`
    would run as if it were not there. Names the nearest declared ones, and all of them."""
    name = node.get_name()
    given = {a.partition(":=")[0] for a in _options(argv, ("-p", "--param"))}
    for params_file in parameter_files(argv):
        given |= node_section_keys(params_file, name, wildcard=True)
    # qos_overrides.* are declared only for publishers that allow them (rclpy's feature)
    unknown = sorted(
        k for k in given if not node.has_parameter(k) and not k.startswith("qos_overrides.")
    )
    if not unknown:
        return
    known = sorted(node.list_parameters([], 0).names)  # depth 0: every declared name
    near = difflib.get_close_matches(unknown[0], known, n=3)
    hint = f" (did you mean {' or '.join(near)}?)" if near else ""
    raise ParameterError(
        f"parameter '{unknown[0]}': unknown to node '{name}'{hint}; allowed: " + ", ".join(known)
    )


def shadowed_command_line_parameters(argv: list[str], node_name: str) -> list[Parameter]:
    """The `-p NAME:=VALUE` of the command line `argv` whose NAME the `node_name:` section of
    one of its `--params-file`s also sets, as Parameters (typed as `ros2 param set` types a
    value), for the node's `parameter_overrides`.

    ROS 2 reads `-p` as a wildcard (`/**`) assignment, and a parameter file's section of the
    node itself takes precedence over wildcards whatever their order: `world_node --ros-args
    --params-file config/point_target.yaml -p step_period_s:=0.2` would silently keep the
    file's `world: step_period_s: 0.0`. Given as overrides, the command line wins."""
    node = _node_name(argv, node_name)
    in_section: set[str] = set()
    for params_file in parameter_files(argv):
        in_section |= node_section_keys(params_file, node)
    found: dict[str, Parameter] = {}
    for assignment in _options(argv, ("-p", "--param")):
        name, sep, text = assignment.partition(":=")
        if not sep or name not in in_section:
            continue
        try:
            value = get_parameter_value(text)
            found[name] = Parameter.from_parameter_msg(ParameterMsg(name=name, value=value))
        except yaml.YAMLError:  # rcl took it; as text, the declaration names a wrong type
            found[name] = Parameter(name, Parameter.Type.STRING, text)
    return list(found.values())
