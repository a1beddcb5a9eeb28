"""System test: config/source_obstacles.yaml (the paper's Fig. 2) with real processes (the
world and 10 sensor nodes exchanging LaserScans, densities and reports over ROS 2) against
the reference simulator, bit for bit."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers_processes import mstrack

pytestmark = pytest.mark.system

CONFIG = "config/source_obstacles.yaml"
STEPS = "14"


def test_source_obstacles_run_matches_sim(run_dir, tmp_path):
    sim_dir = tmp_path / "sim"
    ros = mstrack("run", CONFIG, "--steps", STEPS, "--out", str(run_dir), "--quiet")
    assert ros.returncode == 0, ros.stderr
    sim = mstrack("sim", CONFIG, "--steps", STEPS, "--out", str(sim_dir), "--quiet")
    assert sim.returncode == 0, sim.stderr
    s_ros = json.loads((run_dir / "summary.json").read_text())
    s_sim = json.loads((sim_dir / "summary.json").read_text())
    assert s_ros["failed_nodes"] == [] and s_ros["complete"] is True
    for key in ("collisions", "min_clearance_m", "source_error_m", "visible", "connected"):
        assert key in s_ros and s_ros[key] == s_sim[key], key
    assert s_ros["collisions"] == 0
    a_ros, a_sim = dict(np.load(run_dir / "run.npz")), dict(np.load(sim_dir / "run.npz"))
    assert a_ros["density"].dtype == np.float32 and a_ros["density"].shape == (2, 100, 50)
    assert a_ros["source"].shape == a_ros["source_estimate"].shape == (int(STEPS), 2)
    assert np.isfinite(a_ros["source_estimate"]).any()  # a track started
    for key in a_sim:
        np.testing.assert_array_equal(a_ros[key], a_sim[key], err_msg=key)
