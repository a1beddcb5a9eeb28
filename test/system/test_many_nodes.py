"""Many nodes: several sensor nodes per process, the UDPv4-only Fast DDS profile, and how
`mstrack run` adapts to or refuses a layout that cannot work. The 60- and 100-node figures
are `mstrack_world.bench_scale.measure_many_nodes` (README, "Many nodes")."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers_processes import mstrack

from mstrack_world.launcher import (
    MAX_PARTICIPANTS_PER_HOST,
    SHM_PROCESS_LIMIT,
    LaunchError,
    plan_processes,
)

CONFIG = "config/point_target.yaml"


@pytest.mark.system
def test_three_nodes_per_process_over_udp_match_sim(run_dir, tmp_path):
    """9 nodes in 3 processes on the UDPv4-only profile give `mstrack sim`'s run."""
    args = ("--nodes", "9", "--steps", "60", "--seed", "2", "--quiet")
    ros = mstrack(
        "run", CONFIG, *args, "--nodes-per-process", "3", "--transport", "udp",
        "--out", str(run_dir),
    )  # fmt: skip
    assert ros.returncode == 0, ros.stderr
    sim = mstrack("sim", CONFIG, *args, "--out", str(tmp_path / "sim"))
    assert sim.returncode == 0, sim.stderr
    logs = sorted(p.name for p in (run_dir / "logs").glob("sensors_*.log"))
    assert logs == ["sensors_0-2.log", "sensors_3-5.log", "sensors_6-8.log"]
    assert "UDPv4" in (run_dir / "fastdds_udp.xml").read_text()
    for log in (run_dir / "logs").glob("*.log"):
        assert "RTPS_TRANSPORT_SHM" not in log.read_text(), log  # no shared memory at all
    s_ros = json.loads((run_dir / "summary.json").read_text())
    assert s_ros["failed_nodes"] == [] and s_ros["complete"] is True
    a_ros, a_sim = np.load(run_dir / "run.npz"), np.load(tmp_path / "sim" / "run.npz")
    for key in ("nodes", "node_estimate"):
        np.testing.assert_allclose(a_ros[key], a_sim[key], rtol=0, atol=1e-6, err_msg=key)


def test_plan_keeps_one_process_per_node_while_it_fits():
    assert plan_processes(25, None, "auto") == (1, "shm")
    assert plan_processes(SHM_PROCESS_LIMIT - 1, None, "auto") == (1, "shm")
    assert plan_processes(100, None, "auto") == (1, "udp")  # beyond shared memory's limit
    assert plan_processes(100, 5, "auto") == (5, "shm")  # 21 processes


def test_plan_adapts_to_the_participant_limit_or_refuses():
    per, _ = plan_processes(400, None, "auto")
    assert per > 1 and 1 + -(-400 // per) <= MAX_PARTICIPANTS_PER_HOST - 10
    with pytest.raises(LaunchError, match="participants"):
        plan_processes(400, 1, "auto")
    with pytest.raises(LaunchError, match="shm"):
        plan_processes(100, 1, "shm")
    with pytest.raises(LaunchError, match="allowed"):
        plan_processes(10, 1, "tcp")
