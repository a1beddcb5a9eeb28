"""Integration: the world starts without a node whose process the launcher says has ended
(world node parameter `absences_on_stdin`; the lines are handed to its queue as its stdin
thread would), drops malformed absence lines, and lets a node absent at the start join
without counting what it skips while it comes up as invalid messages, nor the world its
late reports."""

from __future__ import annotations

import time

import pytest
import rclpy
from helpers_in_process import (
    nodes_in_process,
    report_msg,
    sensor_node,
    shut_down,
    spin_until_done,
    world_node,
)
from rclpy.context import Context
from rclpy.experimental import EventsExecutor

from mstrack_msgs_py import wire
from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 4
STEPS = 400  # long enough for a node added after the start to match and say hello
STARTUP_TIMEOUT_S = 600.0  # far beyond the guard below: only the absence lets the world start
GUARD_S = 60.0


def test_the_world_starts_without_a_node_said_absent_and_lets_it_join_later():
    scenario = load_scenario(
        "config/point_target.yaml",
        {"nodes": NODES, "steps": STEPS, "startup_timeout_s": STARTUP_TIMEOUT_S},
    )
    # nodes 0-2; node 3 is not up when the world starts
    with nodes_in_process(scenario, 3, max_nodes=NODES) as (world, _, executor, context):
        for line in ("absent 3\n", "absent\n", "gone 2\n", "absent -1\n", f"absent {NODES}\n"):
            world.absences.put(line)
        guard = time.monotonic() + GUARD_S
        while world.phase == "startup" and time.monotonic() < guard:
            executor.spin_once(timeout_sec=0.05)
        assert world.phase != "startup", "the world kept waiting for the absent node"
        assert world.absent_at_start == [3]
        assert world.dropped["malformed absence line"] == 3, dict(world.dropped)
        assert world.dropped["absence of an unknown node id"] == 1, dict(world.dropped)
        while world.step < 3 and time.monotonic() < guard:
            executor.spin_once(timeout_sec=0.05)
        # a late report from node 3, which has not yet been in a bundle, is lag: skipped
        # uncounted; the same from node 0, which has, is counted
        for i in (3, 0):
            world._on_uplink(report_msg(i, world.step - 1, world.world.positions[i]))
        assert world.dropped["report of another step"] == 1, dict(world.dropped)
        late = sensor_node(
            scenario, context, 3, max_nodes=NODES
        )  # the node comes up after the start and joins
        executor.add_node(late)
        assert spin_until_done(executor, world.done, guard - time.monotonic()), "not finished"
        arrays = world.recorder.arrays()
        assert len(arrays["t"]) == STEPS
        assert sorted(world.joined_late) == [3] and not world.failed
        assert not arrays["alive"][0, 3] and arrays["alive"][-1, 3]
        # what a node skips while it comes up (the others' bundles, observations it cannot
        # check before its first /clock) is not counted as invalid
        assert dict(late.dropped) == {} and world.sensor_drop_totals() == {}
        assert world.dropped["report of another step"] == 1, dict(world.dropped)


def test_a_node_that_is_never_in_time_stops_saying_hello_after_late_hellos():
    """Node 3 sends its hellos but none of its reports: each hello after its first
    observation puts it back in the world's wait set and costs a deadline, so it stops after
    LATE_HELLOS of them; the world then goes on without waiting for it."""
    from mstrack_node.sensor_node import LATE_HELLOS

    scenario = load_scenario(
        "config/point_target.yaml", {"nodes": NODES, "steps": 300, "step_deadline_s": 0.05}
    )
    context = Context()
    rclpy.init(context=context)
    executor = None
    try:
        world = world_node(scenario, context)
        misses: list[int] = []
        mark_failed = world._mark_failed
        world._mark_failed = lambda ids: (misses.extend(i for i in ids if i == 3), mark_failed(ids))
        sensors = [sensor_node(scenario, context, i, max_nodes=NODES) for i in range(3)]
        slow = sensor_node(scenario, context, 3, max_nodes=NODES, hello_period_s=0.02)
        publish = slow.uplink.publish

        def hellos_only(msg) -> None:
            if wire.reports_from_msg(msg, 1)[0, Rep.STEP] == wire.HELLO_STEP:
                publish(msg)

        slow.uplink.publish = hellos_only
        executor = EventsExecutor(context=context)
        for node in (world, *sensors, slow):
            executor.add_node(node)
        assert spin_until_done(executor, world.done, GUARD_S), "the run did not finish"
        assert slow.late_hellos == LATE_HELLOS and slow.steps_done == 0
        # the first miss is at step 0 (it said hello before the start), then one per late hello
        # at most (hellos that land while it is already waited for change nothing)
        assert 1 <= len(misses) <= 1 + LATE_HELLOS, misses
    finally:
        shut_down(executor)  # a failed test's nodes too: see shut_down
        rclpy.shutdown(context=context)
