"""Obstacles (Section III-B): scenario syntax, exact geometry, range scans, virtual nodes
(eq. 19) against brute force, phi' (eq. 20-21) against finite differences, the hard
keep-out constraint, and nodes under a moving obstacle."""

from pathlib import Path

import numpy as np
import pytest

from mstrack_node.core.obstacles import (
    keepout_fraction,
    nearby,
    obstacle_potential,
    obstacle_potential_gradient,
    scan_points,
    virtual_nodes,
)
from mstrack_node.core.tracker import (
    NodeState,
    Scans,
    TrackerParams,
    compose_reports,
    neighbours_from_reports,
    node_step,
)
from mstrack_world.core.obstacles import (
    ObstacleField,
    ObstacleSyntaxError,
    parse_obstacles,
    polygon_problem,
    scan_angles,
)
from mstrack_world.core.world import World
from mstrack_world.reference_sim import simulate, world_scans
from mstrack_world.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
FIELD = (0.0, 0.0, 100.0, 100.0)


def field_of(text: str) -> ObstacleField:
    return ObstacleField(parse_obstacles(text), FIELD, 1.0)


def boundary_samples(field: ObstacleField, index: int, count: int = 20000) -> np.ndarray:
    """Dense points on obstacle `index`'s surface (brute force)."""
    o = field.obstacles[index]
    off = field.offsets[index]
    if o.kind == "disk":
        a = np.linspace(0, 2 * np.pi, count, endpoint=False)
        return o.centre + off + o.radius * np.stack([np.cos(a), np.sin(a)], axis=1)
    v = o.vertices + off
    edges = np.stack([v, np.roll(v, -1, axis=0)], axis=1)
    t = np.linspace(0, 1, count // len(v), endpoint=False)[:, None]
    return np.concatenate([e[0] + t * (e[1] - e[0]) for e in edges])


def test_parse_shapes_and_motions():
    obs = parse_obstacles(
        "disk(10, 20, 3); polygon(0,0, 4,0, 4,4) velocity(0.5, -1); disk(1,1,1) path(2, 3, 4);"
    )
    assert [o.kind for o in obs] == ["disk", "polygon", "disk"]
    assert [o.motion for o in obs] == ["static", "velocity", "path"]
    assert obs[0].radius == 3 and obs[1].vertices.shape == (3, 2)
    assert obs[1].max_speed == pytest.approx(np.hypot(0.5, 1)) and obs[2].max_speed == 2
    assert parse_obstacles("") == []


@pytest.mark.parametrize(
    "text, reason",
    [
        ("polygon(0,0, 1,1)", "at least 3 vertices"),
        ("polygon(0,0, 4,4, 4,0, 0,4)", "self-intersecting"),
        ("polygon(0,0, 4,0, 2,0)", "zero area"),
        ("disk(1, 2)", "3 numbers"),
        ("disk(1, 2, 0)", "radius must be > 0"),
        ("disk(1, 2, x)", "not a number"),
        ("box(1, 2, 3)", "unknown shape"),
        ("disk(1, 2, 3) spin(1)", "unknown motion"),
        ("disk(1, 2, 3) path(0, 1, 1)", "speed must be > 0"),
        ("disk(1, 2, 3) velocity(1, 2) path(1, 1, 1)", "at most one motion"),
    ],
)
def test_bad_obstacles_are_refused(text, reason):
    with pytest.raises(ObstacleSyntaxError, match=reason):
        parse_obstacles(text)


def test_polygon_problem_on_simple_and_crossing_polygons():
    assert polygon_problem(np.array([[0, 0], [4, 0], [4, 4], [2, 1], [0, 4]])) == ""  # concave
    assert "self-intersecting" in polygon_problem(np.array([[0, 0], [4, 0], [0, 4], [4, 4]]))


def test_clearance_is_the_signed_distance_to_the_sampled_surface():
    """clearance: |value| = distance to the nearest boundary sample, negative inside."""
    field = field_of("disk(30, 30, 8); polygon(60,10, 80,10, 80,30, 70,20, 60,30)")
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 100, size=(300, 2))
    surface = np.concatenate([boundary_samples(field, i) for i in range(field.count)])
    brute = np.min(np.linalg.norm(pts[:, None] - surface[None], axis=2), axis=1)
    got = field.clearance(pts)
    np.testing.assert_allclose(np.abs(got), brute, atol=2e-2)
    inside_disk = np.linalg.norm(pts - 30, axis=1) < 8
    assert np.all(got[inside_disk] < 0)
    assert field.inside(np.array([[75.0, 15.0], [70.0, 25.0]])).tolist() == [True, False]


