"""The simulated world: node kinematics (eq. 1), target motion and noisy sensing (eq. 9)."""

import numpy as np
import pytest

from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_world.core.world import World, WorldParams, disc_graph_connected, grid_layout

FIELD = (0.0, 0.0, 120.0, 120.0)


def params(**changes):
    base = dict(
        field=FIELD,
        dt=1.0,
        sensing_radius=20.0,
        amplitude=100.0,
        noise_var=0.1,
        max_speed=3.0,
        target_start=(60.0, 60.0),
        target_speed=5.0,
        target_heading_deg=30.0,
        target_turn_sd=0.3,
        seed=1,
    )
    base.update(changes)
    return WorldParams(**base)


def run(world, steps, rng):
    """Observe and advance with random (often too large) controls; returns the history."""
    obs, targets, positions, applied = [], [], [], []
    for _ in range(steps):
        obs.append(world.observe())
        targets.append(world.target.copy())
        positions.append(world.positions.copy())
        applied.append(world.advance(rng.normal(size=world.positions.shape) * 4.0))
    return [np.array(x) for x in (obs, targets, positions, applied)]


def test_same_seed_gives_identical_runs_and_another_seed_differs():
    """Every random draw comes from the seed: two worlds with seed 5 agree bit for bit."""
    nodes = grid_layout(9, 25.0, (30.0, 30.0), 3)
    a = run(World(params(seed=5), nodes), 60, np.random.default_rng(0))
    b = run(World(params(seed=5), nodes), 60, np.random.default_rng(0))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    c = run(World(params(seed=6), nodes), 60, np.random.default_rng(0))
    assert not np.array_equal(a[1], c[1])


def test_world_clips_steps_to_speed_limit_and_keeps_nodes_in_field():
    """Applied u has ||u|| <= max_speed * dt, keeps its direction, and nodes stay in the box."""
    p = params(max_speed=2.0, dt=0.5)
    nodes = np.array([[60.0, 60.0], [0.5, 60.0], [119.8, 119.8], [30.0, 30.0]])
    world = World(p, nodes)
    rng = np.random.default_rng(1)
    for _ in range(200):
        before = world.positions.copy()
        u = rng.normal(size=(4, 2)) * 3.0
        applied = world.advance(u)
        np.testing.assert_allclose(world.positions, before + applied, atol=1e-12)
        norm = np.linalg.norm(applied, axis=1)
        assert np.all(norm <= p.max_speed * p.dt + 1e-12)
        assert np.all((world.positions >= 0.0) & (world.positions <= 120.0))
        inside = np.all((before + u > 1.5) & (before + u < 118.5), axis=1)
        unclipped = inside & (np.linalg.norm(u, axis=1) <= p.max_speed * p.dt)
        np.testing.assert_allclose(applied[unclipped], u[unclipped], atol=1e-12)
        scaled = inside & (np.linalg.norm(u, axis=1) > 1.01 * p.max_speed * p.dt)
        cos = (
            (applied[scaled] * u[scaled]).sum(axis=1)
            / norm[scaled]
            / np.linalg.norm(u[scaled], axis=1)
        )
        np.testing.assert_allclose(cos, 1.0, atol=1e-12)


def test_world_replaces_non_finite_controls_by_zero():
    """A NaN or infinite control (a crashed node) leaves that node where it is."""
    world = World(params(), np.array([[10.0, 10.0], [20.0, 20.0]]))
    applied = world.advance(np.array([[np.nan, 1.0], [np.inf, -np.inf]]))
    np.testing.assert_allclose(applied, [[0.0, 1.0], [0.0, 0.0]])


def test_target_keeps_its_speed_and_stays_in_the_field():
    """Constant speed: ||v|| = target_speed always, one step never covers more than
    speed*dt, exactly that away from the walls; reflection keeps it in the field."""
    p = params(target_turn_sd=1.0, target_speed=6.0, dt=1.5)
    world = World(p, np.array([[60.0, 60.0]]))
    lo, hi = np.array(FIELD[:2]), np.array(FIELD[2:])
    reach = p.target_speed * p.dt
    away, reflected = 0, 0
    for _ in range(2000):
        before = world.target.copy()
        world.advance(np.zeros((1, 2)))
        assert np.linalg.norm(world.target_velocity) == pytest.approx(p.target_speed, rel=1e-12)
        assert np.all((world.target >= lo) & (world.target <= hi))
        moved = np.linalg.norm(world.target - before)
        assert moved <= reach + 1e-9
        if np.all((before > lo + reach) & (before < hi - reach)):
            assert moved == pytest.approx(reach, rel=1e-12)
            away += 1
        else:
            reflected += 1
    assert away > 100 and reflected > 10


@pytest.mark.parametrize(
    ("start", "heading", "after_one", "velocity", "after_two"),
    [
        ((118.0, 60.0), 0.0, (117.0, 60.0), (-5.0, 0.0), (112.0, 60.0)),
        ((2.0, 60.0), 180.0, (3.0, 60.0), (5.0, 0.0), (8.0, 60.0)),
        ((60.0, 118.0), 90.0, (60.0, 117.0), (0.0, -5.0), (60.0, 112.0)),
        ((60.0, 2.0), -90.0, (60.0, 3.0), (0.0, 5.0), (60.0, 8.0)),
    ],
)
def test_target_reflects_off_the_field_border(start, heading, after_one, velocity, after_two):
    """At a wall the target is mirrored back inside and its velocity component flips."""
    p = params(target_start=start, target_heading_deg=heading, target_turn_sd=0.0)
    world = World(p, np.zeros((1, 2)))
    world.advance(np.zeros((1, 2)))
    np.testing.assert_allclose(world.target, after_one, atol=1e-12)
    np.testing.assert_allclose(world.target_velocity, velocity, atol=1e-12)
    world.advance(np.zeros((1, 2)))
    np.testing.assert_allclose(world.target, after_two, atol=1e-12)


