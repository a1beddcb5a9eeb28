"""Viewer geometry and markers: RNG edges, ellipses, layers, fixed frame."""

import numpy as np
import pytest
from visualization_msgs.msg import Marker

from mstrack_msgs_py import viz
from mstrack_msgs_py.wire import FIXED_FRAME, step_time
from mstrack_world.core.scene import (
    ROLE_ACTIVE,
    ROLE_DEAD,
    ROLE_IDLE,
    Scene,
    circle_segments,
    comm_links,
    ellipse_points,
    obstacle_segments,
    rng_edges,
)
from mstrack_world.visualization import LAYERS, scene_markers


def _scene() -> Scene:
    nodes = np.array([[0.0, 0.0], [20.0, 0.0], [10.0, 5.0], [100.0, 100.0]])
    cov = np.tile(np.eye(2), (4, 1, 1))
    return Scene(
        step=3,
        t=3.0,
        nodes=nodes,
        alive=np.array([True, True, True, False]),
        active=np.array([True, False, True, False]),
        node_mean=nodes + 1.0,
        node_cov=cov,
        target=np.array([5.0, 5.0]),
        target_path=np.array([[0.0, 5.0], [5.0, 5.0]]),
        best=0,
        comm_radius=30.0,
        sensing_radius=25.0,
    )


def test_rng_drops_the_edge_with_a_witness():
    s = _scene()
    links = comm_links(s.nodes, s.alive, s.comm_radius)
    edges = rng_edges(s.nodes, s.alive, s.comm_radius)
    assert len(links) == 3  # the dead node has none
    assert len(edges) == 2  # (0, 1) is longer than both edges through node 2
    lengths = np.linalg.norm(edges[:, 0] - edges[:, 1], axis=1)
    assert np.all(lengths < 20.0)


def test_ellipse_axes_follow_the_covariance():
    pts = ellipse_points(np.zeros((1, 2)), np.array([[[4.0, 0.0], [0.0, 1.0]]]), sigma=2.0)
    assert np.abs(pts[0, :, 0]).max() == np.float64(4.0)
    assert np.isclose(np.abs(pts[0, :, 1]).max(), 2.0, atol=0.02)
    assert circle_segments(np.zeros((2, 2)), 3.0, sides=8).shape == (16, 2, 2)


def test_roles():
    assert _scene().roles.tolist() == [ROLE_ACTIVE, ROLE_IDLE, ROLE_ACTIVE, ROLE_DEAD]


def test_markers_have_every_layer_in_the_fixed_frame():
    s = _scene()
    arr = scene_markers(s, viz.header(step_time(3, 1.0)))
    names = {m.ns for m in arr.markers}
    assert {
        "nodes",
        "sensing_range",
        "links",
        "rng",
        "target",
        "target_path",
        "estimates",
        "covariance",
        "best_estimate",
        "obstacles",
        "virtual_nodes",
    } <= names
    assert len(LAYERS) == 8
    assert all(m.header.frame_id == FIXED_FRAME for m in arr.markers)
    nodes = next(m for m in arr.markers if m.ns == "nodes")
    assert nodes.type == Marker.SPHERE_LIST and len(nodes.colors) == 4
    assert nodes.colors[0] != nodes.colors[1]  # active and idle differ
    est = next(m for m in arr.markers if m.ns == "estimates")
    assert len(est.points) == 2


def test_pose_with_covariance_holds_the_position_block():
    msg = viz.pose_with_covariance(
        viz.header(step_time(1, 1.0)), np.array([1.0, 2.0]), np.array([[2.0, 0.5], [0.5, 3.0]])
    )
    cov = np.array(msg.pose.covariance).reshape(6, 6)
    assert cov[0, 0] == 2.0 and cov[0, 1] == 0.5 and cov[1, 1] == 3.0 and cov[2, 2] == 0.0
    assert msg.header.frame_id == FIXED_FRAME


def test_a_scene_refuses_a_target_state_for_a_position():
    """The world's target state is [x, y, vx, vy]; passed as the target it drew a second,
    phantom target sphere at (vx, vy)."""
    from dataclasses import replace

    s = _scene()
    with pytest.raises(ValueError, match=r"target \(2,\)"):
        replace(s, target=np.array([5.0, 5.0, 3.0, 4.0]))
    arr = scene_markers(s, viz.header(step_time(3, 1.0)))
    (target,) = [m for m in arr.markers if m.ns == "target"]
    assert len(target.points) == 1


def test_a_long_target_path_is_thinned_to_max_path_points_keeping_its_ends():
    from dataclasses import replace

    from mstrack_world.visualization import MAX_PATH_POINTS

    path = np.column_stack([np.arange(5000.0), np.zeros(5000)])
    arr = scene_markers(replace(_scene(), target_path=path), viz.header(step_time(3, 1.0)))
    (strip,) = [m for m in arr.markers if m.ns == "target_path"]
    xs = [p.x for p in strip.points]
    assert len(xs) == MAX_PATH_POINTS and xs[0] == 0.0 and xs[-1] == 4999.0
    assert xs == sorted(xs)


def test_obstacle_outlines_are_closed_and_on_each_obstacle_s_boundary():
    disks = np.array([[10.0, 20.0, 3.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [0.0, 2.0]])
    segs = obstacle_segments(disks, [square], sides=16)
    assert segs.shape == (2 * 16 + 4, 2, 2)
    for d, (cx, cy, r, _) in enumerate(disks):  # each circle: on its radius, and closed
        ring = segs[16 * d : 16 * (d + 1)]
        assert np.allclose(np.hypot(*(ring.reshape(-1, 2) - (cx, cy)).T), r)
        assert np.allclose(ring[1:, 0], ring[:-1, 1]) and np.allclose(ring[0, 0], ring[-1, 1])
    np.testing.assert_array_equal(segs[32:, 0], square)
    np.testing.assert_array_equal(segs[32:, 1], np.roll(square, -1, axis=0))
    assert obstacle_segments(np.zeros((0, 4)), []).shape == (0, 2, 2)
    arr = scene_markers(_scene(), viz.header(step_time(3, 1.0)))  # no obstacles: empty
    assert all(not m.points for m in arr.markers if m.ns in ("obstacles", "virtual_nodes"))
