"""Unit: the world's parameters on the wire (`world_parameters_msg` and back) and the
comparison a sensor node makes with its own (`parameter_differences`)."""

from __future__ import annotations

import math

import pytest
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import ParameterType

from mstrack_msgs_py import wire
from mstrack_node.parameters import SHARED_PARAMETERS, parameter_differences

DEFAULTS = {s.name: (list(s.default) if s.kind is list else s.default) for s in SHARED_PARAMETERS}


def test_every_shared_parameter_goes_over_the_wire_with_its_type_and_value():
    msg = wire.world_parameters_msg(DEFAULTS, "/world", Time(sec=3))
    assert msg.node == "/world" and msg.stamp.sec == 3
    back = wire.world_parameters_from_msg(msg)
    assert back == DEFAULTS
    assert all(type(back[k]) is type(v) for k, v in DEFAULTS.items())
    kinds = {p.name: p.value.type for p in msg.new_parameters}
    assert kinds["drop_seed"] == ParameterType.PARAMETER_INTEGER
    assert kinds["field"] == ParameterType.PARAMETER_DOUBLE_ARRAY
    assert kinds["mobile"] == ParameterType.PARAMETER_BOOL
    assert parameter_differences(DEFAULTS, back) == []


@pytest.mark.parametrize(
    ("change", "why"),
    [
        (lambda m: m.new_parameters.append(m.new_parameters[0]), "twice"),
        (
            lambda m: setattr(
                m.new_parameters[1].value, "type", ParameterType.PARAMETER_BYTE_ARRAY
            ),
            "has type",
        ),
        (lambda m: setattr(m.new_parameters[1].value, "double_value", math.nan), "not finite"),
        (
            lambda m: m.new_parameters.extend(m.new_parameters[:1] * wire.MAX_WORLD_PARAMETERS),
            r"parameters \(at most",
        ),
    ],
)
def test_a_malformed_world_parameters_message_is_refused_with_its_fault(change, why):
    msg = wire.world_parameters_msg({"use_sim_time": False, "dt": 1.0}, "/world", Time())
    change(msg)
    with pytest.raises(wire.WireError, match=why):
        wire.world_parameters_from_msg(msg)


def test_the_differences_are_named_in_table_order_and_use_sim_time_is_not_one():
    world = {**DEFAULTS, "use_sim_time": False}
    own = {**DEFAULTS, "field": [0.0, 0.0, 120.0, 121.0], "dt": 0.5, "policy": "greedy"}
    assert parameter_differences(own, world) == [
        ("dt", 0.5, 1.0),
        ("field", [0.0, 0.0, 120.0, 121.0], [0.0, 0.0, 120.0, 120.0]),
        ("policy", "greedy", "paper"),
    ]
    # numbers compare as numbers (an integer-valued double is the integer); a parameter
    # that one side does not have (a world of another version) is not compared
    assert parameter_differences({**own, "dt": 1, "policy": "paper"}, world)[0][0] == "field"
    del world["field"]
    assert parameter_differences({**DEFAULTS, "field": [1.0, 1.0, 2.0, 2.0]}, world) == []
    assert parameter_differences({**DEFAULTS, "mobile": False}, DEFAULTS) == [
        ("mobile", False, True)
    ]