def test_measurements_only_within_sensing_radius():
    """detected iff ||p - eta|| <= r_s; z = a/d + v inside (v of variance noise_var), 0 outside."""
    p = params(noise_var=0.04)
    rng = np.random.default_rng(2)
    nodes = rng.uniform(0.0, 120.0, (400, 2))
    world = World(p, nodes)
    obs = world.observe()
    d = np.linalg.norm(nodes - world.target, axis=1)
    inside = d <= p.sensing_radius
    np.testing.assert_array_equal(obs[:, Obs.DETECTED] > 0, inside)
    np.testing.assert_array_equal(obs[~inside, Obs.Z], 0.0)
    np.testing.assert_allclose(obs[:, Obs.X : Obs.Y + 1], nodes)
    np.testing.assert_array_equal(obs[:, Obs.NOISE_VAR], 0.04)
    noise = obs[inside, Obs.Z] - p.amplitude / d[inside]
    assert inside.sum() > 20
    assert np.abs(noise).max() < 6 * 0.2
    all_noise = []
    for _ in range(50):
        o = world.observe()
        dd = np.linalg.norm(nodes - world.target, axis=1)
        ins = dd <= p.sensing_radius
        all_noise.append(o[ins, Obs.Z] - p.amplitude / dd[ins])
    assert np.std(np.concatenate(all_noise)) == pytest.approx(0.2, rel=0.1)


def test_observation_carries_the_step_number():
    """Rows of step k carry k; advance() increments it."""
    world = World(params(), np.array([[10.0, 10.0]]))
    for k in range(3):
        assert world.observe()[0, Obs.STEP] == k
        world.advance(np.zeros((1, 2)))


def test_grid_layout_and_disc_graph_connectivity():
    """Row-by-row grid positions; connectivity of the r-disc graph."""
    pos = grid_layout(5, 10.0, (1.0, 2.0), 2)
    np.testing.assert_allclose(pos, [[1, 2], [11, 2], [1, 12], [11, 12], [1, 22]])
    assert grid_layout(9, 1.0, (0.0, 0.0), 0).shape == (9, 2)
    assert disc_graph_connected(pos, 10.0)
    assert not disc_graph_connected(pos, 9.99)
    assert disc_graph_connected(np.zeros((1, 2)), 1.0)
    assert not disc_graph_connected(np.array([[0.0, 0.0], [0.0, 5.0], [50.0, 0.0]]), 10.0)


def _drive(world, steps):
    """The target's positions and waypoint index over `steps` steps of a world with one node."""
    path, index = [], []
    for _ in range(steps):
        world.advance(np.zeros((1, 2)))
        path.append(world.target.copy())
        index.append(world.waypoint)
    return np.array(path), np.array(index)


def test_target_that_misses_a_waypoint_goes_on_along_the_road_not_back_round_it():
    """A target pulled weakly towards (50, 58) passes it 5 m to the south; from the step it
    is past the line through the waypoint across its leg it heads for the next one and never
    turns back west. Before, a waypoint counted only within two steps of it, so the target
    circled back to it (seed 43 of source_obstacles.yaml looped round (100, 50) on steps
    41-50)."""
    p = params(
        target_start=(10.0, 50.0),
        target_heading_deg=0.0,
        target_turn_sd=0.0,
        target_speed=2.0,
        target_path=(50.0, 58.0, 110.0, 58.0),
        target_path_gain=0.02,
    )
    path, index = _drive(World(p, np.array([[5.0, 5.0]])), 60)
    crossing = int(np.argmax(path[:, 0] > 50.0))
    assert 4.0 < 58.0 - path[crossing, 1] < 10.0, "the target must miss (50, 58) by > 2 steps"
    # (the old rule turned it west from step 47; the east border reflects it after step 54)
    assert np.all(np.diff(path[:50, 0]) > 0.0), "the target turned back to the missed waypoint"
    assert index[crossing - 1] == 0 and index[crossing + 1] == 1, index[crossing - 2 : crossing + 3]


def test_target_within_two_steps_of_a_waypoint_reaches_it_and_ends_the_road():
    """A target that comes within two steps of each waypoint in turn counts both, and after
    the last goes on by its random walk (here straight)."""
    p = params(
        target_start=(10.0, 60.0),
        target_heading_deg=0.0,
        target_turn_sd=0.0,
        target_speed=2.0,
        target_path=(40.0, 60.0, 70.0, 60.0),
        target_path_gain=0.5,
    )
    path, index = _drive(World(p, np.array([[5.0, 5.0]])), 35)
    assert index[-1] == 2
    np.testing.assert_allclose(path[:, 1], 60.0)
    np.testing.assert_allclose(np.diff(path[:, 0]), 2.0)
