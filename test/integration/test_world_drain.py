"""Integration: the end of a run. `wall_s` stops at the last step, not after the drain
that waits for the nodes' final diagnostics; and a node whose final diagnostics are in is
not waited for even while another reader of its topic (a bag recorder) has not yet
acknowledged the end."""

from __future__ import annotations

import json
import time

import pytest
from helpers_in_process import nodes_in_process, spin_until_done

from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 3
HELD_S = 1.5  # how long the drain is held open


def test_wall_time_ends_at_the_last_step_and_a_node_that_ended_is_not_waited_for(tmp_path):
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 40})
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, sensors, executor, _):
        world.output_dir = str(tmp_path)
        drained, drain_start = world._drained, []

        def held() -> bool:  # as if a node's final diagnostics were slow to come
            drain_start[:] = drain_start or [time.perf_counter()]
            return time.perf_counter() - drain_start[0] > HELD_S and drained()

        world._drained = held
        assert spin_until_done(executor, world.done, 60.0), "the run did not finish"
        ended = time.perf_counter()
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["complete"]
        assert ended - world.wall_start >= HELD_S
        assert summary["wall_s"] <= ended - world.wall_start - HELD_S + 0.1, summary["wall_s"]
        # a reader of node 1's observations that has not acknowledged the end: node 1 is
        # waited for until its final diagnostics are in, node 0 (whose are) is not
        for i in (0, 1):
            world.obs_pubs[i].wait_for_all_acked = lambda timeout: False
        world.final_diagnostics = {0, 2}
        assert world._end_unacknowledged() == [1]


def test_a_world_interrupted_in_the_drain_after_every_step_is_complete(tmp_path):
    """A Ctrl-C while the world waits for the final diagnostics, every step recorded: the
    summary said complete: false (mstrack sim counts a Ctrl-C after the last step as
    complete)."""
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 8})
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, _, executor, _):
        world._drained = lambda: False  # the drain never ends by itself
        guard = time.monotonic() + 60.0
        while world.phase != "draining":
            assert time.monotonic() < guard, f"no drain; phase {world.phase}"
            executor.spin_once(timeout_sec=0.02)
        world.output_dir = str(tmp_path)
        world.write_outputs()  # what the world node does on a Ctrl-C
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 8 and summary["complete"] is True
