"""The in-process reference simulator: the world core and the node core for all nodes at
once, in the same order of operations as the ROS system, without ROS."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_node.core.tracker import (
    NodeState,
    Scans,
    compose_reports,
    neighbours_from_reports,
    node_step,
)
from mstrack_world.core.world import World
from mstrack_world.run_record import RunRecorder, summarize, virtual_record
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
    every = scenario.world["density_every"]
    for k in range(steps):
        obs = world.observe()
        scans = world_scans(world)
        reports = compose_reports(ids, obs, state)
        nbrs = neighbours_from_reports(ids, obs[:, Obs.X : Obs.Y + 1], reports, params.comm_radius)
        state, u = node_step(params, ids, obs, state, nbrs, scans)
        positions, target = world.positions.copy(), world.target_state
        if world.plume is not None and k % every == 0:
            recorder.add_density(k, world.plume.rho)
        virtual = virtual_record(params, positions, scans)
        before = world.collisions
        moves = world.advance(u)
        extras = {
            "virtual": virtual,
            "clearance": world.last_clearance.copy(),
            "collisions": np.int64(world.collisions - before),
        }
        recorder.add(k * params.dt, target, positions, moves, state, alive, extras)
        if progress is not None:
            progress(k + 1, steps)
    wall = time.perf_counter() - start
    arrays = recorder.arrays()
    summary = summarize(arrays, scenario, "sim", wall)
    return summary, arrays


def world_scans(world: World) -> Scans | None:
    """The nodes' scans of the current step as the node core takes them (None without
    obstacles): float32 ranges and float32 angles, exactly what a LaserScan carries."""
    if not world.has_obstacles:
        return None
    return Scans(
        world.scans().astype(np.float64),
        float(world.angle_min),
        float(world.angle_increment),
        float(np.float32(world.params.scan_range)),
    )