@pytest.mark.parametrize(
    "text",
    [
        "disk(0, 35, 8) velocity(-0.4, 0)",  # across the west border, moving out
        "polygon(-5,40, 20,40, 20,45, -5,45) velocity(-0.4, 0.1)",
        "disk(60, 125, 12) velocity(0.3, 0.4)",  # across the north border, moving out
        "disk(60, 60, 100) velocity(0.4, 0)",  # wider than the field
    ],
)
def test_an_obstacle_across_a_border_never_moves_faster_than_its_velocity(text):
    """A bouncing obstacle moves at most |v| dt a step, also one that starts across a field
    border (it turned round by jumping back its whole part outside: 16.8 m in one step)."""
    field = field_of(text)
    speed = field.obstacles[0].max_speed
    before = field.offsets[0].copy()
    for _ in range(30):
        field.advance()
        assert np.hypot(*(field.offsets[0] - before)) <= speed * field.dt + 1e-12
        before = field.offsets[0].copy()


def test_an_obstacle_inside_the_field_bounces_off_its_borders():
    """An obstacle that starts inside mirrors its overshoot, as before."""
    field = field_of("disk(90, 50, 9) velocity(0.75, 0)")
    field.advance()
    field.advance()  # to x = 100.5: 0.5 m beyond the east border, mirrored to 99.5
    assert field.offsets[0].tolist() == pytest.approx([0.5, 0.0])
    assert field.velocities[0].tolist() == [-0.75, 0.0]


def test_ray_casting_matches_marching_along_the_beam():
    field = field_of("disk(50, 50, 5); polygon(20,20, 30,20, 30,30, 25,24, 20,30)")
    origins = np.array([[40.0, 50.0], [25.0, 15.0], [10.0, 10.0]])
    angles = np.linspace(-np.pi, np.pi, 36, endpoint=False) + 0.013  # no beam through a vertex
    got = field.cast(origins, angles, 30.0)
    s = np.linspace(0, 30, 15001)
    for i, o in enumerate(origins):
        for j, a in enumerate(angles):
            pts = o + s[:, None] * [np.cos(a), np.sin(a)]
            inside = np.flatnonzero(field.clearance(pts) <= 0)
            want = s[inside[0]] if inside.size else np.inf
            if np.isfinite(want):
                assert got[i, j] == pytest.approx(want, abs=3e-3), (i, j)
            else:
                assert np.isinf(got[i, j]), (i, j)


@pytest.mark.parametrize(
    "text, node, expected",
    [
        ("disk(50, 50, 10)", (50.0, 62.0), 1),  # a disk: one virtual node
        ("polygon(40,40, 60,40, 60,60, 40,60)", (50.0, 62.0), 1),  # convex, facing an edge
        ("polygon(40,40, 60,40, 60,60, 40,60)", (62.0, 62.0), 1),  # convex, facing a corner
        # concave: a notch 4 m wide opening upwards; the node in it sees both of its walls
        ("polygon(30,30, 70,30, 70,60, 52,60, 52,40, 48,40, 48,60, 30,60)", (50.0, 50.0), 2),
        # ... and near its bottom the bottom too
        ("polygon(30,30, 70,30, 70,60, 52,60, 52,40, 48,40, 48,60, 30,60)", (50.0, 42.0), 3),
    ],
)
def test_virtual_nodes_are_the_nearest_surface_points(text, node, expected):
    """Every virtual node lies on the surface and is a local nearest point: brute force over
    the surface samples near it finds none closer (eq. 19); the global nearest point is one
    of them; a notch gives several (Fig. 1)."""
    field = field_of(text)
    own = np.array([node])
    a0, da = scan_angles(720)
    angles = float(a0) + float(da) * np.arange(720)
    ranges = field.cast(own, angles, 9.0).astype(np.float32).astype(float)
    pts, hit = scan_points(own, ranges, float(a0), float(da), 9.0)
    virt, mask = virtual_nodes(pts, hit, ranges, 3.0, 8)
    v = virt[0][mask[0]]
    assert len(v) == expected
    surface = boundary_samples(field, 0)
    d_surface = np.linalg.norm(surface - own[0], axis=1)
    nearest = surface[np.argmin(d_surface)]
    tol = 3.0 * np.pi / 360 * 1.5 + 1e-2  # beam spacing at the range, plus sampling
    assert np.min(np.linalg.norm(v - nearest, axis=1)) <= tol
    for p in v:
        assert abs(field.clearance(p[None])[0]) <= 1e-3  # on the surface
        local = surface[np.linalg.norm(surface - p, axis=1) <= 1.0]
        assert np.linalg.norm(p - own[0]) <= np.min(np.linalg.norm(local - own[0], axis=1)) + tol


