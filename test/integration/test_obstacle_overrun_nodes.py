"""Integration: the way out of a node that a moving obstacle runs over, through the real
world and sensor nodes on one executor. The world puts the exits in the LaserScan's
intensities, the node reads them back and takes the way out, and the run equals the
reference simulator's, which hands the same exits over without messages."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from helpers_in_process import (
    new_context_and_executor,
    nodes_in_process,
    sensor_node,
    spin_until_done,
    world_node,
)

from mstrack_world.core.obstacles import ObstacleField, parse_obstacles
from mstrack_world.reference_sim import simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from test_obstacle_overrun import wall_scenario  # noqa: E402

pytestmark = pytest.mark.integration

NODES = 2  # wall_scenario's: node 0 is between the wall and the west border
STEPS = 26  # the wall reaches node 0 at step 19; it is out by step 22


def test_a_node_run_over_gets_out_through_the_nodes_as_in_the_simulator():
    scenario = wall_scenario(STEPS)
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, sensors, executor, _):
        assert spin_until_done(executor, world.done, guard_s=120.0), "the world did not finish"
        arrays = world.recorder.arrays()
        dropped = sum(sum(s.dropped.values()) for s in sensors)
    inside = np.flatnonzero(arrays["clearance"][:, 0] <= 0.0)
    assert inside.size, "node 0 must be run over for this to test the way out"
    assert arrays["clearance"][-1, 0] > 0.0, "node 0 is out at the end"
    assert dropped == 0, "no scan with exits is taken for malformed"
    _, reference = simulate(wall_scenario(STEPS))
    np.testing.assert_array_equal(arrays["collisions"], reference["collisions"])
    for key in ("nodes", "moves", "clearance"):
        np.testing.assert_allclose(arrays[key], reference[key], rtol=0, atol=1e-9, err_msg=key)


def test_an_absent_node_that_the_wall_runs_over_is_no_collision_of_the_world():
    """Node 0 never comes up (the launcher says it is absent): its place stays in the world
    and the wall passes over it, which the world's summary does not count (before: 9
    collisions, and min_clearance_m the wall's depth, -2 m)."""
    scenario = wall_scenario(STEPS)
    with new_context_and_executor() as (context, executor):
        world = world_node(scenario, context)
        executor.add_node(world)
        executor.add_node(sensor_node(scenario, context, 1, max_nodes=NODES))
        world.absences.put("absent 0\n")
        assert spin_until_done(executor, world.done, guard_s=120.0), "the world did not finish"
        arrays = world.recorder.arrays()
    assert world.absent_at_start == [0] and not arrays["alive"][:, 0].any()
    wall = ObstacleField(
        parse_obstacles(scenario.world["obstacles"]), tuple(scenario.shared["field"]), 1.0
    )
    run_over = []
    for k in range(STEPS):
        wall.advance()  # where the wall stands at the end of step k
        run_over.append(wall.clearance(arrays["nodes"][k, :1])[0] <= 0.0)
    assert any(run_over), "the wall must run over node 0 for this to test anything"
    assert np.isnan(arrays["clearance"][:, 0]).all()
    assert int(arrays["collisions"].sum()) == 0
