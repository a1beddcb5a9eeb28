"""System test: the run split over two simulated hosts, two network namespaces joined by a
veth pair (10.231.0.1/24 and 10.231.0.2/24, addresses that exist only inside them).

Host A runs the world and sensor nodes 0-3, host B sensor nodes 4-8. DDS is UDPv4 only
(shared memory would bypass the link: /dev/shm is common to both namespaces), bound to the
host's veth address, with discovery by unicast to both hosts' addresses (the Fast DDS
profile `mstrack run --transport udp` writes, `fastdds_udp_profile`), so no multicast is
sent and nothing but the veth pair carries DDS traffic. The test creates and removes the
namespaces; it needs root and `ip netns`.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mstrack_world.launcher import fastdds_udp_profile, write_parameter_file
from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.system

CONFIG = "config/point_target.yaml"
HOSTS = {"a": "10.231.0.1", "b": "10.231.0.2"}
GROUPS = {"a": (0, 4), "b": (4, 5)}  # first id, count
REPO = Path(__file__).resolve().parents[2]


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _netns_available() -> str | None:
    if shutil.which("ip") is None:
        return "the `ip` tool (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    probe = f"mstprobe{os.getpid() % 100000}"
    if _ip("netns", "add", probe, check=False).returncode != 0:
        return "`ip netns add` is not permitted here"
    _ip("netns", "del", probe, check=False)
    return None


@pytest.fixture
def two_hosts():
    """Namespaces {a, b} joined by a veth pair; removed afterwards with everything in them."""
    reason = _netns_available()
    if reason:
        pytest.skip(f"two simulated hosts need network namespaces: {reason}")
    tag = str(os.getpid() % 100000)
    ns = {h: f"mst{h}{tag}" for h in HOSTS}
    veth = {h: f"mstv{h}{tag}" for h in HOSTS}
    try:
        for h in HOSTS:
            _ip("netns", "add", ns[h])
        _ip("link", "add", veth["a"], "type", "veth", "peer", "name", veth["b"])
        for h, addr in HOSTS.items():
            _ip("link", "set", veth[h], "netns", ns[h])
            _ip("-n", ns[h], "addr", "add", f"{addr}/24", "dev", veth[h])
            _ip("-n", ns[h], "link", "set", "lo", "up")
            _ip("-n", ns[h], "link", "set", veth[h], "up")
        yield ns, veth
    finally:
        for h in HOSTS:
            for pid in _ip("netns", "pids", ns[h], check=False).stdout.split():
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns[h], check=False)
        subprocess.run(
            [str(Path(sys.executable).parent / "fastdds"), "shm", "clean"],
            capture_output=True,
            check=False,
        )


def _env(host: str, out: Path) -> dict[str, str]:
    profile = out / f"fastdds_{host}.xml"
    profile.write_text(fastdds_udp_profile([HOSTS[host]], list(HOSTS.values())))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "FASTDDS_"))}
    env.update(
        ROS_AUTOMATIC_DISCOVERY_RANGE="SYSTEM_DEFAULT",  # rmw_fastrtps keeps the profile
        FASTRTPS_DEFAULT_PROFILES_FILE=str(profile),
        ROS_DOMAIN_ID="7",  # the namespaces are private: any domain will do
        PYTHONUNBUFFERED="1",
    )
    return env


def _start(ns: str, host: str, cmd: list[str], log: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, *cmd],
        env=_env(host, log.parent),
        cwd=REPO,
        stderr=log.open("w"),
        **kw,
    )


def _run_split(ns: dict, out: Path, overrides: dict, watch=None) -> tuple[dict, dict, list]:
    """World + nodes 0-3 on host a, nodes 4-8 on host b. `watch(step)` is called with each
    progress step of the world; when it returns True the world is stopped with SIGINT (it
    writes what it recorded) and so are the sensors. Returns (summary, arrays, timeline)."""
    out.mkdir(parents=True)
    scenario = load_scenario(CONFIG, overrides)
    params = out / "params.yaml"
    write_parameter_file(scenario, params, out)
    n = scenario.world["nodes"]
    procs = []
    world = _start(
        ns["a"],
        "a",
        [sys.executable, "-m", "mstrack_world.world_node", "--ros-args", "--params-file",
         str(params), "-p", "use_sim_time:=false"],
        out / "world.log",
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    procs.append(world)
    for h, (first, count) in GROUPS.items():
        procs.append(
            _start(
                ns[h],
                h,
                [
                    sys.executable,
                    "-m",
                    "mstrack_node.sensor_node",
                    "--group",
                    f"{first}:{count}",
                    "--ros-args",
                    "--params-file",
                    str(params),
                    "-p",
                    f"max_nodes:={n}",
                ],
                out / f"sensors_{h}.log",
            )  # fmt: skip
        )
    timeline = []
    stopped = False
    try:
        assert world.stdout is not None
        for line in world.stdout:
            parts = line.split()
            if len(parts) == 3 and parts[0] == "progress":
                timeline.append((time.monotonic(), int(parts[1])))
                if watch is not None and not stopped and watch(int(parts[1])):
                    world.send_signal(signal.SIGINT)
                    stopped = True
        assert world.wait(timeout=60) == (130 if stopped else 0), (out / "world.log").read_text()
        for p, h in zip(procs[1:], GROUPS, strict=True):
            if stopped:
                p.send_signal(signal.SIGINT)
            # a stuck teardown ends with code 1 and the stacks in the log (TEARDOWN_LIMIT_S)
            assert p.wait(timeout=30) == 0, (out / f"sensors_{h}.log").read_text()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    summary = json.loads((out / "summary.json").read_text())
    return summary, dict(np.load(out / "run.npz")), timeline


def test_two_hosts_give_one_hosts_figures_and_survive_a_cut_link(two_hosts, tmp_path):
    ns, veth = two_hosts
    overrides = {"nodes": 9, "steps": 60, "seed": 4, "startup_timeout_s": 60.0}
    # this part compares figures with the simulator: a deadline a loaded machine cannot miss
    # (a node late by the 2 s of the scenario would count as failed); the cut below keeps 2 s
    summary, arrays, _ = _run_split(ns, tmp_path / "split", {**overrides, "step_deadline_s": 10.0})
    reference, ref_arrays = simulate(load_scenario(CONFIG, overrides))
    assert summary["failed_nodes"] == [] and summary["complete"] is True
    assert arrays["moves"].any()
    for key in ("rmse_m", "mean_det_p", "coverage", "connected", "distance_m", "tracked"):
        assert summary[key] == pytest.approx(reference[key], abs=1e-9), key
    np.testing.assert_allclose(arrays["nodes"], ref_arrays["nodes"], rtol=0, atol=1e-6)

    # Cut the link once step 20 has begun (from a thread, so that the world's output keeps
    # being read) and keep it down until the world has finished `steps_down` more steps
    # without host b: counted in steps, not seconds, since each missed step costs the world
    # its deadlines and the machine's load decides how many of them fit into a given time.
    # Stop the run once the world has done `steps_back` steps after every cut-off node is
    # back in the lockstep (steps again: in 3 s a loaded machine may do fewer than the 20
    # checked at the end).
    cut_at, steps_down, steps_back, longest_cut_s = 20, 6, 30, 120.0
    window: dict[str, float] = {}
    steps_seen: list[int] = []
    enough = threading.Event()
    cut_off = list(range(GROUPS["b"][0], sum(GROUPS["b"])))
    world_log = tmp_path / "cut" / "world.log"

    def outage() -> None:
        _ip("-n", ns["a"], "link", "set", veth["a"], "down")
        window["down"] = time.monotonic()
        window["down_step"] = steps_seen[-1]
        enough.wait(timeout=longest_cut_s)
        window["up_step"] = steps_seen[-1]
        _ip("-n", ns["a"], "link", "set", veth["a"], "up")
        window["up"] = time.monotonic()

    def watch(step: int) -> bool:
        steps_seen.append(step)
        if step == cut_at and not window:
            threading.Thread(target=outage, daemon=True).start()
        if "down_step" in window and step >= window["down_step"] + steps_down:
            enough.set()
        if "up" not in window:
            return False
        if "back" not in window:
            text = world_log.read_text()
            # back by a report in time, or by a late one (WIRE.md, LATE_READMISSIONS)
            if all(
                f"node {i} reports again" in text or f"node {i} answers again" in text
                for i in cut_off
            ):
                window["back"] = step
        return "back" in window and step >= window["back"] + steps_back

    long = {**overrides, "steps": 1_000_000, "seed": 5}
    summary, arrays, timeline = _run_split(ns, tmp_path / "cut", long, watch=watch)
    assert "back" in window, "the cut-off nodes never came back"
    assert enough.is_set(), f"the world did not go on while the link was down: {window}"
    # progress steps seen while the link was down; the first of them may be the step whose
    # reports left host b before the cut
    during = [k for _, k in timeline if window["down_step"] < k <= window["up_step"]]
    assert len(during) >= steps_down, f"the world must go on while the link is down: {during}"
    steps_during = np.array(during[1:]) - 1  # progress k: step k-1 has just been integrated
    assert set(summary["failed_nodes"]) == set(cut_off), summary
    assert set(summary["rejoined_nodes"]) == set(cut_off), summary
    assert not arrays["alive"][np.ix_(steps_during, cut_off)].any()
    np.testing.assert_array_equal(arrays["moves"][np.ix_(steps_during, cut_off)], 0.0)
    assert arrays["alive"][np.ix_(steps_during, range(GROUPS["b"][0]))].all()
    assert arrays["alive"][-20:, :].all(), "every node is back in the lockstep at the end"
    assert summary["complete"] is False  # stopped by SIGINT, as intended
