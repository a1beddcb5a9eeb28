"""System tests: `mstrack run` with real OS processes against `mstrack sim`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers_processes import (
    kill_leftovers,
    mstrack,
    node_process,
    processes_mentioning,
    start_endless_run,
    wait_for_stop_handlers,
    wait_for_text,
)

from mstrack_world.launcher import STOP_GRACE_S

pytestmark = pytest.mark.system

CONFIG = "config/point_target.yaml"
SUMMARY_KEYS = {
    "scenario",
    "mode",
    "seed",
    "nodes",
    "steps",
    "dt_s",
    "rmse_m",
    "mean_det_p",
    "coverage",
    "connected",
    "active_nodes_mean",
    "moved_nodes",
    "distance_m",
    "wall_s",
    "steps_per_s",
}
ARRAY_SHAPES = {"t": 1, "target": 2, "estimate": 2, "nodes": 3, "active": 2, "det_p": 1}


def _load(out):
    summary = json.loads((out / "summary.json").read_text())
    arrays = dict(np.load(out / "run.npz"))
    return summary, arrays


def test_run_matches_sim_exactly(run_dir, tmp_path):
    """25 sensor processes and the reference simulator give the same trajectories and
    estimates (issue: max abs difference at most 1e-6 m when no message is lost)."""
    sim_dir = tmp_path / "sim"
    # 26 processes on 2 cores: a live node stalled past the config's 2 s deadline would be
    # left out of a step and the arrays would differ; none is killed here, so a long
    # deadline costs nothing
    ros = mstrack(
        "run", CONFIG, "--steps", "120", "--seed", "3", "--out", str(run_dir), "--quiet",
        "--set", "step_deadline_s=30",
    )  # fmt: skip
    assert ros.returncode == 0, ros.stderr
    sim = mstrack("sim", CONFIG, "--steps", "120", "--seed", "3", "--out", str(sim_dir), "--quiet")
    assert sim.returncode == 0, sim.stderr
    s_ros, a_ros = _load(run_dir)
    s_sim, a_sim = _load(sim_dir)
    assert SUMMARY_KEYS <= set(s_ros) and SUMMARY_KEYS <= set(s_sim)
    assert (s_ros["mode"], s_sim["mode"]) == ("ros", "sim")
    assert s_ros["failed_nodes"] == [] and s_ros["complete"] is True
    for key, ndim in ARRAY_SHAPES.items():
        assert a_ros[key].ndim == ndim and a_ros[key].shape == a_sim[key].shape, key
    assert a_ros["nodes"].shape == (120, 25, 2)
    assert a_ros["moves"].any(), "the nodes must have moved for the comparison to mean something"
    np.testing.assert_array_equal(a_ros["active"], a_sim["active"])
    for key in ("nodes", "estimate", "node_estimate", "det_p", "target"):
        diff = np.abs(a_ros[key] - a_sim[key])
        assert np.array_equal(np.isnan(a_ros[key]), np.isnan(a_sim[key])), key
        assert np.nanmax(diff) <= 1e-6, f"{key} differs by {np.nanmax(diff)}"
    for key in ("rmse_m", "mean_det_p", "coverage", "connected", "distance_m"):
        assert s_ros[key] == pytest.approx(s_sim[key], abs=1e-9), key


def test_static_run_does_not_move(run_dir):
    """--static: no node moves, in the ROS system too."""
    res = mstrack(
        "run", CONFIG, "--nodes", "9", "--steps", "30", "--static", "--out", str(run_dir), "--quiet"
    )
    assert res.returncode == 0, res.stderr
    summary, arrays = _load(run_dir)
    assert summary["moved_nodes"] == 0 and summary["distance_m"] == 0.0
    assert not arrays["moves"].any()


def test_ctrl_c_stops_every_process_and_keeps_what_was_recorded(run_dir):
    """SIGINT to `mstrack run` mid-run: exit 130, no process left, summary of the steps so far."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mstrack_world.cli",
            "run",
            CONFIG,
            "--nodes",
            "9",
            "--steps",
            "100000",
            "--out",
            str(run_dir),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert wait_for_text(run_dir / "logs" / "world.log", "starting", timeout_s=120), "no start"
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert not processes_mentioning(str(run_dir)), "processes of the run survived Ctrl-C"
    summary, arrays = _load(run_dir)
    assert summary["complete"] is False
    assert 0 < summary["steps"] == arrays["t"].shape[0] < 100000


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sensor_node_by_hand_shuts_down_cleanly(sig, tmp_path):
    """A sensor node started by hand (as with `ros2 run`) ends with code 0 on SIGINT/SIGTERM."""
    marker = f"by_hand_{tmp_path.name}"  # in its command line: the node's name
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mstrack_node.sensor_node",
            "--ros-args",
            "--params-file",
            CONFIG,
            "-p",
            "node_id:=7",
            "-p",
            f"hello_period_s:={0.01}",  # a busy timer: the signal often lands in its callback
            "-r",
            f"__node:={marker}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert wait_for_stop_handlers(proc, timeout_s=60), proc.stdout.read()
        time.sleep(1.0)  # into the spin, where the busy timer is
        assert proc.poll() is None, proc.stdout.read()
        assert processes_mentioning(marker) == [proc.pid]  # what the check below looks for
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
        assert "Traceback" not in out and "Exception in" not in out, out
        assert not processes_mentioning(marker)
    finally:
        kill_leftovers(marker)  # SIGKILLed on a failure: cleans its shared memory too
        proc.wait(timeout=30)


