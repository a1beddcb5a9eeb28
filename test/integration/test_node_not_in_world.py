"""Integration: a sensor node whose node_id is not one of the running world's nodes says so
(naming the world's ids) instead of waiting silently for observations that never come."""

from __future__ import annotations

import time

import pytest
from helpers_in_process import nodes_in_process, sensor_node

from mstrack_node import sensor_node as sensor_module
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 2
GUARD_S = 60.0


def test_a_node_the_world_does_not_have_names_the_ids_it_has(monkeypatch, capfd):
    monkeypatch.setattr(sensor_module, "NOT_IN_WORLD_WARN_S", 0.5)
    scenario = load_scenario(
        "config/point_target.yaml", {"nodes": NODES, "steps": 100000, "startup_timeout_s": 30.0}
    )
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, _, executor, ctx):
        stray = sensor_node(scenario, ctx, 7, max_nodes=NODES)
        executor.add_node(stray)
        try:
            guard = time.monotonic() + GUARD_S
            err = ""
            while "is not one of the world's nodes" not in err:
                assert time.monotonic() < guard, f"no warning from node 7; its log: {err}"
                executor.spin_once(timeout_sec=0.05)
                err += capfd.readouterr().err
            assert "node_id 7 is not one of the world's nodes, which are 0..1" in err
            # the world runs with its own nodes meanwhile (on a loaded machine the 0.5 s
            # warning can come before its first step)
            while world.step == 0:
                assert time.monotonic() < guard, "the world never stepped"
                executor.spin_once(timeout_sec=0.05)
            assert stray.steps_done == 0
        finally:
            executor.remove_node(stray)
            stray.destroy_node()


def test_observed_node_ids_and_their_ranges():
    from mstrack_msgs_py import wire

    names = [wire.observation_topic(i) for i in (0, 1, 2, 5, 12)]
    names += [wire.cmd_topic(3), "/mstrack/sensor_x/observation", "/other/sensor_4/observation"]
    assert wire.observed_node_ids(names) == [0, 1, 2, 5, 12]
    assert wire.id_ranges([0, 1, 2, 5, 12, 13]) == "0..2, 5, 12..13"
    assert wire.id_ranges([]) == ""
