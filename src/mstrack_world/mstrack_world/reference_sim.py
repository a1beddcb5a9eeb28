"""The in-process reference simulator: the world core and the node core for all nodes at
once, in the same order of operations as the ROS system, without ROS.

`simulate_batch` steps several runs that share their node parameters together: each run
keeps its own world, radio and record, and one `node_step` call per step takes the nodes
of all of them (a node's neighbours are only ever of its own run). Every row of the node
core is computed on its own, so a run's numbers are the same alone or in a batch."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_node.core.tracker import (
    Neighbours,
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
    scenario: Scenario,
    progress: Callable[[int, int], None] | None = None,
    interruptible: bool = False,
) -> tuple[dict, dict[str, np.ndarray]]:
    """Run the scenario; returns (summary, arrays). With `interruptible`, a KeyboardInterrupt
    (Ctrl-C) while stepping ends the run there: the steps recorded until then are summarized
    with `complete` false (KeyboardInterrupt again if it came before the first step ended)."""
    return simulate_batch([scenario], progress, interruptible)[0]


@dataclass
class _Run:
    """One scenario's world, nodes and record while a batch steps."""

    scenario: Scenario
    world: World
    ids: np.ndarray
    state: NodeState
    recorder: RunRecorder
    radios: list[LossyReceiver]
    alive: np.ndarray  # all True: the simulator's nodes never fail

    @property
    def drop(self) -> float:
        return float(self.scenario.shared["drop_probability"])

    @property
    def steps(self) -> int:
        return int(self.scenario.world["steps"])


def _start(scenario: Scenario) -> _Run:
    params = scenario.tracker
    world = World(scenario.world_params, scenario.initial_positions())
    n = world.positions.shape[0]
    radios = [
        LossyReceiver(
            node_id=i,
            probability=float(scenario.shared["drop_probability"]),
            seed=int(scenario.shared["drop_seed"]),
            comm_radius=params.comm_radius,
            max_step=params.max_speed * params.dt,
        )
        for i in range(n)
    ]
    ids = np.arange(n, dtype=float)
    return _Run(
        scenario,
        world,
        ids,
        NodeState.initial(n),
        RunRecorder.for_scenario(scenario, n),
        radios,
        np.ones(n, bool),
    )


def simulate_batch(
    scenarios: list[Scenario],
    progress: Callable[[int, int], None] | None = None,
    interruptible: bool = False,
) -> list[tuple[dict, dict[str, np.ndarray]]]:
    """Run scenarios with the same node parameters (`Scenario.tracker`) side by side;
    returns (summary, arrays) of each, the same as `simulate` of each alone. Runs with the
    lossy radio step alone (each of their nodes hears its own reports); in a batch of more
    than one, `wall_s` is the whole batch's and the summary says `sim_batch`. With
    `interruptible`, Ctrl-C ends the stepping as in `simulate`."""
    if not scenarios:
        return []
    params = scenarios[0].tracker
    for sc in scenarios[1:]:
        if sc.tracker != params:
            raise ValueError(
                f"simulate_batch: {sc.path} (seed {sc.world['seed']}) has other node "
                "parameters than the first scenario; a batch needs the same Scenario.tracker"
            )
    runs = [_start(sc) for sc in scenarios]
    steps = max(r.steps for r in runs)
    start = time.perf_counter()
    try:
        _step_all(params, runs, steps, progress)
        interrupted = False
    except KeyboardInterrupt:
        recorded = [r.recorder.trim() for r in runs] if interruptible else [0]
        if min(recorded) == 0:  # not asked for, or a run without a whole step
            raise
        interrupted = True
    wall = time.perf_counter() - start
    out = []
    for r in runs:
        arrays = r.recorder.arrays()
        extra = {"radio_lost_reports": sum(x.dropped for x in r.radios)} if r.drop > 0 else {}
        if len(runs) > 1:
            extra["sim_batch"] = len(runs)
        if interrupted:
            extra["complete"] = False
        out.append((summarize(arrays, r.scenario, "sim", wall, extra=extra or None), arrays))
    return out


def _step_all(
    params: TrackerParams,
    runs: list[_Run],
    steps: int,
    progress: Callable[[int, int], None] | None,
) -> None:
    """Step the runs of a batch to their ends (`steps`, the longest), recording each step."""
    for k in range(steps):
        live = [r for r in runs if k < r.steps]
        observed = [(r, r.world.observe(), world_scans(r.world)) for r in live]
        reports = [compose_reports(r.ids, obs, r.state) for r, obs, _ in observed]
        moves_of: dict[int, np.ndarray] = {}
        together = []
        for i, (r, obs, scans) in enumerate(observed):
            if r.drop > 0:
                r.state, moves_of[i] = _lossy_step(
                    params, r.ids, obs, r.state, reports[i], r.radios, k, scans
                )
            else:
                together.append(i)
        for group in _scan_groups(together, [s for _, _, s in observed]):
            moves = _batched_step(params, [observed[i] for i in group], [reports[i] for i in group])
            moves_of.update(zip(group, moves, strict=True))
        for i, (r, _, scans) in enumerate(observed):
            u = moves_of[i]
            if params.motion_policy == "fisher":
                rule = (r.recorder.estimate_rule, r.recorder.consensus_radius)
                plan = fisher_plan(params, reports[i], planner_clearance(r.world), *rule)
                u = apply_plan(r.ids, u, *plan)
            _record(r, k, params, scans, u)
        if progress is not None:
            progress(k + 1, steps)