def test_sensor_node_rejects_out_of_range_parameter():
    """A bad parameter stops the node at start with code 2 and names the parameter."""
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "mstrack_node.sensor_node",
            "--ros-args",
            "--params-file",
            CONFIG,
            "-p",
            "node_id:=1",
            "-p",
            "max_speed:=-3.0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2, res.stderr
    assert "max_speed" in res.stderr and "allowed" in res.stderr


@pytest.mark.parametrize(
    "module, extra, complaint",
    [
        ("mstrack_node.sensor_node", [], "parameter 'node_id' is required"),
        (
            "mstrack_node.sensor_node",
            ["-p", "node_id:=1", "-p", "field:=[0.0, 0.0, -5.0, 9.0]"],
            "parameter 'field'",
        ),
        ("mstrack_world.world_node", ["-p", "field:=[0.0, 0.0, .nan, 9.0]"], "parameter 'field'"),
        ("mstrack_world.world_node", ["-p", "wind:=[.inf, 0.0]"], "parameter 'wind'"),
        (
            "mstrack_world.world_node",
            ["--params-file", "no/such/params.yaml"],
            "Couldn't parse params file: '--params-file no/such/params.yaml'",
        ),
        ("mstrack_node.sensor_node", ["-p", "node_id:=1", "-p", "dt:=[x"], "'-p dt:=[x'"),
        (
            "mstrack_world.world_node",
            ["-p", "output_dir:={held}"],
            "already holds a run (summary.json)",
        ),
        (
            "mstrack_node.sensor_node",
            ["-p", "node_id:=1", "-p", "comm_radius:=30"],
            "with a decimal point, e.g. 30.0",
        ),
        (
            # the file's world: section sets steps; ROS 2 alone would keep its 200 and wait
            # for 25 sensor nodes that never come
            "mstrack_world.world_node",
            ["--params-file", CONFIG, "-p", "use_sim_time:=false", "-p", "steps:=0"],
            "parameter 'steps'",
        ),
        (
            # rclpy ignores a name nobody declares: the world ran in lockstep, silently
            "mstrack_world.world_node",
            ["--params-file", CONFIG, "-p", "step_perod_s:=0.2"],
            "parameter 'step_perod_s': unknown to node 'world' (did you mean step_period_s?)",
        ),
        (
            "mstrack_node.sensor_node",
            ["--params-file", CONFIG, "-p", "node_id:=1", "-p", "nois_var:=0.2"],
            "parameter 'nois_var': unknown to node 'sensor_1' (did you mean noise_var?)",
        ),
        (
            # the node keeps obstacle_margin from every scan point: no virtual node, ever
            "mstrack_node.sensor_node",
            ["-p", "node_id:=1", "-p", "range_sensor:=true", "-p", "safe_distance:=0.5"],
            "parameter 'safe_distance': 0.5 m is not above obstacle_margin 0.5 m",
        ),
        (
            "mstrack_world.world_node",
            ["--params-file", "config/source_obstacles.yaml", "-p", "target_path_gain:=0.0"],
            "world.target_path_gain: 0 with a target_path of 2 waypoints",
        ),
        (
            "mstrack_world.world_node",
            ["--params-file", "config/source_obstacles.yaml", "-p", "nodes:=5"],
            "world.positions: 20 numbers for 5 nodes",
        ),
        (
            # layout positions ignored it in silence (25.0: the default value)
            "mstrack_world.world_node",
            ["--params-file", "config/source_obstacles.yaml", "-p", "layout_spacing:=25.0"],
            "world.layout_spacing: 25.0 (-p) with layout positions",
        ),
    ],
    ids=[
        "no_node_id",
        "empty_field",
        "nan_field",
        "infinite_wind",
        "no_file",
        "bad_override",
        "output_dir_holding_a_run",
        "integer_for_a_number",
        "p_over_the_world_section",
        "misspelt_world_parameter",
        "misspelt_sensor_parameter",
        "safe_distance_within_the_margin",
        "path_without_gain",
        "positions_beyond_the_nodes",
        "grid_setting_with_positions",
    ],
)
def test_nodes_started_by_hand_name_a_missing_or_impossible_parameter(
    module, extra, complaint, tmp_path
):
    """Exit code 2 before anything starts, and the message names the parameter and what is
    allowed (the node id used to be reported as out of range, a field could be empty)."""
    held = tmp_path / "held"  # a folder holding a run, for {held}
    held.mkdir()
    (held / "summary.json").write_text("{}\n")
    extra = [a.replace("{held}", str(held)) for a in extra]
    res = subprocess.run(
        [sys.executable, "-m", module, "--ros-args", *extra],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2, res.stderr
    assert complaint in res.stderr and "allowed" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
    assert (held / "summary.json").read_text() == "{}\n"


def world_by_hand(*assignments: str) -> list[str]:
    """The command of a world node started by hand on CONFIG, in wall time, with the
    `-p` assignments given."""
    command = [sys.executable, "-m", "mstrack_world.world_node", "--ros-args"]
    command += ["--params-file", CONFIG, "-p", "use_sim_time:=false"]
    for assignment in assignments:
        command += ["-p", assignment]
    return command


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_world_by_hand_stops_on_a_signal_without_a_fatal_callback(sig, tmp_path):
    """A world started by hand, waiting for its nodes, ends with code 130 on SIGINT/SIGTERM
    and no traceback: the stop used to be raised inside its tick callback, which rclpy
    logged as "[FATAL] Exception in 'timers' callback" with the signal handler's stack."""
    proc = subprocess.Popen(
        world_by_hand(f"output_dir:={tmp_path / 'out'}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert wait_for_stop_handlers(proc, timeout_s=60), proc.stdout.read()
        time.sleep(2.0)  # into the spin, where the tick runs 100 times a second
        assert proc.poll() is None
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 130, out
        assert "interrupted" in out
        assert "Traceback" not in out and "Exception in" not in out and "FATAL" not in out, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def test_world_by_hand_that_no_sensor_node_joins_exits_1(tmp_path):
    """A world started by hand whose sensor nodes never come up ends after
    startup_timeout_s with an error, nothing written, and code 1 (it was 0, as for a run)."""
    out = tmp_path / "out"
    res = subprocess.run(
        world_by_hand("startup_timeout_s:=1.0", f"output_dir:={out}"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 1, res.stderr
    assert "no sensor node came up before startup_timeout_s" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
    assert not out.exists()


@pytest.mark.parametrize("command", ["run", "sim"])
@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["does/not/exist.yaml"], "cannot read"),
        ([CONFIG, "--set", "nosuchkey=1"], "nosuchkey"),
        ([CONFIG, "--set", "max_speed=-1"], "max_speed"),
        ([CONFIG, "--set", "dt=fast"], "dt"),
        ([CONFIG, "--nodes", "0"], "nodes"),
        ([CONFIG, "--nodes", "4", "--set", "layout_spacing=35"], "connected"),
    ],
)
def test_bad_input_exits_2_before_anything_starts(command, args, named, tmp_path):
    """Bad input: exit code 2, one message naming the key and what is allowed; no process."""
    out = tmp_path / "out"
    res = mstrack(command, *args, "--out", str(out), "--quiet", timeout=60)
    assert res.returncode == 2, res.stderr
    lines = [line for line in res.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and named in lines[0], res.stderr
    assert not (out / "logs").exists()
    assert not processes_mentioning(str(out))


@pytest.mark.parametrize("policy", ["greedy", "fisher"])
def test_run_with_a_baseline_policy_matches_sim(policy, run_dir, tmp_path):
    """--policy greedy (the sensor nodes' core) and fisher (the world's planner) with real
    processes give the reference simulator's trajectories."""
    args = ("--nodes", "9", "--steps", "25", "--seed", "2", "--policy", policy, "--quiet")
    ros = mstrack("run", CONFIG, *args, "--out", str(run_dir))
    assert ros.returncode == 0, ros.stderr
    sim = mstrack("sim", CONFIG, *args, "--out", str(tmp_path / "sim"))
    assert sim.returncode == 0, sim.stderr
    s_ros, a_ros = _load(run_dir)
    s_sim, a_sim = _load(tmp_path / "sim")
    assert s_ros["policy"] == s_sim["policy"] == policy
    assert s_ros["failed_nodes"] == [] and s_ros["complete"] is True
    assert a_ros["moves"].any()
    np.testing.assert_array_equal(a_ros["active"], a_sim["active"])
    assert np.nanmax(np.abs(a_ros["nodes"] - a_sim["nodes"])) <= 1e-6
    assert s_ros["distance_m"] == pytest.approx(s_sim["distance_m"], abs=1e-9)


def test_real_time_run_keeps_its_period_and_matches_sim(run_dir, tmp_path):
    """With `step_period_s` the world paces the steps from step 1, so the run cannot go
    faster than K steps in K - 1 periods (the last round starts at its slot, K - 1 periods
    after step 1), and with every node in time the numbers are the lockstep's, so the
    reference simulator's."""
    period, steps = 1.0, 8  # reports close half a period in: room for a loaded machine
    args = ("--nodes", "9", "--steps", str(steps), "--seed", "2", "--quiet")
    paced = ("--set", f"step_period_s={period}")
    ros = mstrack("run", CONFIG, *args, *paced, "--out", str(run_dir))
    assert ros.returncode == 0, ros.stderr
    sim = mstrack("sim", CONFIG, *args, "--out", str(tmp_path / "sim"))
    assert sim.returncode == 0, sim.stderr
    s_ros, a_ros = _load(run_dir)
    _, a_sim = _load(tmp_path / "sim")
    assert s_ros["step_period_s"] == period
    fastest = steps / ((steps - 1) * period)
    assert s_ros["steps_per_s"] <= fastest + 1e-3, "a step began before its slot"  # rounding
    assert s_ros["behind_real_time_s"] >= 0.0
    assert s_ros["failed_nodes"] == [] and s_ros["complete"] is True
    assert a_ros["moves"].any()
    np.testing.assert_array_equal(a_ros["active"], a_sim["active"])
    assert np.nanmax(np.abs(a_ros["nodes"] - a_sim["nodes"])) <= 1e-6


@pytest.mark.parametrize("second", [signal.SIGINT, signal.SIGTERM])
def test_a_second_stop_signal_does_not_cut_the_stop_short(second, run_dir):
    """Ctrl-C, then Ctrl-C (or SIGTERM) again while `mstrack run` stops its processes, one
    of which is stalled (SIGSTOP): the second signal cut the stop short ("mstrack:
    interrupted", or death by SIGTERM), so the stalled process was never SIGKILLed and
    stayed behind, and no summary line was printed. Now the stop goes on to its end."""
    proc = start_endless_run(run_dir, stdout=subprocess.PIPE)
    stalled = None
    try:
        assert wait_for_text(run_dir / "logs" / "world.log", "starting", timeout_s=120)
        time.sleep(1.0)
        stalled = node_process(run_dir, 3)
        os.kill(stalled, signal.SIGSTOP)
        proc.send_signal(signal.SIGINT)
        time.sleep(1.0)  # the stop waits for the stalled process (STOP_GRACE_S)
        proc.send_signal(second)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "already stopping every process" in err, err
    killed = f"(pid {stalled}) did not stop within {STOP_GRACE_S:g} s of SIGINT and was killed"
    assert killed in err, err
    assert not processes_mentioning(str(run_dir)), "processes of the run survived"
    assert f"wrote {run_dir / 'summary.json'}" in out, out