def test_virtual_nodes_appear_within_the_safe_distance_and_vanish_beyond():
    field = field_of("disk(50, 50, 10)")
    a0, da = scan_angles(360)
    angles = float(a0) + float(da) * np.arange(360)
    counts = []
    for y in (61.0, 62.9, 63.1, 70.0):
        own = np.array([[50.0, y]])
        r = field.cast(own, angles, 9.0).astype(np.float32).astype(float)
        pts, hit = scan_points(own, r, float(a0), float(da), 9.0)
        counts.append(int(virtual_nodes(pts, hit, r, 3.0, 8)[1].sum()))
    assert counts == [1, 1, 0, 0]


def test_obstacle_potential_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    cand = rng.uniform(-2, 2, size=(4, 6, 2))
    virt = rng.uniform(-2, 2, size=(4, 3, 2))
    mask = rng.random((4, 3)) < 0.8
    g = obstacle_potential_gradient(cand, virt, mask, 3.0)
    eps = 1e-6
    for k in range(2):
        e = np.zeros(2)
        e[k] = eps
        fd = (
            obstacle_potential(cand + e, virt, mask, 3.0)
            - obstacle_potential(cand - e, virt, mask, 3.0)
        ) / (2 * eps)
        np.testing.assert_allclose(g[..., k], fd, atol=1e-6)
    assert np.any(g != 0)


def test_keepout_fraction_keeps_path_and_end_clear():
    """Brute force along every pulled-back step: the path keeps path_radius from every
    point, the end end_radius; an end that violates it is never reported feasible."""
    rng = np.random.default_rng(5)
    own = rng.uniform(-1, 1, size=(20, 2))
    pts = rng.uniform(-4, 4, size=(20, 12, 2))
    mask = np.ones((20, 12), bool)
    far = np.linalg.norm(pts - own[:, None], axis=2) > 0.6  # own starts clear of the paths
    mask &= far
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    steps = 3.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)[None].repeat(20, axis=0)
    t, ok = keepout_fraction(own, steps, np.ones((20, 16)), pts, mask, 0.5, 1.0)
    s = np.linspace(0, 1, 401)
    for b in range(20):
        p = pts[b][mask[b]]
        for c in range(16):
            if not ok[b, c]:
                continue
            path = own[b] + (t[b, c] * s)[:, None] * steps[b, c]
            d = np.linalg.norm(path[:, None] - p[None], axis=2)
            assert d.min() >= 0.5 - 1e-9
            assert d[-1].min() >= 1.0 - 1e-9
    assert ok.any() and (~ok).any() or ok.all()


def test_standing_still_inside_the_end_radius_is_infeasible():
    own = np.zeros((1, 2))
    pts = np.array([[[0.8, 0.0]]])
    t, ok = keepout_fraction(
        own, np.zeros((1, 1, 2)), np.ones((1, 1)), pts, np.ones((1, 1), bool), 0.5, 1.0
    )
    assert not ok[0, 0]
    t, ok = keepout_fraction(
        own, np.array([[[-1.0, 0.0]]]), np.ones((1, 1)), pts, np.ones((1, 1), bool), 0.5, 1.0
    )
    assert ok[0, 0] and t[0, 0] == pytest.approx(1.0)


def test_nearby_pads_in_beam_order():
    pts = np.arange(12, dtype=float).reshape(2, 3, 2)
    r = np.array([[1.0, 5.0, 2.0], [9.0, 9.0, 1.0]])
    hit = np.ones((2, 3), bool)
    near, mask = nearby(pts, hit, r, 3.0)
    assert mask.tolist() == [[True, True], [True, False]]
    np.testing.assert_array_equal(near[0], pts[0, [0, 2]])


def sweep_world(speed: float) -> tuple[World, TrackerParams]:
    """Still idle nodes in a row and a disk sweeping through it at `speed`."""
    scenario = load_scenario(
        ROOT / "config" / "point_obstacles.yaml",
        {
            "obstacles": f"disk(10, 60, 4) velocity({speed}, 0)",
            "obstacle_max_speed": speed,
            "layout": "positions",
            "nodes": 4,
            "positions": [30.0, 60.0, 50.0, 57.0, 70.0, 63.0, 50.0, 80.0],
            "target_start": [100.0, 10.0],
            "target_speed": 0.0,
        },
    )
    return World(scenario.world_params, scenario.initial_positions()), scenario.tracker


def test_a_moving_obstacle_sweeping_past_still_nodes_never_hits_them():
    """Idle nodes stand still (paper) until a disk moving at 2 m/s (below the 3 m/s node
    speed) comes within margin + v_o dt; they step aside, and no collision happens."""
    world, params = sweep_world(2.0)
    n = world.positions.shape[0]
    ids = np.arange(n, dtype=float)
    state = NodeState.initial(n)
    moved = 0
    for _ in range(40):
        obs = world.observe()
        scans = world_scans(world)
        reports = compose_reports(ids, obs, state)
        nbrs = neighbours_from_reports(ids, obs[:, 1:3], reports, params.comm_radius)
        state, u = node_step(params, ids, obs, state, nbrs, scans)
        moved += int(np.count_nonzero(np.linalg.norm(u, axis=1) > 0))
        world.advance(u)
        assert np.all(world.obstacles.clearance(world.positions) >= params.obstacle_margin - 1e-6)
    assert world.collisions == 0
    assert moved > 0  # the nodes in the disk's way had to move
    assert world.obstacles.offsets[0, 0] > 70  # the disk did sweep through the row


