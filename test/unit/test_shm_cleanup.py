"""Fast DDS port files left by killed processes are found (and nothing else is)."""

import os
import time

from mstrack_world.launcher import exited_uncleanly, orphan_port_files


def test_orphan_port_files_are_the_old_unmapped_port_files(tmp_path):
    old = [tmp_path / "fastrtps_port7411", tmp_path / "sem.fastrtps_port7411_mutex"]
    for path in old:
        path.write_bytes(b"x")
        os.utime(path, (time.time() - 60, time.time() - 60))
    fresh = tmp_path / "fastrtps_port7413"
    fresh.write_bytes(b"x")
    other = tmp_path / "fastrtps_0123456789abcdef"  # a data segment: `fastdds shm clean`'s
    other.write_bytes(b"x")
    os.utime(other, (time.time() - 60, time.time() - 60))
    found = orphan_port_files(tmp_path, min_age_s=10.0)
    assert sorted(found) == sorted(old)
    assert orphan_port_files(tmp_path / "none", min_age_s=0.0) == []


def test_processes_that_exited_uncleanly_are_the_ended_ones_with_a_nonzero_code():
    """`mstrack run` cleans shared memory after a run in which any of them exited with a
    code other than 0 (a teardown cut short by the watchdog, a crash, a signal)."""
    import subprocess
    import sys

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
