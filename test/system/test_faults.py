"""System tests: real processes killed (SIGKILL) and restarted mid-run, a lossy radio, the
world killed, and bad input to the new options. The run_dir fixture checks that no process
of the run and no shared-memory segment of a dead process is left behind."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from helpers_processes import (
    VENV_BIN,
    kill_leftovers,
    mstrack,
    node_process,
    orphan_shm_segments,
    processes_mentioning,
    start_endless_run,
    wait_for_stop_handlers,
    wait_for_text,
)

from mstrack_node.sensor_node import TEARDOWN_LIMIT_S
from mstrack_world.launcher import (
    FaultPlan,
    ProcessGroup,
    clean_shared_memory,
    late_exits,
    orphan_port_files,
)

pytestmark = pytest.mark.system

CONFIG = "config/point_target.yaml"


def _load(out):
    return json.loads((out / "summary.json").read_text()), dict(np.load(out / "run.npz"))


def test_ten_percent_killed_at_random_steps_and_an_active_node_restarted(run_dir):
    """--kill-fraction 0.1 kills 2 of 25 processes at random steps (SIGKILL); the active
    node 12 (next to the target's start) is killed at step 5 and started again at step 20.
    The run finishes, lists the dead in failed_nodes, coverage stays >= 0.9, node 12 rejoins
    with its pose from the world and a fresh state."""
    steps, seed = 200, 11
    res = mstrack(
        "run", CONFIG, "--steps", str(steps), "--kill-fraction", "0.1", "--kill-seed", str(seed),
        "--kill", "12@5", "--rejoin", "12@20", "--out", str(run_dir), "--quiet",
        # each dead node costs one deadline; a live node stalled past 2 s on a loaded
        # machine would be listed as rejoined too
        "--set", "step_deadline_s=6",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary, arrays = _load(run_dir)
    random_kills = FaultPlan.random(25, steps, 0.1, seed).killed_nodes()
    assert len(random_kills) == 2 and 12 not in random_kills
    assert set(summary["failed_nodes"]) >= {12, *random_kills}, summary["failed_nodes"]
    assert summary["rejoined_nodes"] == [12]
    assert summary["complete"] is True and summary["steps"] == steps
    assert summary["coverage"] >= 0.9, summary["coverage"]
    alive = arrays["alive"]
    assert arrays["active"][:5, 12].any(), "node 12 must be active when it is killed"
    dead = np.flatnonzero(~alive[:, 12])
    # the launcher kills within 0.1 s of seeing step 5 begin: a step or two later at most
    assert 5 <= dead[0] <= 10 and alive[-1, 12], "node 12 dies at step 5 and is back by the end"
    back = dead[-1] + 1
    np.testing.assert_array_equal(arrays["moves"][dead, 12], 0.0)  # the dead do not move
    np.testing.assert_array_equal(arrays["nodes"][back, 12], arrays["nodes"][dead[0], 12])
    for i in random_kills:
        assert not alive[-1, i]
    assert "sensor process of node 12 (SIGKILL)" not in res.stderr  # --quiet


def test_a_rejoin_in_a_fast_lockstep_run_takes_part_from_the_step_it_was_started_at(run_dir):
    """--kill 2@5 --rejoin 2@10 in a 40-step lockstep run of 4 nodes: the process started
    again took seconds to come up, and the run, some 20 steps a second, was over before it
    joined (in 120 steps it joined at step 84 of a rejoin at 20): the rejoin came to nothing.
    The world now holds its next step until the started node is connected, so that it takes
    part from within a few steps of the one it was started at, to the end."""
    res = mstrack(
        "run", CONFIG, "--nodes", "4", "--steps", "40", "--kill", "2@5", "--rejoin", "2@10",
        "--out", str(run_dir),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    started = re.search(r"starting the process of node 2 again at step (\d+)", res.stderr)
    assert started, res.stderr
    assert "did not take part again before the run ended" not in res.stderr, res.stderr
    summary, arrays = _load(run_dir)
    assert summary["failed_nodes"] == [2] and summary["rejoined_nodes"] == [2], summary
    alive = arrays["alive"][:, 2]
    back = int(np.flatnonzero(~alive)[-1]) + 1
    # the launcher sees a step a little after the world began it, and the world takes a step
    # or two more before the line that says the node was started reaches it
    assert int(started.group(1)) < back <= int(started.group(1)) + 5, (started.group(0), back)
    assert alive[back:].all()
    world_log = (run_dir / "logs" / "world.log").read_text()
    assert "node 2, started again, is up after" in world_log
    assert f"it takes part from step {back}" in world_log, world_log[-3000:]


def test_lossy_radio_keeps_connectivity_and_matches_sim(run_dir, tmp_path):
    """--drop 0.2: connected = 1.0 and coverage >= 0.9, and `mstrack sim --drop 0.2` with the
    same seed drops the same reports and gives the same run."""
    args = ("--steps", "150", "--seed", "2", "--drop", "0.2", "--quiet")
    # no node dies here: a long deadline keeps a stalled live node in its step
    ros = mstrack("run", CONFIG, *args, "--out", str(run_dir), "--set", "step_deadline_s=30")
    assert ros.returncode == 0, ros.stderr
    sim = mstrack("sim", CONFIG, *args, "--out", str(tmp_path / "sim"))
    assert sim.returncode == 0, sim.stderr
    s_ros, a_ros = _load(run_dir)
    s_sim, a_sim = _load(tmp_path / "sim")
    assert s_ros["failed_nodes"] == []
    assert s_ros["connected"] == 1.0 and s_ros["coverage"] >= 0.9
    assert s_ros["radio_lost_reports"] == s_sim["radio_lost_reports"] > 0
    np.testing.assert_array_equal(a_ros["active"], a_sim["active"])
    for key in ("nodes", "node_estimate", "estimate"):
        np.testing.assert_allclose(a_ros[key], a_sim[key], rtol=0, atol=1e-6, err_msg=key)


def test_the_end_of_a_run_does_not_wait_for_a_killed_nodes_acknowledgement(run_dir):
    """A SIGKILLed sensor process's reader stays matched until its lease ends (20 s), and
    never acknowledges the end of the run: the world waited the whole 5 s drain for it and
    warned that it may not stop by itself. `mstrack run` now tells the world which
    processes have ended, and the world does not wait for them."""
    res = mstrack(
        "run", CONFIG, "--nodes", "4", "--steps", "100", "--kill", "2@10", "--out",
        str(run_dir), "--quiet",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    world_log = (run_dir / "logs" / "world.log").read_text()
    assert "node 2's process ended (step" in world_log, world_log[-3000:]
    assert "neither acknowledged the end of the run" not in world_log, world_log[-3000:]
    summary, _ = _load(run_dir)
    assert summary["failed_nodes"] == [2] and summary["complete"] is True


def test_world_killed_mid_run_exits_non_zero_naming_the_world(run_dir):
    """SIGKILL of the world at step 10: the sensors get no more downlinks (they hold still),
    `mstrack run` stops them and exits 1 with a message naming the world process; once they
    have all ended it removes the Fast DDS port files they left, young as they are. The kill
    and the world's end name one step, the one the world died in (they said "killing the
    world at step 10", then "killed by signal SIGKILL at step 13")."""
    res = mstrack(
        "run", CONFIG, "--nodes", "9", "--steps", "100000", "--kill", "world@10",
        "--out", str(run_dir),
    )  # fmt: skip
    assert res.returncode == 1, res.stderr
    assert "the world process" in res.stderr and "SIGKILL" in res.stderr, res.stderr
    killed = re.search(r"killed the world \(SIGKILL\) at step (\d+)", res.stderr)
    ended = re.search(r"the world process \(pid \d+\) killed by signal SIGKILL at step (\d+) of "
                      r"100000;", res.stderr)  # fmt: skip
    assert killed and ended, res.stderr
    assert 10 <= int(killed.group(1)) == int(ended.group(1)), res.stderr  # not before step 10
    for log in (run_dir / "logs").glob("sensor_*.log"):
        assert "Traceback" not in log.read_text(), log
    first_port = 7400 + 250 * int(os.environ["ROS_DOMAIN_ID"])
    domain_ports = [f"fastrtps_port{port}" for port in range(first_port, first_port + 250)]
    left = orphan_port_files(min_age_s=float("inf"), ended=domain_ports)  # unmapped, any age
    assert not left, f"Fast DDS port files of the run's domain left: {sorted(left)}"


def test_the_fault_plan_names_every_node_of_a_process_it_kills_or_starts_again(run_dir):
    """With --nodes-per-process 2, --kill 3@5 kills the process of nodes 2 and 3 and
    --rejoin 3@10 starts it again; a --rejoin of node 0, whose process runs, does nothing.
    Each message named node 3 (or 0) alone, as if the other node of the process lived on."""
    res = mstrack(
        "run", CONFIG, "--nodes", "4", "--nodes-per-process", "2", "--steps", "200",
        "--kill", "3@5", "--rejoin", "3@10", "--rejoin", "0@12", "--out", str(run_dir),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert re.search(r"killed the sensor process of nodes 2-3 \(SIGKILL\) at step \d+", res.stderr)
    assert re.search(r"starting the process of nodes 2-3 again at step \d+", res.stderr)
    assert "--rejoin 0@12: the process of nodes 0-1 is running at step " in res.stderr
    assert "of node 3 " not in res.stderr and "of node 0 " not in res.stderr, res.stderr
    summary, _ = _load(run_dir)
    assert {2, 3} <= set(summary["failed_nodes"]), summary["failed_nodes"]


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--drop", "1.5"], "drop_probability"),
        (["--kill-fraction", "2"], "--kill-fraction"),
        (["--kill", "99@3"], "--kill"),
        (["--kill", "3"], "--kill"),
        (["--rejoin", "world@3"], "--rejoin"),
        (["--nodes-per-process", "0"], "--nodes-per-process"),
        (["--transport", "carrier-pigeon"], "--transport"),
        (["--transport", "shm", "--nodes", "60", "--set", "layout_spacing=15"], "shm"),
        (["--set", "min_step_deadline_s=0"], "min_step_deadline_s"),
        (["--set", "adaptive_deadline=3"], "adaptive_deadline"),
    ],
)
def test_bad_new_options_exit_2_before_anything_starts(args, named, tmp_path):
    """Each new option's bad values: exit 2 and one message naming it and what is allowed."""
    out = tmp_path / "out"
    res = mstrack("run", CONFIG, *args, "--out", str(out), "--quiet", timeout=60)
    assert res.returncode == 2, res.stderr
    lines = [line for line in res.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and named in lines[0] and "allowed" in lines[0], res.stderr
    assert not (out / "logs").exists()


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("world: {ros__parameters: {nodes: [1, 2}", "not valid YAML"),
        ("world:\n  ros__parameters:\n    nodes: nine\n", "world.nodes"),
        ("world:\n  ros__parameters:\n    speed_of_light: 3\n", "speed_of_light"),
        ("/**:\n  ros__parameters:\n    comm_radius: -5.0\n", "comm_radius"),
        ("/**:\n  ros__parameters:\n    field: [0, 0, 120]\n", "field"),
        ("robots: {}\n", "unknown section"),
        ("world:\n  ros__parameters:\n    layout: positions\n    nodes: 2\n"
         "    positions: [10, 10, 100, 100]\n", "connected"),
    ],
)  # fmt: skip
@pytest.mark.parametrize("command", ["run", "sim"])
def test_bad_scenario_files_exit_2_with_one_message(command, text, named, tmp_path):
    """Malformed YAML, wrong types, unknown keys, out-of-range values, a disconnected start,
    written in a scenario file: exit 2, one message naming the key, before any process."""
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    out = tmp_path / "out"
    res = mstrack(command, str(path), "--out", str(out), "--quiet", timeout=60)
    assert res.returncode == 2, res.stderr
    lines = [line for line in res.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and named in lines[0], res.stderr
    assert not (out / "logs").exists()


STUCK_TEARDOWN = """
import sys, time
import {module} as process
process.TEARDOWN_LIMIT_S = {limit_s}
process.{node_class}.destroy_node = lambda self: time.sleep(120)  # a teardown that never ends
sys.exit(process.main(sys.argv))
# {marker}
"""


def _stop_a_stuck_teardown(
    tmp_path, module: str, node_class: str, ros_args: list[str]
) -> tuple[int, str, float]:
    """Start `module`'s main with its node's destroy_node blocking and TEARDOWN_LIMIT_S 1 s,
    SIGINT it once it catches the stop signals and 2 s later, once it is up (a stop before
    that is torn down the same way): (exit code, stderr, seconds from the SIGINT to the exit)."""
    marker = f"stuck-teardown-{tmp_path.name}"
    script = STUCK_TEARDOWN.format(module=module, node_class=node_class, marker=marker, limit_s=1.0)
    proc = subprocess.Popen(
        [sys.executable, "-c", script, "--ros-args", "--params-file", CONFIG, *ros_args],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert wait_for_stop_handlers(proc, timeout_s=60), "it never caught SIGINT and SIGTERM"
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        stopped = time.monotonic()
        _, err = proc.communicate(timeout=30)
        waited = time.monotonic() - stopped
    finally:
        kill_leftovers(marker)
        # the forced exit leaves the participant's shared memory, like a SIGKILL
        subprocess.run([str(VENV_BIN / "fastdds"), "shm", "clean"], capture_output=True)
    return proc.returncode, err, waited


def test_a_stuck_teardown_ends_the_sensor_process_with_its_stacks(tmp_path):
    """A sensor process whose teardown blocks exits with code 1 once TEARDOWN_LIMIT_S has
    passed, printing where every thread stood, instead of hanging."""
    code, err, waited = _stop_a_stuck_teardown(
        tmp_path, "mstrack_node.sensor_node", "SensorNode", ["-p", "node_id:=0"]
    )
    assert code == 1, err
    assert "<lambda>" in err and "Timeout" in err, err
    assert waited < 20.0
    assert not orphan_shm_segments(), "the test cleans the segments the exit leaves"


def test_the_launchers_stop_lets_a_stuck_teardown_print_its_stacks_before_any_sigkill(tmp_path):
    """mstrack run stops its processes with SIGINT and SIGKILLs those still alive
    STOP_GRACE_S later. A sensor process whose teardown hangs ends itself TEARDOWN_LIMIT_S
    (15 s) after its teardown began, with every thread's stack in its log, and is told of
    as a watchdog's exit. With STOP_GRACE_S 10 s the SIGKILL came first: no stacks."""
    marker = f"stuck-teardown-{tmp_path.name}"
    script = STUCK_TEARDOWN.format(
        module="mstrack_node.sensor_node",
        node_class="SensorNode",
        marker=marker,
        limit_s=TEARDOWN_LIMIT_S,  # the real one
    )
    log = tmp_path / "sensor_0.log"
    command = [sys.executable, "-c", script, "--ros-args", "--params-file", CONFIG]
    try:
        with open(log, "w") as out:
            proc = subprocess.Popen(
                [*command, "-p", "node_id:=0"], stdout=out, stderr=subprocess.STDOUT
            )
        group = ProcessGroup(sensors=[proc], owners=[0], log_paths={proc.pid: log})
        assert wait_for_stop_handlers(proc, timeout_s=60), "it never caught SIGINT and SIGTERM"
        time.sleep(2.0)
        group.stop()  # as mstrack run stops its processes
    finally:
        kill_leftovers(marker)
        subprocess.run([str(VENV_BIN / "fastdds"), "shm", "clean"], capture_output=True)
    assert proc not in group.forced, "SIGKILLed before its watchdog printed the stacks"
    assert proc.returncode == 1
    text = log.read_text()
    assert "<lambda>" in text and "Timeout (0:00:15)" in text, text[-3000:]
    (line,) = late_exits(group, per=1, n=1)
    assert "exited with code 1 (as a node's teardown watchdog ends it" in line, line


# the process started again says hello once it has discovered the world, which takes up to
# about 3 s (Fast DDS's announcement period); 600 lockstep steps of 4 nodes took 2.9 s on a
# fast machine (210 steps/s), and the run ended before it joined
STEPS_TO_JOIN = 3000


def test_a_sensor_process_dead_before_the_start_is_not_waited_for_and_can_join_later(run_dir):
    """A sensor process that dies before the world has started: `mstrack run` says so at
    once and tells the world, which starts without it instead of waiting startup_timeout_s
    (600 s here, beyond this test's time-out); the process started again at step 2 says
    hello and joins, and the summary names the node as absent at the start and joined late."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "mstrack_world.cli", "run", CONFIG, "--nodes", "4",
         "--steps", str(STEPS_TO_JOIN), "--set", "startup_timeout_s=600", "--rejoin", "3@2",
         "--out", str(run_dir), "--quiet"],
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 30
    pids: set[int] = set()
    while not pids and time.monotonic() < deadline:
        pids = set(processes_mentioning(str(run_dir))) & set(processes_mentioning("node_id:=3"))
        time.sleep(0.02)
    assert pids, "the sensor process of node 3 never appeared"
    os.kill(pids.pop(), signal.SIGKILL)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err
    assert "the sensor process of node 3" in err and "killed by signal SIGKILL" in err, err
    assert "before the first step; the world is told to start without it" in err, err
    world_log = (run_dir / "logs" / "world.log").read_text()
    assert "node 3's process ended before the start: not waiting for it" in world_log
    summary, arrays = _load(run_dir)
    assert summary["absent_at_start"] == [3] and summary["failed_nodes"] == [], summary
    assert summary["joined_late"] == [3] and summary["rejoined_nodes"] == [], summary
    assert summary["complete"] is True and summary["steps"] == STEPS_TO_JOIN
    assert not arrays["alive"][0, 3] and arrays["alive"][-1, 3]


def test_a_sensor_process_that_exits_cleanly_mid_run_is_told_of(run_dir):
    """SIGTERM from outside to node 3's process mid-run: it shuts down cleanly (exit code 0)
    before the run's end, and `mstrack run` tells of it as of any other death."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "mstrack_world.cli", "run", CONFIG, "--nodes", "4",
         "--steps", "100000", "--out", str(run_dir), "--quiet"],
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    lines: list[str] = []  # the launcher's stderr, read as it comes
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")))
    reader.start()
    told = "exited with code 0 at step "
    try:
        assert wait_for_text(run_dir / "logs" / "world.log", "starting", timeout_s=120)
        time.sleep(2.0)  # well into the run
        (pid,) = set(processes_mentioning(str(run_dir))) & set(processes_mentioning("node_id:=3"))
        os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + 60  # the launcher looks every 0.1 s, if not starved
        while not any(told in ln for ln in lines) and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        reader.join(timeout=60)
    err = "".join(lines)
    assert proc.returncode == 130, err
    told = f"the sensor process of node 3 (pid {pid}) exited with code 0 at step "
    assert told in err and "the world goes on without it" in err, err


def test_a_bag_recorder_that_ends_before_the_first_step_stops_the_run_at_once(run_dir):
    """The recorder killed as soon as it is up: the world would wait for its subscriptions
    for startup_timeout_s (600 s, beyond the test's time-out); `mstrack run` instead names
    it and stops the run with code 1."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "mstrack_world.cli", "run", CONFIG, "--nodes", "4",
         "--steps", "50", "--bag", "--set", "startup_timeout_s=600", "--out", str(run_dir),
         "--quiet"],
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        pids: list[int] = []
        while not pids and time.monotonic() < deadline:
            pids = processes_mentioning(str(run_dir / "bag"))
            time.sleep(0.02)
        assert pids, "the recorder never started"
        os.kill(pids[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err
    told = f"the recorder process (pid {pids[0]}) killed by signal SIGKILL before the first step"
    assert told in err, err
    assert not processes_mentioning(str(run_dir)), "processes of the run survived"


def test_a_sensor_process_killed_by_the_fault_plan_at_step_0_is_not_waited_for(run_dir):
    """`--kill 3@0` kills node 3's process as the run starts: the launcher tells the world,
    which starts without it instead of waiting startup_timeout_s (600 s, beyond the test's
    time-out). A --rejoin of node 1, which runs, is reported as having nothing to start."""
    r = mstrack("run", CONFIG, "--nodes", "4", "--steps", "20", "--kill", "3@0",
                "--rejoin", "1@5", "--set", "startup_timeout_s=600", "--out", str(run_dir),
                "--quiet", timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "--rejoin 1@5: the process of node 1 is running" in r.stderr, r.stderr
    summary, _ = _load(run_dir)
    assert summary["absent_at_start"] == [3] and summary["failed_nodes"] == [], summary
    assert summary["complete"] is True


def test_a_stuck_world_teardown_ends_the_process_after_its_record_is_written(tmp_path):
    """The world, stopped by SIGINT while it waits for sensor nodes that never come, exits
    with code 1 and every thread's stack once TEARDOWN_LIMIT_S has passed if its teardown
    blocks (it arms the watchdog after writing what there is to write)."""
    code, err, waited = _stop_a_stuck_teardown(
        tmp_path,
        "mstrack_world.world_node",
        "WorldNode",
        ["-p", f"output_dir:={tmp_path / 'out'}", "-p", "use_sim_time:=false"],
    )
    assert code == 1, err
    assert "<lambda>" in err and "Timeout" in err, err
    assert waited < 20.0
    assert not orphan_shm_segments(), "the test cleans the segments the exit leaves"


def test_a_stalled_sensor_process_is_left_out_and_waited_for_again_once_it_goes_on(run_dir):
    """SIGSTOP to node 3's process for 2 s mid-run, then SIGCONT: the world goes on without
    it after one deadline and takes it back once it answers again. Across processes its
    report often wins the race with the others' anyway; test_world_pacing holds the case
    where it never does."""
    proc = start_endless_run(run_dir, "--set", "step_deadline_s=0.5", "--quiet")
    pid = None
    try:
        assert wait_for_text(run_dir / "logs" / "world.log", "starting", timeout_s=120)
        time.sleep(1.5)  # well into the run
        pid = node_process(run_dir, 3)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(2.0)
        os.kill(pid, signal.SIGCONT)
        time.sleep(4.0)  # hundreds of steps with node 3 back
    finally:
        if pid is not None:
            os.kill(pid, signal.SIGCONT)  # whatever failed above, it must be able to stop
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    summary, arrays = _load(run_dir)
    assert 3 in summary["failed_nodes"] and 3 in summary["rejoined_nodes"], summary
    alive = arrays["alive"][:, 3]
    assert not alive.all(), "node 3 was left out while it was stopped"
    last_out = int(np.flatnonzero(~alive)[-1])
    assert alive.size - last_out > 50, f"node 3 out until step {last_out} of {alive.size}"


def test_a_sensor_process_left_without_launcher_and_world_ends_by_itself(run_dir):
    """SIGKILL of `mstrack run` just after it started node 2's process again near the end
    of the run: that process comes up after the world has ended, so no end of the run
    reaches it. It waited for a world for ever; now (--stop-with-parent) it ends once its
    launcher has gone and no world has been up for ORPHAN_WORLDLESS_S."""
    from mstrack_node.sensor_node import ORPHAN_WORLDLESS_S

    proc = subprocess.Popen(
        [sys.executable, "-m", "mstrack_world.cli", "run", CONFIG, "--nodes", "4",
         "--steps", "60", "--set", "step_period_s=0.05", "--kill", "2@5", "--rejoin", "2@55",
         "--out", str(run_dir)],
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        for line in proc.stderr:
            if "starting the process of node 2 again" in line:
                break
        deadline = time.monotonic() + 30  # said before the process is started
        restarted: set[int] = set()  # the first process of node 2 was killed at step 5
        while not restarted and time.monotonic() < deadline:
            restarted = set(processes_mentioning(str(run_dir)))
            restarted &= set(processes_mentioning("node_id:=2"))
            time.sleep(0.01)
        assert restarted, "node 2's process was not started again"
    finally:
        proc.kill()
        proc.communicate()
    assert wait_for_text(run_dir / "summary.json", '"complete": true', timeout_s=60)
    deadline = time.monotonic() + ORPHAN_WORLDLESS_S + 40  # its import, discovery, the wait
    while processes_mentioning(str(run_dir)) and time.monotonic() < deadline:
        time.sleep(0.5)
    left = processes_mentioning(str(run_dir))
    restarted_log = (run_dir / "logs" / "sensor_2.1.log").read_text()
    assert not left, f"processes of the run still alive: {left}; node 2's log: {restarted_log}"
    assert "has gone and no world has been up" in restarted_log, restarted_log
    clean_shared_memory()  # what the killed launcher would have done for its killed node
