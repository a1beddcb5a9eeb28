"""Integration: the world and several sensor nodes in one process on rclpy executors."""

from __future__ import annotations

import numpy as np
import pytest
import rclpy
from helpers_in_process import sensor_node, shut_down, spin_until_all_done, world_node
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from std_msgs.msg import Float64MultiArray

from mstrack_msgs_py import wire
from mstrack_msgs_py.records import ReportColumns
from mstrack_node.sensor_node import spin_until
from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 9  # a 3 x 3 grid around the target's start
STEPS = 40
# A node that misses a deadline is left out of its step, and the arrays no longer equal the
# simulator's; that is the one way a loaded machine changes them. The config's 2 s is for
# one node per process: here ten nodes share one executor (this test failed once beside 26
# other sensor processes, cause not found). A dead node costs one deadline, not one a step.
OVERRIDES = {"nodes": NODES, "steps": STEPS, "step_deadline_s": 30.0}
ROGUE_PERIOD_S = 0.2  # the intruder publishes two bad bundles this often


def _run_in_process(executor_kind: str, rogue: bool = False):
    scenario = load_scenario("config/point_target.yaml", OVERRIDES)
    context = Context()
    rclpy.init(context=context)
    executor = None
    try:
        world = world_node(scenario, context)
        sensors = [sensor_node(scenario, context, i) for i in range(NODES)]
        executor = (
            EventsExecutor(context=context)
            if executor_kind == "events"
            else SingleThreadedExecutor(context=context)
        )
        for node in (world, *sensors):
            executor.add_node(node)
        if rogue:
            intruder = rclpy.create_node("intruder", context=context)
            pub = intruder.create_publisher(
                Float64MultiArray, wire.DOWNLINK_TOPIC, wire.LOCKSTEP_QOS
            )
            bad_rows = np.full((2, ReportColumns.WIDTH), np.nan)

            def spam():
                pub.publish(Float64MultiArray(data=[1.0, 2.0, 3.0]))  # wrong width
                pub.publish(wire.reports_msg(bad_rows))  # non-finite rows

            # 10 bad messages a second: a faster flood can push a real bundle out of the
            # downlink reader's 10-deep history when the one executor lags (WIRE.md, "Not
            # covered"); at 50 a second that happened on a slow machine, 1 run in 2
            intruder.create_timer(ROGUE_PERIOD_S, spam)
            executor.add_node(intruder)
        spin_until(executor, world.done, context=context)
        assert world.done.done(), "the world did not finish"
        # until the end-of-run message has reached every sensor (asserted below)
        spin_until_all_done(executor, [s.done for s in sensors], 30.0)
        finished = [s.done.done() for s in sensors]
        dropped = sum(sum(s.dropped.values()) for s in sensors)
        arrays = world.recorder.arrays()
        return arrays, finished, dropped
    finally:
        shut_down(executor)  # a failed test's nodes too: see shut_down
        rclpy.shutdown(context=context)


@pytest.mark.parametrize("executor_kind", ["single", "events"])
def test_world_and_nine_sensor_nodes_match_the_reference_simulator(executor_kind):
    """Nine real rclpy sensor nodes and the world on one executor reproduce `mstrack sim`."""
    arrays, finished, _ = _run_in_process(executor_kind)
    _, reference = simulate(load_scenario("config/point_target.yaml", OVERRIDES))
    assert all(finished), "every sensor node hears the end of the run"
    assert arrays["active"].any(), "the target must be tracked for the comparison to mean something"
    np.testing.assert_array_equal(arrays["active"], reference["active"])
    for key in ("nodes", "moves", "node_estimate", "estimate", "det_p"):
        np.testing.assert_allclose(arrays[key], reference[key], rtol=0, atol=1e-9, err_msg=key)


def test_malformed_downlink_messages_are_dropped_not_fatal():
    """A rogue publisher of wrong-width and NaN bundles changes nothing but the drop count."""
    arrays, finished, dropped = _run_in_process("single", rogue=True)
    _, reference = simulate(load_scenario("config/point_target.yaml", OVERRIDES))
    assert all(finished)
    assert dropped > 0
    np.testing.assert_allclose(arrays["nodes"], reference["nodes"], rtol=0, atol=1e-9)
