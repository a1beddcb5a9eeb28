"""Integration: the world's markers show the obstacles where they stand in each step and
the virtual nodes the nodes derived from their scans, so that RViz or Foxglove show what
the nodes steer around (the marker array had neither)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from helpers_in_process import nodes_in_process, spin_until_done
from visualization_msgs.msg import MarkerArray

from mstrack_msgs_py import viz
from mstrack_world.core.obstacles import ObstacleField, parse_obstacles

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from test_obstacle_overrun import wall_scenario  # noqa: E402

pytestmark = pytest.mark.integration

NODES, STEPS = 2, 26  # wall_scenario's wall moves east over node 0 and out again


def _points(marker) -> np.ndarray:
    return np.array([[p.x, p.y] for p in marker.points]).reshape(-1, 2)


def test_the_markers_show_each_step_s_obstacles_and_virtual_nodes():
    scenario = wall_scenario(STEPS)
    seen: dict[int, MarkerArray] = {}
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, _, executor, _ctx):
        world.create_subscription(
            MarkerArray,
            viz.MARKERS_TOPIC,
            lambda msg: seen.setdefault(msg.markers[0].header.stamp.sec, msg),
            viz.VIZ_QOS,
        )
        assert spin_until_done(executor, world.done, guard_s=120.0), "the world did not finish"
        for _ in range(50):  # the last steps' markers may still be on their way
            executor.spin_once(timeout_sec=0.02)
        arrays = world.recorder.arrays()
    assert sorted(seen) == list(range(STEPS))  # dt = 1 s: stamp k s is step k
    field = ObstacleField(
        parse_obstacles(scenario.world["obstacles"]), scenario.shared["field"], 1.0
    )
    with_virtual = 0
    for k in range(STEPS):
        markers = {m.ns: m for m in seen[k].markers}
        outline = _points(markers["obstacles"])
        # every outline point lies on the boundary of the obstacles as they stand in step k
        assert outline.size and np.allclose(field.clearance(outline), 0.0, atol=1e-9), k
        virtual = arrays["virtual"][k].reshape(-1, 2)
        virtual = virtual[np.isfinite(virtual).all(axis=1)]
        np.testing.assert_array_equal(_points(markers["virtual_nodes"]), virtual)
        with_virtual += len(virtual) > 0
        field.advance()
    assert with_virtual > 0, "the wall must give some node virtual nodes for this to test"