def test_world_never_integrates_a_node_into_an_obstacle():
    """A move commanded straight into a disk stops 1 mm short and counts as a collision."""
    world, _ = sweep_world(0.0)
    world.positions = np.array([[30.0, 60.0], [50.0, 57.0], [70.0, 63.0], [50.0, 80.0]])
    world.obstacles = field_of("disk(33, 60, 1)")
    applied = world.advance(np.array([[3.0, 0.0], [0, 0], [0, 0], [0, 0]]))
    assert world.collisions == 1
    assert world.obstacles.clearance(world.positions)[0] > 0
    assert applied[0, 0] == pytest.approx(2.0 - 1e-3, abs=1e-6)


def test_point_obstacles_scenario_keeps_clear_and_connected():
    """config/point_obstacles.yaml, 60 steps: no collision, clearance >= obstacle_margin."""
    summary, arrays = simulate(
        load_scenario(ROOT / "config" / "point_obstacles.yaml", {"steps": 60})
    )
    assert summary["collisions"] == 0 and summary["connected"] == 1.0
    assert summary["min_clearance_m"] >= 0.5 - 1e-9
    assert arrays["virtual"].shape[:2] == (60, 25)
    appeared = np.isfinite(arrays["virtual"][..., 0]).any(axis=2)
    assert appeared.any() and (~appeared).any()  # virtual nodes appear and vanish (Fig. 1)


def test_scans_carry_float32_ranges_and_angles():
    world, _ = sweep_world(0.0)
    scans = world_scans(world)
    assert isinstance(scans, Scans) and scans.ranges.shape == (4, 360)
    np.testing.assert_array_equal(scans.ranges, scans.ranges.astype(np.float32))
    assert scans.angle_min == float(np.float32(-np.pi))


def test_a_fast_target_neither_jumps_an_obstacle_nor_ends_inside_one():
    """The target's step was checked only where it ends: at 20 m/s it jumped a 1 m wall
    whole (60 -> 80 across x = 70-71), and in the speed sweep's 30 m/s it ended inside the
    obstacles of config/point_obstacles.yaml and source_obstacles.yaml (4 and 19 of 300
    steps, seed 3), from a border's mirror image that nobody checked. Now it turns back."""
    wall = {
        "obstacles": "polygon(70, 0, 71, 0, 71, 120, 70, 120)",
        "target_start": [40.0, 60.0],
        "target_heading_deg": 0.0,
        "target_turn_sd": 0.0,
        "target_speed": 20.0,
        "target_path": [],
    }
    for config, overrides in (
        ("config/point_obstacles.yaml", wall),
        ("config/point_obstacles.yaml", {"target_speed": 30.0, "seed": 3}),
        ("config/source_obstacles.yaml", {"target_speed": 30.0, "seed": 3}),
    ):
        scenario = load_scenario(ROOT / config, overrides)
        world = World(scenario.world_params, scenario.initial_positions())
        for _ in range(300 if "seed" in overrides else 20):
            start = world.target.copy()
            world.advance(np.zeros_like(world.positions))
            assert world.obstacles.clearance(world.target[None])[0] > 0.0, (config, start)
            if overrides is wall:
                assert world.target[0] < 70.0, (start, world.target)


@pytest.mark.parametrize(
    ("config", "stood_before"), [("point_obstacles", 9), ("source_obstacles", 211)]
)
def test_a_fast_target_among_obstacles_reflects_instead_of_standing_still(config, stood_before):
    """At the speed sweep's 30 m/s a whole step and its reflection off the nearest surface
    were both often blocked, and the target stood still (seed 1, 300 steps, nodes standing:
    9 steps in point_obstacles.yaml, 211 in source_obstacles.yaml). Such a step is now
    taken again in sub-steps no longer than target_clearance, each reflecting where it meets
    a surface; it keeps its speed, its clearance and stays out of every obstacle."""
    scenario = load_scenario(ROOT / f"config/{config}.yaml", {"target_speed": 30.0, "seed": 1})
    world = World(scenario.world_params, scenario.initial_positions())
    stood = 0
    for _ in range(300):
        start = world.target.copy()
        world.advance(np.zeros_like(world.positions))
        stood += int(np.array_equal(start, world.target))
        assert world.obstacles.clearance(world.target[None])[0] >= 2.0, (config, start)
        assert np.linalg.norm(world.target - start) <= 30.0 + 1e-9
    assert stood == 0, f"stood still on {stood} of 300 steps (before: {stood_before})"
