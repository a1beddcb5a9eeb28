"""The in-process reference simulator: the world core and the node core for all nodes at
once, in the same order of operations as the ROS system, without ROS."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_node.core.tracker import (
    NodeState,
    Scans,
    TrackerParams,
    compose_reports,
    neighbours_from_reports,
    node_step,
)
from mstrack_node.radio import LossyReceiver, capped_params
from mstrack_world.core.planner import apply_plan, fisher_plan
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
    drop = float(scenario.shared["drop_probability"])
    radios = [
        LossyReceiver(
            node_id=i,
            probability=drop,
            seed=int(scenario.shared["drop_seed"]),
            comm_radius=params.comm_radius,
            max_step=params.max_speed * params.dt,
        )
        for i in range(n)
    ]
    for k in range(steps):
        obs = world.observe()
        scans = world_scans(world)
        reports = compose_reports(ids, obs, state)
        if drop > 0:
            state, u = _lossy_step(params, ids, obs, state, reports, radios, k, scans)
        else:
            nbrs = neighbours_from_reports(
                ids, obs[:, Obs.X : Obs.Y + 1], reports, params.comm_radius
            )
            state, u = node_step(params, ids, obs, state, nbrs, scans)
        if params.motion_policy == "fisher":
            u = apply_plan(ids, u, *fisher_plan(params, reports))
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
    extra = {"radio_lost_reports": sum(r.dropped for r in radios)} if drop > 0 else None
    summary = summarize(arrays, scenario, "sim", wall, extra=extra)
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


def _lossy_step(
    params: TrackerParams,
    ids: np.ndarray,
    obs: np.ndarray,
    state: NodeState,
    reports: np.ndarray,
    radios: list[LossyReceiver],
    step: int,
    scans: Scans | None,
) -> tuple[NodeState, np.ndarray]:
    """One step with the lossy radio: each node hears its own subset of the reports, so the
    core runs with a batch of one per node, exactly as in the rclpy sensor node."""
    n = ids.shape[0]
    u = np.zeros((n, 2))
    parts = []
    for i in range(n):
        own = obs[i : i + 1]
        kept, cap = radios[i].receive(step, own[0, Obs.X : Obs.Y + 1], reports)
        nbrs = neighbours_from_reports(
            ids[i : i + 1], own[:, Obs.X : Obs.Y + 1], kept, params.comm_radius
        )
        capped = capped_params(params, cap)
        own_scan = None if scans is None else replace(scans, ranges=scans.ranges[i : i + 1])
        part, u_i = node_step(capped, ids[i : i + 1], own, state.take([i]), nbrs, own_scan)
        parts.append(part)
        u[i] = u_i[0]
    merged = NodeState.concatenate(parts)
    return merged, u
