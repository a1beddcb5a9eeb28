"""Integration: a world node started with layout positions refuses a grid setting given on
its command line (`-p`) or in a parameter file it reads, as `mstrack sim` refuses it."""

from __future__ import annotations

import pytest
from helpers_in_process import new_context_and_executor, ros_parameters

from mstrack_node.ros_parameters import ParameterError
from mstrack_world.scenario import load_scenario
from mstrack_world.world_node import WorldNode

pytestmark = pytest.mark.integration

SOURCE_FILE = "config/source_obstacles.yaml"  # layout positions


def _world(argv: list[str]) -> None:
    """Make and destroy the world node of config/source_obstacles.yaml with `argv`."""
    scenario = load_scenario(SOURCE_FILE)
    values = {**scenario.world, **scenario.shared, "use_sim_time": False}
    with new_context_and_executor() as (context, _):
        WorldNode(argv, context=context, parameter_overrides=ros_parameters(values)).destroy_node()


def test_a_grid_setting_with_layout_positions_stops_the_world_at_start():
    """`-p layout_spacing:=25.0` (the default value) was taken and ignored in silence."""
    base = ["world_node", "--ros-args", "--params-file", SOURCE_FILE]
    _world(base)  # the file alone starts
    with pytest.raises(ParameterError) as err:
        _world([*base, "-p", "layout_spacing:=25.0"])
    assert str(err.value).startswith(
        "world.layout_spacing: 25.0 (-p) with layout positions, which places the nodes at "
        "`positions` and ignores it; allowed: no layout_spacing with layout positions"
    )
