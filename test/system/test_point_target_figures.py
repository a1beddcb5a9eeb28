"""The issue's figures on config/point_target.yaml, seeds 1 to 5, in the reference simulator
(identical to `mstrack run`, see test_run_processes.py)."""

from __future__ import annotations

import pytest

from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import load_scenario


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_moving_network_beats_static_and_stays_connected(seed):
    """connected = 1.0, coverage >= 0.95, and lower rmse_m and mean_det_p than --static."""
    moving, _ = simulate(load_scenario("config/point_target.yaml", {"seed": seed}))
    static, _ = simulate(load_scenario("config/point_target.yaml", {"seed": seed, "mobile": False}))
    assert moving["connected"] == 1.0
    assert moving["coverage"] >= 0.95
    assert moving["rmse_m"] < static["rmse_m"]
    assert moving["mean_det_p"] < static["mean_det_p"]
    assert static["distance_m"] == 0.0 and moving["distance_m"] > 0.0
