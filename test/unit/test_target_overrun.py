"""A moving obstacle that runs over the target pushes it ahead of itself, along its own
motion; against the field border, out by the shortest way that stays in the field. Before,
the world judged only the target's own moves: an obstacle faster than the target swept
over it, and the target stood inside until the obstacle had passed."""

import sys
from pathlib import Path

import numpy as np
import pytest

from mstrack_world.core.obstacles import ObstacleField, parse_obstacles
from mstrack_world.core.world import World

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_obstacle_overrun import FIELD, wall_scenario  # noqa: E402


def world_with(obstacles: str, target: tuple[float, float], target_speed: float) -> World:
    world = World(
        wall_scenario(target_speed=target_speed).world_params,
        np.array([[55.0, 55.0], [55.0, 58.0]]),
    )
    world.obstacles = ObstacleField(parse_obstacles(obstacles), FIELD, 1.0)
    world.target = np.array(target, float)
    return world


def target_clearances(world: World, steps: int) -> np.ndarray:
    out = []
    for _ in range(steps):
        world.advance(np.zeros_like(world.positions))
        out.append(world.obstacles.clearance(world.target[None])[0])
    return np.array(out)


def test_a_disk_faster_than_the_target_pushes_it_ahead():
    """The disk goes north at 0.5 m/s, the target at 0.2 m/s: it is caught and pushed, on
    the disk's surface, north at the disk's speed (before: inside 21 of the 30 steps, 5 m deep)."""
    world = world_with("disk(30, 20, 5) velocity(0, 0.5)", (30.0, 27.0), 0.2)
    clear = target_clearances(world, 30)
    assert (clear > 0.0).all(), clear
    assert world.target[1] > 40.0 - 1e-3  # the disk's north pole after 30 steps is y = 40


def test_a_wall_that_sweeps_the_target_against_the_border_lets_it_through():
    """The wall goes west across the whole field and on beyond its west border: it pushes
    the target west until a push along it would leave the field (step 20), then the target
    goes out through the wall (4 m), the shortest way that stays in the field."""
    world = world_with(
        "polygon(10, -5, 14, -5, 14, 65, 10, 65) path(0.5, -30, 0)", (6.0, 30.0), 0.2
    )
    clear = target_clearances(world, 24)
    assert (clear > 0.0).all(), clear
    lo, hi = np.array(FIELD[:2]), np.array(FIELD[2:])
    assert np.all(world.target >= lo) and np.all(world.target <= hi)
    assert world.target[0] > 14.0 - 0.5 * 24  # east of the wall, which spans x -2 .. 2 now


@pytest.mark.parametrize(
    "text, point, held",
    [
        ("disk(10, 10, 2); disk(11, 10, 2)", (10.5, 10.0), [0, 1]),
        ("disk(10, 10, 2); polygon(9,9, 20,9, 20,11, 9,11)", (15.0, 10.0), [1]),
        ("disk(10, 10, 2); polygon(9,9, 20,9, 20,11, 9,11)", (15.0, 11.0), [1]),  # on an edge
        ("disk(10, 10, 2)", (13.0, 10.0), []),
    ],
)
def test_holding_names_the_obstacles_a_point_lies_in(text, point, held):
    field = ObstacleField(parse_obstacles(text), (0.0, 0.0, 60.0, 60.0), 1.0)
    assert field.holding(np.array(point)) == held
