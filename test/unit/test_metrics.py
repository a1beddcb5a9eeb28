"""Run metrics on tiny hand-made records whose values are worked out by hand."""

import math

import numpy as np
import pytest

from mstrack_world.core.metrics import run_metrics

NAN = float("nan")


def tiny_run():
    """Three steps, three nodes; every value of interest is worked out in the test."""
    target = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    estimate = np.array([[3.0, 4.0], [NAN, NAN], [20.0, 1.0]])  # errors 5, none, 1
    det_p = np.array([2.0, NAN, 4.0])
    nodes = np.array(
        [
            [[0.0, 5.0], [40.0, 0.0], [100.0, 0.0]],  # node 0 is 5 m from the target
            [[0.0, 5.0], [40.0, 0.0], [12.0, 0.0]],  # node 2 is 2 m from it, but dead
            [[0.0, 5.0], [25.0, 0.0], [100.0, 0.0]],  # node 1 is 5 m from it
        ]
    )
    moves = np.zeros((3, 3, 2))
    moves[0, 0] = [1e-12, 0.0]  # below the 1e-9 m threshold of "moved"
    moves[1, 1] = [-15.0, 0.0]
    moves[0, 2] = [3.0, 4.0]
    active = np.array([[True, False, False], [False, True, True], [False, True, False]])
    alive = np.array([[True, True, True], [True, True, False], [True, True, True]])
    return target, estimate, det_p, nodes, moves, active, alive


def test_run_metrics_on_hand_made_arrays():
    """rmse, mean det P, tracked, coverage, connected, active nodes, moved nodes, distance."""
    m = run_metrics(*tiny_run(), comm_radius=45.0, sensing_radius=10.0)
    assert m["rmse_m"] == pytest.approx(math.sqrt((25.0 + 1.0) / 2))
    assert m["mean_det_p"] == pytest.approx(3.0)
    assert m["tracked"] == pytest.approx(2 / 3)
    # covered: step 0 by node 0; step 1 only a dead node is near; step 2 by node 1
    assert m["coverage"] == pytest.approx(2 / 3)
    # connected (r = 45, alive nodes only): 0-1 40.3 m but 1-2 60 m; 0-1 only (2 is dead); 75 m gap
    assert m["connected"] == pytest.approx(1 / 3)
    assert m["active_nodes_mean"] == pytest.approx(4 / 3)
    assert m["moved_nodes"] == 2
    assert m["distance_m"] == pytest.approx(20.0, abs=1e-9)


def test_coverage_needs_an_active_node_within_sensing_radius():
    """An idle node near the target does not cover it; a larger r_s covers more steps."""
    target, estimate, det_p, nodes, moves, active, alive = tiny_run()
    m = run_metrics(target, estimate, det_p, nodes, moves, np.zeros_like(active), alive, 45.0, 10.0)
    assert m["coverage"] == 0.0 and m["active_nodes_mean"] == 0.0
    m = run_metrics(target, estimate, det_p, nodes, moves, active, alive, 45.0, 31.0)
    assert m["coverage"] == pytest.approx(1.0)  # step 1: node 1 is 30 m away


def test_run_without_any_estimate():
    """No estimate at all: rmse and mean det P are NaN, tracked is 0."""
    target, estimate, det_p, nodes, moves, active, alive = tiny_run()
    estimate[:] = NAN
    det_p[:] = NAN
    m = run_metrics(target, estimate, det_p, nodes, moves, active, alive, 45.0, 10.0)
    assert math.isnan(m["rmse_m"]) and math.isnan(m["mean_det_p"])
    assert m["tracked"] == 0.0
