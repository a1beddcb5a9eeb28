"""A moving obstacle that runs over a node: the world lets the node out (it judges only the
part of its path after it has left the obstacles), the scan tells the node where each beam
leaves them (`Scans.exits`, a LaserScan's intensities), and the node takes the way out
that is fastest within its limits. Nodes outside obstacles are not affected."""

from pathlib import Path

import numpy as np
import pytest

from mstrack_node.core.tracker import (
    NodeState,
    compose_reports,
    neighbours_from_reports,
    node_step,
)
from mstrack_world.core.obstacles import ObstacleField, parse_obstacles
from mstrack_world.core.world import World
from mstrack_world.reference_sim import scans_of, simulate, world_scans
from mstrack_world.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
FIELD = (0.0, 0.0, 60.0, 60.0)
# a wall across the whole field, 4 m thick, going west 30 m at 0.5 m/s: it must run over
# a node between it and the west border
WALL = "polygon(10, -5, 14, -5, 14, 65, 10, 65) path(0.5, -30, 0)"


def wall_scenario(steps: int = 40, **overrides):
    return load_scenario(
        ROOT / "config" / "point_obstacles.yaml",
        {
            "field": list(FIELD),
            "obstacles": WALL,
            "layout": "positions",
            "nodes": 2,
            "positions": [3.0, 30.0, 28.0, 30.0],
            "target_start": [45.0, 30.0],
            "target_speed": 1.0,
            "steps": steps,
            **overrides,
        },
    )


def march(field: ObstacleField, point: np.ndarray, u: np.ndarray, limit: float) -> float:
    """Brute force: the first distance along u where the point is outside every obstacle."""
    s = np.arange(0.0, limit, 1e-4)
    out = field.clearance(point + s[:, None] * u) > 0.0
    return float(s[np.argmax(out)]) if out.any() else np.inf


@pytest.mark.parametrize(
    "text, point",
    [
        ("disk(50, 50, 5)", (51.0, 49.0)),
        ("polygon(40,40, 60,40, 60,60, 55,60, 50,45, 45,60, 40,60)", (42.0, 50.0)),  # a notch
        ("disk(50, 50, 5); disk(56, 50, 3)", (53.0, 50.0)),  # two that overlap
        ("disk(50, 50, 5); polygon(54,48, 62,48, 62,52, 54,52)", (50.0, 50.0)),
        ("disk(50, 50, 5)", (60.0, 60.0)),  # outside: 0
    ],
)
def test_leave_distance_matches_marching_along_the_ray(text, point):
    field = ObstacleField(parse_obstacles(text), (0.0, 0.0, 100.0, 100.0), 1.0)
    ang = np.linspace(-np.pi, np.pi, 24, endpoint=False)
    u = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    p = np.tile(np.array(point, float), (len(ang), 1))
    got = field.leave_distance(p, u, 20.0)
    want = np.array([march(field, p[0], d, 20.0) for d in u])
    np.testing.assert_allclose(got, want, atol=2e-4)


def test_leave_distance_is_inf_when_the_ray_stays_inside_beyond_the_limit():
    field = ObstacleField(parse_obstacles("disk(50, 50, 10)"), (0.0, 0.0, 100.0, 100.0), 1.0)
    d = field.leave_distance(np.array([[50.0, 50.0]]), np.array([[1.0, 0.0]]), 5.0)
    assert d[0] == np.inf


