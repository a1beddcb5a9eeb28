"""The launcher's watch loop (`_watch`) carrying out a fault plan, with small stand-in
processes for the world and the sensors (no ROS): the world prints progress lines and
records what `mstrack run` tells it on stdin; a sensor runs until the world is done."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mstrack_world.launcher import FaultPlan, ProcessGroup, _watch

STEPS = 8

# prints `progress k STEPS` for k = 1..STEPS, then keeps what arrives on stdin until a line
# starting with argv[3] (or argv[5] s), writes it to argv[1] and touches argv[2]
WORLD = """
import os, select, sys, time
lines_file, done_file, last_word = sys.argv[1:4]
steps, wait_s = int(sys.argv[4]), float(sys.argv[5])
for k in range(1, steps + 1):
    print(f"progress {k} {steps}", flush=True)
    time.sleep(0.05)
got, deadline = b"", time.monotonic() + wait_s
while not any(l.startswith(last_word.encode()) for l in got.splitlines()):
    left = deadline - time.monotonic()
    if left <= 0 or not select.select([0], [], [], left)[0]:
        break
    chunk = os.read(0, 4096)
    if not chunk:
        break
    got += chunk
open(lines_file, "wb").write(got)
open(done_file, "w").close()
"""
SENSOR = "import os, sys, time\nwhile not os.path.exists(sys.argv[1]): time.sleep(0.02)"


@pytest.fixture
def stand_ins(tmp_path):
    """A function (last_word, wait_s, sensors) -> (group, started, start_sensor, lines_file)
    that starts the stand-in world and `sensors` stand-in sensors; every process is ended
    afterwards."""
    made: list[subprocess.Popen] = []
    done = tmp_path / "done"

    def sensor() -> subprocess.Popen:
        made.append(subprocess.Popen([sys.executable, "-c", SENSOR, str(done)]))
        return made[-1]

    def start(last_word: str, wait_s: float, sensors: int):
        lines = tmp_path / "world_stdin.txt"
        argv = [str(lines), str(done), last_word, str(STEPS), str(wait_s)]
        world = subprocess.Popen(
            [sys.executable, "-c", WORLD, *argv],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        made.append(world)
        group = ProcessGroup(
            world=world, sensors=[sensor() for _ in range(sensors)], owners=list(range(sensors))
        )
        started: list[tuple[int, int, int, subprocess.Popen]] = []

        def start_sensor(first: int, count: int, attempt: int) -> subprocess.Popen:
            started.append((first, count, attempt, sensor()))
            return started[-1][3]

        return group, started, start_sensor, lines

    yield start
    done.touch()
    for p in made:
        if p.poll() is None:
            p.kill()
        p.wait()
        if p.stdin:
            p.stdin.close()
        if p.stdout:
            p.stdout.close()


def test_a_killed_sensor_started_again_is_watched_and_its_old_process_kept(stand_ins, tmp_path):
    """--kill 1@3 --rejoin 1@5: the process of node 1 is SIGKILLed, the world told it is
    absent, then a new process started (attempt 1) and the world told of the rejoin, in
    that order; the old process goes to `replaced` (its exit counts at the end) and the new
    one is watched like the others."""
    group, started, start_sensor, lines = stand_ins("rejoin", 20.0, 3)
    old = group.sensors[1]
    said: list[str] = []
    faults = FaultPlan(kills={3: [1]}, rejoins={5: [1]})
    code = _watch(group, STEPS, True, faults, 1, 3, start_sensor, said.append, tmp_path / "logs")
    assert code == 0
    assert old.returncode == -9  # SIGKILL
    assert [(f, c, a) for f, c, a, _ in started] == [(1, 1, 1)]
    assert group.sensors[1] is started[0][3] and group.replaced == [old]
    assert 1 not in group.reported  # the new process is watched again
    assert lines.read_text().split("\n")[:2] == ["absent 1", "rejoin 1"]
    kill, rejoin = said
    assert kill.startswith("mstrack run: killed the sensor process of node 1 (SIGKILL)"), kill
    assert rejoin.startswith("mstrack run: starting the process of node 1 again at step"), rejoin


def test_a_rejoin_of_a_running_process_starts_nothing_and_says_so(stand_ins, tmp_path, capfd):
    """--rejoin 0@2 with no kill: the process of node 0 is running, so nothing is started,
    nothing replaced and the world is told nothing; stderr says so even with --quiet."""
    # the world listens 1 s for anything told after its last step
    group, started, start_sensor, lines = stand_ins("nothing", 1.0, 2)
    first = list(group.sensors)
    faults = FaultPlan(rejoins={2: [0]})
    code = _watch(group, STEPS, True, faults, 1, 2, start_sensor, print, tmp_path / "logs")
    assert code == 0
    assert started == [] and group.replaced == [] and group.sensors == first
    assert lines.read_text() == ""
    err = capfd.readouterr().err
    assert "--rejoin 0@2: the process of node 0 is running at step" in err, err
    assert "nothing to start again" in err
