"""The escape step of a node that no step of max J can keep clear of an obstacle (a moving
one has come within margin + v_o dt on every side): it backs off as far as it can, but never
along a path through the obstacle, even where the farthest end point lies behind it."""

import numpy as np

from mstrack_node.core.motion import MotionProblem, best_step

MARGIN = 0.5  # path_radius: obstacle_margin
END_RADIUS = 1.0  # margin + obstacle_max_speed dt (0.5 m/s, 1 s)


def pinned_node(field_west: float = -0.5) -> MotionProblem:
    """A node at the origin with a thin wall 0.3 m east of it (scan points x = 0.3, 0.1 m
    apart) and the field border `field_west` to its west: no end point of a step lies 1 m
    from the wall, and the farthest end points (3 m east) lie behind it."""
    wall = np.stack([np.full(201, 0.3), np.linspace(-10.0, 10.0, 201)], axis=1)
    return MotionProblem(
        own=np.zeros((1, 2)),
        own_var=np.ones(1),
        target=np.array([[20.0, 0.0]]),
        base_info=np.eye(2)[None],
        nbr=np.zeros((1, 0, 2)),
        edges=np.zeros((1, 0), bool),
        amplitude=100.0,
        comm_radius=30.0,
        stretch_start=0.8,
        alpha=1.0,
        beta=0.001,
        mass=1.0,
        dt=1.0,
        max_step=3.0,
        field=(field_west, -50.0, 50.0, 50.0),
        quality="none",
        keep_points=wall[None],
        keep_mask=np.ones((1, wall.shape[0]), bool),
        path_radius=MARGIN,
        end_radius=END_RADIUS,
    )


def _path_distance(start: np.ndarray, end: np.ndarray, points: np.ndarray) -> float:
    """Brute force: the least distance from the points to the segment start -> end."""
    s = np.linspace(0.0, 1.0, 2001)[:, None]
    path = start + s * (end - start)
    return float(np.min(np.linalg.norm(path[:, None, :] - points[None], axis=-1)))


def test_a_pinned_node_backs_off_and_does_not_drive_through_the_wall():
    p = pinned_node()
    step = best_step(p)[0]
    end = p.own[0] + step
    wall = p.keep_points[0]
    assert end[0] < 0.3, f"the escape step {step} goes through the wall at x = 0.3"
    # the path never comes closer to the wall than the node already is (0.3 m)
    assert _path_distance(p.own[0], end, wall) >= 0.3 - 1e-9
    # and it gets as far from the wall as the border lets it: 0.8 m at x = -0.5
    assert np.min(np.linalg.norm(wall - end, axis=1)) >= 0.8 - 1e-6
    assert end[0] >= -0.5 - 1e-9, "the step stays in the field"


def test_with_room_behind_it_the_node_backs_off_beyond_the_end_radius_instead():
    """Control: with the border far off some step is feasible, and no escape is needed."""
    p = pinned_node(field_west=-20.0)
    end = p.own[0] + best_step(p)[0]
    assert np.min(np.linalg.norm(p.keep_points[0] - end, axis=1)) >= END_RADIUS - 1e-9
    assert end[0] < 0.3
