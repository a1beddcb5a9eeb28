"""Shared by the system tests: find, and clean up after, the processes of a run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from mstrack_world.launcher import mapped_shm_names, orphan_port_files

VENV_BIN = Path(sys.executable).parent


def processes_mentioning(text: str) -> list[int]:
    """PIDs of live processes whose command line contains `text`."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().split()[2]
        except OSError:
            continue
        if text in cmd and state != "Z":
            pids.append(int(entry.name))
    return pids


def start_endless_run(run_dir: Path, *extra: str, **popen) -> subprocess.Popen:
    """`mstrack run` of config/point_target.yaml, 4 nodes and 100000 steps, into `run_dir`
    (with `extra` arguments, stderr piped as text), that the test stops itself."""
    config = str(Path(__file__).resolve().parents[1] / "config" / "point_target.yaml")
    command = [sys.executable, "-m", "mstrack_world.cli", "run", config, "--nodes", "4"]
    command += ["--steps", "100000", "--out", str(run_dir), *extra]
    return subprocess.Popen(command, stderr=subprocess.PIPE, text=True, **popen)


def node_process(run_dir: Path, node_id: int) -> int:
    """The pid of the sensor process of `node_id` in the run into `run_dir`."""
    (pid,) = set(processes_mentioning(str(run_dir))) & set(
        processes_mentioning(f"node_id:={node_id}")
    )
    return pid


def kill_leftovers(text: str) -> list[int]:
    """SIGKILL every process mentioning `text`, clean Fast DDS shared memory; returns PIDs."""
    pids = processes_mentioning(text)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    if pids:
        subprocess.run(
            [str(VENV_BIN / "fastdds"), "shm", "clean"], capture_output=True, check=False
        )
    for path in orphan_port_files(min_age_s=2.0):  # the port files that tool keeps
        path.unlink(missing_ok=True)
    return pids


def wait_for_text(path: Path, text: str, timeout_s: float) -> bool:
    """Wait until the file at `path` exists and contains `text`; False after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.2)
    return False


def has_dds_participant(pid: int) -> bool:
    """Whether process `pid` runs a Fast DDS participant (its event thread, `dds.ev.N`):
    rclpy creates it with the first node."""
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return False
    for task in tasks:
        try:
            if (task / "comm").read_text().startswith("dds.ev."):
                return True
        except OSError:
            continue
    return False


def catches_stop_signals(pid: int) -> bool:
    """Whether process `pid` has handlers of its own for both SIGINT and SIGTERM (the
    SigCgt mask of /proc/PID/status) and has made its first node (`has_dds_participant`).
    A caught SIGTERM alone no longer tells: the start guard (start_interrupt.py) and
    mstrack's main catch it too, before the process's StopRequest (stop_signal.py) is in
    place, which it is before the first node."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    if not has_dds_participant(pid):
        return False
    caught = next(
        (int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigCgt:")),
        0,
    )
    return all(caught >> (sig - 1) & 1 for sig in (signal.SIGINT, signal.SIGTERM))


def wait_for_stop_handlers(proc: subprocess.Popen, timeout_s: float) -> bool:
    """Wait until `proc` catches SIGINT and SIGTERM itself; False if it ends first or after
    `timeout_s`. A stop signal sent before that meets the start guard or Python's default
    handler (`interrupted while starting`, or a traceback), not the process's own stop,
    however long the test slept."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if catches_stop_signals(proc.pid):
            return True
        time.sleep(0.05)
    return False


def mstrack(*args: str, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    """Run the `mstrack` command line with this interpreter."""
    return subprocess.run(
        [sys.executable, "-m", "mstrack_world.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        **kwargs,
    )


def orphan_shm_segments() -> set[str]:
    """Fast DDS shared-memory segments in /dev/shm (`fastrtps_<id>`, one per participant)
    that no live process maps: what a killed process leaves behind."""
    shm = Path("/dev/shm")
    segments = {
        p.name
        for p in shm.glob("fastrtps_*")
        if not p.name.startswith("fastrtps_port") and not p.name.endswith("_el")
    }
    if not segments:
        return set()
    return segments - mapped_shm_names()


def interrupt_group(proc: subprocess.Popen, tries: int = 6, wait_s: float = 10.0) -> str:
    """Ctrl-C the process group of `proc` (started with start_new_session) and return its
    stderr once it exits. A SIGINT that lands in a finaliser is only printed by Python and
    the program goes on, as at a terminal, so it is sent again (at most `tries` times,
    `wait_s` apart); the caller kills what is left."""
    for _ in range(tries):
        os.killpg(proc.pid, signal.SIGINT)
        try:
            return proc.communicate(timeout=wait_s)[1]
        except subprocess.TimeoutExpired:
            continue
    raise AssertionError(f"process {proc.pid} did not stop after {tries} SIGINTs")


def interrupt_after_progress(proc: subprocess.Popen, expect: str) -> str:
    """Wait for the first progress line on the stderr of `proc` (it must contain `expect`),
    Ctrl-C its group (`interrupt_group`) and return the rest of its stderr; kill the group
    if anything failed."""
    try:
        first = proc.stderr.readline()
        assert expect in first, first
        return interrupt_group(proc)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def terminate_after_progress(
    proc: subprocess.Popen,
    expect: str,
    on_progress: Callable[[], object] | None = None,
    timeout_s: float = 60.0,
) -> str:
    """Wait for the first progress line on the stderr of `proc` (it must contain `expect`),
    call `on_progress`, send SIGTERM to `proc` alone (as `kill PID` or a supervisor does) and
    return the rest of its stderr once it exits; SIGKILL its group if anything failed."""
    try:
        first = proc.stderr.readline()
        assert expect in first, first
        if on_progress is not None:
            on_progress()
        proc.send_signal(signal.SIGTERM)
        return proc.communicate(timeout=timeout_s)[1]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def child_pids(pid: int) -> list[int]:
    """PIDs of the live children of process `pid` (Linux: /proc/PID/task/*/children)."""
    children = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            children += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return children
