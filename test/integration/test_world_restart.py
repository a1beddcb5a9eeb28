"""Integration: a world that goes (its process ended or killed) and is started again, with
the sensor nodes running all along (by hand: README "One node by hand"). The nodes start
afresh and say hello again, so the new world starts with all of them; before, they kept
their last step and no longer said hello, and the new world waited startup_timeout_s for
them and ended with "no sensor node came up"."""

from __future__ import annotations

import time

import pytest
import rclpy
from helpers_in_process import (
    new_context_and_executor,
    nodes_in_process,
    report_msg,
    sensor_node,
    spin_until_done,
    world_node,
)
from std_msgs.msg import Float64MultiArray

from mstrack_msgs_py import wire
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 3
GUARD_S = 90.0


def test_sensor_nodes_join_a_world_started_again():
    scenario = load_scenario(
        "config/point_target.yaml",
        {"nodes": NODES, "steps": 8, "startup_timeout_s": 15.0},
    )
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, sensors, executor, ctx):
        guard = time.monotonic() + GUARD_S
        while world.step < 3:
            assert time.monotonic() < guard, "the first world did not step"
            executor.spin_once(timeout_sec=0.01)
        executor.remove_node(world)  # its process is gone: its writers with it
        world.destroy_node()
        pause = time.monotonic() + 1.5  # a process started again takes seconds to come up
        while time.monotonic() < pause:
            executor.spin_once(timeout_sec=0.05)
        again = world_node(scenario, ctx)
        executor.add_node(again)
        try:
            assert spin_until_done(executor, again.done, guard - time.monotonic()), "no end"
            assert again.started, "the new world never started: no node said hello"
            assert again.absent_at_start == [] and not again.failed
            assert len(again.recorder.rows["t"]) == 8  # every step
            assert all(s.steps_done > 0 for s in sensors)
        finally:
            executor.remove_node(again)
            again.destroy_node()


def test_sensor_nodes_start_afresh_when_the_world_goes_though_another_writer_stays():
    """A writer on the observation topics that is not the world (a `ros2 topic pub` left
    running, matched before the world's first step) must not count as the world: before,
    the nodes took it for the world and never started afresh while it ran."""
    scenario = load_scenario(
        "config/point_target.yaml", {"nodes": NODES, "steps": 40, "startup_timeout_s": 15.0}
    )
    with new_context_and_executor() as (context, executor):
        bystander = rclpy.create_node("bystander", context=context)
        _pubs = [
            bystander.create_publisher(
                Float64MultiArray, wire.observation_topic(i), wire.LOCKSTEP_QOS
            )
            for i in range(NODES)
        ]
        sensors = [sensor_node(scenario, context, i, max_nodes=NODES) for i in range(NODES)]
        for node in (bystander, *sensors):
            executor.add_node(node)
        guard = time.monotonic() + GUARD_S
        while not all(s.obs_sub.get_publisher_count() == 1 for s in sensors):
            assert time.monotonic() < guard, "the bystander's writers never matched"
            executor.spin_once(timeout_sec=0.05)
        world = world_node(scenario, context)  # the bystander is matched before step 0
        executor.add_node(world)
        while world.step < 3:
            assert time.monotonic() < guard, "the world did not step"
            executor.spin_once(timeout_sec=0.01)
        assert all(s.obs_sub.get_publisher_count() == 2 for s in sensors)
        executor.remove_node(world)  # its process is gone: its writers with it
        world.destroy_node()
        while not all(s.last_step == -1 and s.steps_done == 0 for s in sensors):
            assert time.monotonic() < guard, "the nodes kept the gone world's last step"
            executor.spin_once(timeout_sec=0.05)
        assert all(s.obs_sub.get_publisher_count() == 1 for s in sensors)  # it is still there


def test_sensor_nodes_that_stay_up_after_the_end_take_part_in_the_next_run():
    """`exit_at_end: false`: after the end of a run the nodes start afresh and say hello
    again; before, they kept the ended run's last step (the next world's step 0 looked
    stale) and stayed silent, and the next world waited startup_timeout_s for them."""
    scenario = load_scenario(
        "config/point_target.yaml", {"nodes": NODES, "steps": 6, "startup_timeout_s": 15.0}
    )
    with nodes_in_process(scenario, NODES, max_nodes=NODES, exit_at_end=False) as (
        first,
        sensors,
        executor,
        ctx,
    ):
        guard = time.monotonic() + GUARD_S
        assert spin_until_done(executor, first.done, GUARD_S), "the first run did not end"
        assert not first.rejoined and not first.failed
        # a hello after the end is for the next world: an ended world that took it for a
        # failed node's return would write rejoined_nodes wrongly
        first.failed.add(1)
        first.ready[1] = False
        first._on_uplink(report_msg(1, wire.HELLO_STEP, first.world.positions[1]))
        assert not first.rejoined and not first.catching_up and not first.ready[1]
        executor.remove_node(first)  # its process exits once its outputs are written
        first.destroy_node()
        assert all(not s.done.done() for s in sensors)  # they stay up
        again = world_node(scenario, ctx)
        executor.add_node(again)
        try:
            assert spin_until_done(executor, again.done, guard - time.monotonic()), "no end"
            assert again.started, "the next world never started: no node said hello"
            assert again.absent_at_start == [] and not again.failed and not again.rejoined
            assert len(again.recorder.rows["t"]) == 6  # every step
            assert again.recorder.arrays()["alive"].all()  # every node in every step
        finally:
            executor.remove_node(again)
            again.destroy_node()
