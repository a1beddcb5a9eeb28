"""Fast DDS port files left by killed processes are found (and nothing else is)."""

import json
import os
import subprocess
import sys
import time

from mstrack_world.launcher import (
    ProcessGroup,
    exited_uncleanly,
    late_exits,
    orphan_port_files,
    port_file_base,
    run_recorded,
)

# the port numbers here are above 65535, so that no live participant on this machine maps
# a file of the same name (the test would then see it as mapped)


def test_orphan_port_files_are_the_old_unmapped_port_files(tmp_path):
    old = [tmp_path / "fastrtps_port99011", tmp_path / "sem.fastrtps_port99011_mutex"]
    for path in old:
        path.write_bytes(b"x")
        os.utime(path, (time.time() - 60, time.time() - 60))
    fresh = tmp_path / "fastrtps_port99013"
    fresh.write_bytes(b"x")
    other = tmp_path / "fastrtps_0123456789abcdef"  # a data segment: `fastdds shm clean`'s
    other.write_bytes(b"x")
    os.utime(other, (time.time() - 60, time.time() - 60))
    found = orphan_port_files(tmp_path, min_age_s=10.0)
    assert sorted(found) == sorted(old)
    assert orphan_port_files(tmp_path / "none", min_age_s=0.0) == []


def test_fresh_port_files_of_processes_that_have_all_ended_are_orphans_at_once(tmp_path):
    """The port files a run's processes mapped (`ended`) are removed once they have all
    ended, however young, with their `_el` and `sem.…_mutex`; other young ones are kept."""
    ended = ["fastrtps_port99021", "fastrtps_port99000"]
    theirs = [
        tmp_path / "fastrtps_port99021",
        tmp_path / "fastrtps_port99021_el",
        tmp_path / "sem.fastrtps_port99021_mutex",
        tmp_path / "fastrtps_port99000",
    ]
    another = tmp_path / "fastrtps_port99023"  # maybe a live process's, being opened
    for path in [*theirs, another]:
        path.write_bytes(b"x")
    found = orphan_port_files(tmp_path, min_age_s=10.0, ended=ended)
    assert sorted(found) == sorted(theirs)
    assert port_file_base("sem.fastrtps_port99000_mutex") == "fastrtps_port99000"
    assert port_file_base("fastrtps_0123456789abcdef") is None


def test_processes_that_exited_uncleanly_are_the_ended_ones_with_a_nonzero_code():
    """`mstrack run` cleans shared memory after a run in which any of them exited with a
    code other than 0 (a teardown cut short by the watchdog, a crash, a signal)."""
    ok, failed, killed, running = (
        subprocess.Popen([sys.executable, "-c", code])
        for code in (
            "pass",
            "raise SystemExit(1)",
            "import time; time.sleep(60)",
            "import time; time.sleep(60)",
        )
    )
    killed.kill()
    for p in (ok, failed, killed):
        p.wait()
    try:
        assert exited_uncleanly([ok, failed, killed, running]) == [failed, killed]
    finally:
        running.kill()
        running.wait()


def test_a_killed_sensor_process_that_rejoin_replaced_still_counts_as_unclean():
    """A sensor process killed from outside and started again by --rejoin: the run's end
    looked only at the new process, which exits cleanly, and did not clean the shared
    memory the killed one may have left (`make test`: a segment left after
    test_a_sensor_process_dead_before_the_start_is_not_waited_for_and_can_join_later)."""
    killed = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    killed.kill()
    killed.wait()
    again = subprocess.Popen([sys.executable, "-c", "pass"])
    again.wait()
    group = ProcessGroup(sensors=[again], owners=[0], replaced=[killed])
    assert group.ended_uncleanly() == [killed]
    assert ProcessGroup(sensors=[again], owners=[0]).ended_uncleanly() == []


def test_the_run_tells_of_sensor_processes_that_ended_badly_after_it(tmp_path):
    """After the run: a sensor process that exited with a code other than 0 (not already
    told of) and any process `stop` had to SIGKILL are named, with their logs; a clean exit
    and one told of during the run (a death reported then, or a fault-plan kill) are not."""

    def start(code: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-c", code])

    deaf = (
        "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
        "print('deaf', flush=True); time.sleep(60)"
    )
    group = ProcessGroup(world=start("pass"))
    ended = [start("pass"), start("raise SystemExit(1)"), start("raise SystemExit(3)")]
    stalled = subprocess.Popen([sys.executable, "-c", deaf], stdout=subprocess.PIPE, text=True)
    assert stalled.stdout.readline() == "deaf\n"  # it ignores SIGINT from now on
    group.sensors = ended + [stalled]
    group.owners = [0, 1, 2, 3]
    group.log_paths = {p.pid: tmp_path / f"sensor_{i}.log" for i, p in enumerate(group.sensors)}
    group.reported.add(2)  # told of during the run
    for p in ended + [group.world]:
        p.wait()
    group.stop(grace_s=0.5)
    lines = late_exits(group, per=1, n=4)
    assert len(lines) == 2, lines
    assert "node 1 " in lines[0] and "exited with code 1" in lines[0]
    assert str(tmp_path / "sensor_1.log") in lines[0]
    assert "node 3 " in lines[1] and "was killed" in lines[1]
    assert late_exits(group, per=1, n=4) == []  # each is told once
    stalled.stdout.close()


def test_a_world_that_ends_badly_after_its_complete_record_is_told_after_the_run(tmp_path):
    """A world that exits with code 1 once it has written a complete summary.json (its
    teardown watchdog) does not fail the run; `mstrack run` tells of it afterwards. An
    absent, unreadable or incomplete summary is no complete record."""
    assert not run_recorded(tmp_path)
    summary = tmp_path / "summary.json"
    for text, recorded in (
        ("{", False),
        ("[1, 2]", False),
        (json.dumps({"complete": False}), False),
        (json.dumps({"complete": True}), True),
    ):
        summary.write_text(text)
        assert run_recorded(tmp_path) is recorded, text
    world = subprocess.Popen([sys.executable, "-c", "raise SystemExit(1)"])
    world.wait()
    group = ProcessGroup(world=world, log_paths={world.pid: tmp_path / "world.log"})
    assert late_exits(group, per=1, n=0) == []  # a failure told during the run is not repeated
    group.world_ended_late = True
    (line,) = late_exits(group, per=1, n=0)
    assert "complete record" in line and "exited with code 1" in line, line
    assert str(tmp_path / "world.log") in line