def test_a_node_inside_an_obstacle_may_move_out():
    """Before: every move from inside counted as entering and was cut to nothing."""
    world = World(wall_scenario().world_params, np.array([[3.0, 30.0], [28.0, 30.0]]))
    world.obstacles = ObstacleField(parse_obstacles("disk(3, 30, 2)"), FIELD, 1.0)
    applied = world.advance(np.array([[3.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(applied[0], [3.0, 0.0])
    assert world.collisions == 0
    assert world.obstacles.clearance(world.positions[:1])[0] == pytest.approx(1.0)


def test_a_node_inside_that_stands_still_counts_once_a_step():
    """Before: twice a step (its standing still counted as entering, and the end check)."""
    world = World(wall_scenario().world_params, np.array([[3.0, 30.0], [28.0, 30.0]]))
    world.obstacles = ObstacleField(parse_obstacles("disk(3, 30, 2)"), FIELD, 1.0)
    for _ in range(3):
        world.advance(np.zeros((2, 2)))
    assert world.collisions == 3


def test_a_node_that_leaves_one_obstacle_for_another_stops_where_it_left():
    world = World(wall_scenario().world_params, np.array([[3.0, 30.0], [28.0, 30.0]]))
    world.obstacles = ObstacleField(parse_obstacles("disk(3, 30, 1); disk(5.5, 30, 1)"), FIELD, 1.0)
    applied = world.advance(np.array([[3.0, 0.0], [0.0, 0.0]]))
    assert applied[0, 0] == pytest.approx(1.0, abs=1e-5)  # out of the first, not into the second
    assert world.collisions == 1
    assert world.obstacles.clearance(world.positions[:1])[0] > 0.0


def test_scan_exits_are_nan_outside_and_the_leave_distances_inside():
    world = World(wall_scenario().world_params, np.array([[3.0, 30.0], [28.0, 30.0]]))
    assert world_scans(world).exits is None  # nobody inside: the scans are as before
    world.obstacles = ObstacleField(parse_obstacles("disk(3, 30, 2)"), FIELD, 1.0)
    scans = world_scans(world)
    assert np.isnan(scans.exits[1]).all()
    assert (scans.ranges[0] == 0).all()  # the ranges say only: inside
    np.testing.assert_allclose(scans.exits[0], 2.0, atol=1e-5)  # the centre of the disk


def _step(world: World, params, state: NodeState):
    n = world.positions.shape[0]
    ids = np.arange(n, dtype=float)
    obs = world.observe()
    scans = world_scans(world)
    reports = compose_reports(ids, obs, state)
    nbrs = neighbours_from_reports(ids, obs[:, 1:3], reports, params.comm_radius)
    return node_step(params, ids, obs, state, nbrs, scans), (ids, obs, nbrs, scans)


def test_a_node_under_a_wall_at_the_border_goes_through_it_at_full_speed():
    """The nearer exit lies beyond the west border: the node takes the one through the wall
    (east), 3 m, the speed limit."""
    sc = wall_scenario()
    world = World(sc.world_params, np.array([[1.0, 30.0], [28.0, 30.0]]))
    world.obstacles = ObstacleField(
        parse_obstacles("polygon(0, -5, 4, -5, 4, 65, 0, 65)"), FIELD, 1.0
    )
    (_, u), _ = _step(world, sc.tracker, NodeState.initial(2))
    np.testing.assert_allclose(u[0], [3.0, 0.0], atol=1e-6)


def test_a_node_inside_a_disk_leaves_by_the_nearest_exit_and_clears_it():
    """Radially out, to obstacle_margin + obstacle_max_speed dt beyond the surface."""
    sc = wall_scenario()
    world = World(sc.world_params, np.array([[30.0, 30.0], [50.0, 30.0]]))
    world.obstacles = ObstacleField(parse_obstacles("disk(29.5, 30, 2)"), FIELD, 1.0)
    (_, u), _ = _step(world, sc.tracker, NodeState.initial(2))
    end_radius = sc.tracker.obstacle_margin + sc.tracker.obstacle_max_speed * sc.tracker.dt
    want = 1.5 + end_radius  # 1.5 m to the surface along the beam at 0 rad
    np.testing.assert_allclose(u[0], [want, 0.0], atol=1e-3)


def test_the_way_out_of_a_node_alone_equals_its_row_in_the_batch():
    sc = wall_scenario()
    world = World(sc.world_params, np.array([[30.0, 30.0], [50.0, 30.0]]))
    world.obstacles = ObstacleField(parse_obstacles("disk(29.5, 30, 2)"), FIELD, 1.0)
    (_, u), (ids, obs, nbrs, scans) = _step(world, sc.tracker, NodeState.initial(2))
    for i in range(2):
        one = neighbours_from_reports(
            ids[i : i + 1],
            obs[i : i + 1, 1:3],
            compose_reports(ids, obs, NodeState.initial(2)),
            sc.tracker.comm_radius,
        )
        _, u_i = node_step(
            sc.tracker,
            ids[i : i + 1],
            obs[i : i + 1],
            NodeState.initial(1),
            one,
            scans_of(scans, i),
        )
        np.testing.assert_array_equal(u_i[0], u[i])


def test_a_wall_that_runs_over_a_node_at_the_border_lets_it_out_within_two_steps():
    """Simulator: before the fix the node stayed inside until the wall had passed over it
    (9 steps with negative clearance, 17 collisions: twice every step inside); now the
    overrun, one step of 3 m through the 4 m wall and one more out (3 steps, 3 collisions;
    2 since the escape step before the overrun no longer drives into the wall)."""
    summary, arrays = simulate(wall_scenario(40))
    steps_inside = int((arrays["clearance"][:, 0] < 0).sum())
    assert steps_inside <= 3, arrays["clearance"][:, 0]
    assert summary["collisions"] <= 3
    final = arrays["nodes"][-1, 0]
    assert final[0] > 4.0  # east of where the wall was: it went through


def test_a_node_not_taking_part_that_an_obstacle_runs_over_is_no_collision():
    """A dead node's last position stays in the world; a wall that passes over it is not a
    collision of the run, and its clearance is NaN (before: counted every step it was
    inside, and min_clearance_m went to the depth of the wall). Node 1, taking part, is."""
    world = World(wall_scenario().world_params, np.array([[3.0, 30.0], [5.0, 30.0]]))
    world.obstacles = ObstacleField(parse_obstacles("disk(1, 30, 1) velocity(1, 0)"), FIELD, 1.0)
    for _ in range(2):
        world.advance(np.zeros((2, 2)), np.array([False, True]))
    assert world.obstacles.clearance(world.positions[:1])[0] == pytest.approx(-1.0)  # run over
    assert np.isnan(world.last_clearance[0])
    assert world.collisions == 0
    for _ in range(2):
        world.advance(np.zeros((2, 2)), np.array([False, True]))
    assert world.collisions == 2 and world.last_clearance[1] == pytest.approx(-1.0)
