"""Integration: a sensor node started with other shared parameters than the world's (another
parameter file, another -p) does not take part in the world, and says which parameters
differ; a node whose parameters are the world's takes part as ever."""

from __future__ import annotations

import time

import pytest
from helpers_in_process import nodes_in_process, sensor_node

from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 2
GUARD_S = 90.0
DECLINED = "observation of a world with other parameters"


def test_a_node_with_other_parameters_than_the_world_declines_it_and_says_why(capfd):
    scenario = load_scenario(
        "config/point_target.yaml", {"nodes": NODES, "steps": 5, "startup_timeout_s": 4.0}
    )
    with nodes_in_process(scenario, 1, max_nodes=NODES) as (world, sensors, executor, ctx):
        other = sensor_node(scenario, ctx, 1, max_nodes=NODES, comm_radius=40.0, dt=2.0)
        executor.add_node(other)
        guard = time.monotonic() + GUARD_S
        while not world.done.done():
            assert time.monotonic() < guard, "the world did not end"
            executor.spin_once(timeout_sec=0.05)
        err = capfd.readouterr().err
        assert world.absent_at_start == [1]
        assert sensors[0].steps_done == 5 and other.steps_done == 0
        assert "comm_radius is 40 here and 30 in the world" in err
        assert "dt is 2 here and 1 in the world" in err
        assert other.dropped[DECLINED] >= 5  # every step's observation, counted
        assert sensors[0].dropped[DECLINED] == 0
        # the world's summary has them too (the last step's count may still be on its way)
        assert world.sensor_drops[1][DECLINED] >= other.dropped[DECLINED] - 1