def _scan_groups(indices: list[int], scans: list[Scans | None]) -> list[list[int]]:
    """Runs whose scans can share one node_step call: all without obstacles, or all with
    scans of the same angles and range."""
    groups: dict[object, list[int]] = {}
    for i in indices:
        s = scans[i]
        key = (
            None if s is None else (s.ranges.shape[1], s.angle_min, s.angle_increment, s.range_max)
        )
        groups.setdefault(key, []).append(i)
    return list(groups.values())


def _batched_step(
    params: TrackerParams,
    observed: list[tuple[_Run, np.ndarray, Scans | None]],
    reports: list[np.ndarray],
) -> list[np.ndarray]:
    """One node_step over the nodes of several runs (their observations, scans and
    reports); stores each run's new state and returns its control inputs."""
    nbrs = [
        neighbours_from_reports(r.ids, obs[:, Obs.X : Obs.Y + 1], rep, params.comm_radius)
        for (r, obs, _), rep in zip(observed, reports, strict=True)
    ]
    scans = observed[0][2]
    if scans is not None:
        exits = [s.exits for _, _, s in observed]
        scans = replace(
            scans,
            ranges=np.concatenate([s.ranges for _, _, s in observed]),
            exits=None
            if all(e is None for e in exits)
            else np.concatenate(
                [
                    np.full(s.ranges.shape, np.nan) if s.exits is None else s.exits
                    for _, _, s in observed
                ]
            ),
        )
    state, u = node_step(
        params,
        np.concatenate([r.ids for r, _, _ in observed]),
        np.concatenate([obs for _, obs, _ in observed]),
        NodeState.concatenate([r.state for r, _, _ in observed]),
        Neighbours.concatenate(nbrs),
        scans,
    )
    out, first = [], 0
    for r, _, _ in observed:
        rows = np.arange(first, first + r.ids.shape[0])
        r.state = state.take(rows)
        out.append(u[rows])
        first += r.ids.shape[0]
    return out


def _record(run: _Run, k: int, params: TrackerParams, scans: Scans | None, u: np.ndarray) -> None:
    """Advance the run's world by the moves u and record step k."""
    world, recorder = run.world, run.recorder
    positions, target = world.positions.copy(), world.target_state
    if world.plume is not None and k % run.scenario.world["density_every"] == 0:
        recorder.add_density(k, world.plume.rho)
    virtual = virtual_record(params, positions, scans)
    before = world.collisions
    moves = world.advance(u, run.alive)
    extras = {
        "virtual": virtual,
        "clearance": world.last_clearance.copy(),
        "collisions": np.int64(world.collisions - before),
    }
    recorder.add(k * params.dt, target, positions, moves, run.state, run.alive, extras)


def planner_clearance(world: World) -> Callable[[np.ndarray, np.ndarray], np.ndarray] | None:
    """The world's path clearance for the fisher planner (None without obstacles)."""
    return world.obstacles.segment_clearance if world.has_obstacles else None


def world_scans(world: World) -> Scans | None:
    """The nodes' scans of the current step as the node core takes them (None without
    obstacles): float32 ranges and float32 angles, exactly what a LaserScan carries."""
    if not world.has_obstacles:
        return None
    exits = world.scan_exits()
    return Scans(
        world.scans().astype(np.float64),
        float(world.angle_min),
        float(world.angle_increment),
        float(np.float32(world.params.scan_range)),
        None if np.isnan(exits).all() else exits.astype(np.float64),
    )


def node_exits(scans: Scans, i: int) -> np.ndarray | None:
    """Node i's exits (A,) as its LaserScan's intensities carry them: None unless it is
    inside an obstacle."""
    if scans.exits is None or np.isnan(scans.exits[i]).all():
        return None
    return scans.exits[i]


def scans_of(scans: Scans, i: int) -> Scans:
    """Node i's own scan out of a batch's, as its LaserScan carries it."""
    exits = node_exits(scans, i)
    return replace(
        scans, ranges=scans.ranges[i : i + 1], exits=None if exits is None else exits[None]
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
        own_scan = None if scans is None else scans_of(scans, i)
        part, u_i = node_step(capped, ids[i : i + 1], own, state.take([i]), nbrs, own_scan)
        parts.append(part)
        u[i] = u_i[0]
    merged = NodeState.concatenate(parts)
    return merged, u
