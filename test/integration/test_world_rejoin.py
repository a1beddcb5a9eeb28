"""Integration: a sensor node started again after its node failed can have its first report
reach the world before its hello, and after the world has gone on to the next step (the
world did not wait for it). That report is late, and is counted as one
("report after its step's reports closed"), not as a report of another step; the node then
rejoins as usual. Reports of another step stay counted as such."""

from __future__ import annotations

import time

import pytest
from helpers_in_process import nodes_in_process, report_msg, sensor_node, spin_until_done

from mstrack_msgs_py import wire
from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 3
GUARD_S = 60.0
LATE = "report after its step's reports closed"


def _spin_until(executor, condition, guard: float) -> None:
    while not condition():
        assert time.monotonic() < guard, "timed out"
        executor.spin_once(timeout_sec=0.01)


def test_a_restarted_nodes_first_report_before_its_hello_counts_as_late():
    scenario = load_scenario(
        "config/point_target.yaml", {"nodes": NODES, "steps": 60, "step_deadline_s": 1.0}
    )
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, sensors, executor, ctx):
        guard = time.monotonic() + GUARD_S
        _spin_until(executor, lambda: world.step >= 3, guard)
        executor.remove_node(sensors[1])  # node 1's process is gone (stays off the executor)
        _spin_until(executor, lambda: 1 in world.failed and world.step >= 6, guard)
        # its new process: everything it sends is held until its first report has reached
        # the world late, ahead of its hello
        restarted = sensor_node(scenario, context=ctx, node_id=1, max_nodes=NODES)
        held: list = []
        publish = restarted.uplink.publish
        restarted.uplink.publish = held.append
        executor.add_node(restarted)

        def first_report():
            rows = [wire.reports_from_msg(m, 1)[0] for m in held]
            return next((r for r in rows if r[Rep.STEP] != wire.HELLO_STEP), None)

        _spin_until(executor, lambda: first_report() is not None, guard)
        step = int(first_report()[Rep.STEP])
        _spin_until(executor, lambda: world.step > step and world.phase == "reports", guard)
        assert 1 in world.failed and not world.ready[1] and 1 not in world.catching_up
        world._on_uplink(wire.reports_msg(first_report()[None, :]))
        assert dict(world.dropped) == {LATE: 1}, dict(world.dropped)
        assert not world.ready[1]  # a report this late does not put it back in the wait set
        restarted.uplink.publish = publish  # its hellos and reports from now on
        assert spin_until_done(executor, world.done, guard - time.monotonic()), "not finished"
        rejoined, dropped = sorted(world.rejoined), dict(world.dropped)
        alive = world.recorder.arrays()["alive"]
    assert rejoined == [1] and alive[-5:, 1].all(), "node 1 takes part again"
    assert "report of another step" not in dropped, dropped


def test_reports_of_another_step_are_still_counted_as_such():
    """From a node the world waits for (a step it already reported or a future one), and a
    future step from a node left behind: of another step."""
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 40})
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, sensors, executor, _):
        guard = time.monotonic() + GUARD_S
        _spin_until(executor, lambda: world.step >= 3, guard)
        executor.remove_node(sensors[1])
        _spin_until(executor, lambda: 1 in world.failed and world.phase == "reports", guard)
        k = world.step
        world._on_uplink(report_msg(0, k - 1, world.world.positions[0]))  # waited for
        world._on_uplink(report_msg(1, k + 1, world.world.positions[1]))  # left behind
        assert dict(world.dropped) == {"report of another step": 2}, dict(world.dropped)
        world._on_uplink(report_msg(1, k - 1, world.world.positions[1]))  # left behind: late
        assert dict(world.dropped) == {"report of another step": 2, LATE: 1}
