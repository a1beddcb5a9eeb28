"""The in-process reference simulator: the world core and the node core for all nodes at
once, in the same order of operations as the ROS system, without ROS."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_node.core.tracker import NodeState, compose_reports, neighbours_from_reports, node_step
from mstrack_world.core.planner import apply_plan, fisher_plan
from mstrack_world.core.world import World
from mstrack_world.run_record import RunRecorder, summarize
from mstrack_world.scenario import Scenario


def simulate(
    scenario: Scenario, progress: Callable[[int, int], None] | None = None
) -> tuple[dict, dict[str, np.ndarray]]:
    """Run the scenario; returns (summary, arrays)."""
    params = scenario.tracker
    world = World(scenario.world_params, scenario.initial_positions())
    n = world.positions.shape[0]
    ids = np.arange(n, dtype=float)
    state = NodeState.initial(n)
    alive = np.ones(n, bool)
    recorder = RunRecorder(n)
    steps = scenario.world["steps"]
    start = time.perf_counter()
    for k in range(steps):
        obs = world.observe()
        reports = compose_reports(ids, obs, state)
        nbrs = neighbours_from_reports(ids, obs[:, Obs.X : Obs.Y + 1], reports, params.comm_radius)
        state, u = node_step(params, ids, obs, state, nbrs)
        if params.motion_policy == "fisher":
            u = apply_plan(ids, u, *fisher_plan(params, reports))
        positions, target = world.positions.copy(), world.target_state
        moves = world.advance(u)
        recorder.add(k * params.dt, target, positions, moves, state, alive)
        if progress is not None:
            progress(k + 1, steps)
    wall = time.perf_counter() - start
    arrays = recorder.arrays()
    summary = summarize(arrays, scenario, "sim", wall)
    return summary, arrays
