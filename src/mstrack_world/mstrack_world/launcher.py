"""`mstrack run`: the world and one OS process per sensor node (or per K nodes), started,
watched and stopped.

The launcher writes the resolved scenario as a ROS 2 parameter file, starts the processes
with the same environment (domain id, localhost discovery, the Fast DDS transport), shows
the world's progress, reports any process that dies, carries out a fault plan (kill or
restart processes at given steps), and stops everything cleanly at the end, on Ctrl-C or
on SIGTERM.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
import yaml

from mstrack_msgs_py import wire
from mstrack_node.stop_signal import TEARDOWN_LIMIT_S
from mstrack_world.domains import free_domain_id
from mstrack_world.run_record import (
    FASTDDS_PROFILE_FILE,
    LOGS_FOLDER,
    PARAMETERS_FILE,
    check_run_dir,
    remove_earlier_run_files,
)
from mstrack_world.scenario import Scenario

# how long a process may take to end after the launcher's SIGINT before it is SIGKILLed: a
# process whose teardown hangs ends itself TEARDOWN_LIMIT_S after its teardown began,
# printing every thread's stack into its log first (the only trace of the hang); 5 s more
# for what comes before the teardown (a sensor's last spin slice and linger, the world
# writing its record) on a loaded machine. At 10 s the SIGKILL came first and the log had
# no stacks.
STOP_GRACE_S = TEARDOWN_LIMIT_S + 5.0


def ros_environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment every process of a run gets: localhost discovery and one domain id."""
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if not env.get("ROS_DOMAIN_ID"):
        env["ROS_DOMAIN_ID"] = str(free_domain_id(os.getpid()))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@dataclass(frozen=True)
class RunOptions:
    """What `mstrack run` adds to a scenario: recording, viewer topics, a Foxglove server,
    a fault plan, the process layout and the DDS transport."""

    bag: bool = False
    visualization: bool = True
    foxglove_port: int | None = None  # None: no Foxglove server
    faults: FaultPlan | None = None  # processes to kill or start again at given steps
    nodes_per_process: int | None = None  # None: one per node while that fits
    transport: str = "auto"  # auto, shm or udp (see plan_processes)
    overwrite: bool = False  # replace a run the output folder holds (else ExistingRunError)

    @property
    def observers(self) -> int:
        """Passive processes the world waits for before step 0."""
        return int(self.bag) + int(self.foxglove_port is not None)


def write_parameter_file(
    scenario: Scenario, path: Path, out_dir: Path, options: RunOptions | None = None
) -> None:
    """The scenario, overrides applied, as a ROS 2 parameter file for every process."""
    options = options or RunOptions()
    doc = scenario.ros_parameters()
    world = doc["world"]["ros__parameters"]
    world.update(output_dir=str(out_dir.resolve()), scenario_name=scenario.path, progress=True)
    world.update(visualization=options.visualization, observers=options.observers)
    world.update(absences_on_stdin=True)  # _watch tells it of sensor processes dead at start
    for section in doc.values():  # rcl's YAML parser rejects empty sequences
        params = section["ros__parameters"]
        for key in [k for k, v in params.items() if v == []]:
            del params[key]
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


def stop_with_launcher() -> list[str]:
    """`--stop-with-parent PID` with this process's pid: a child that looked up its parent
    itself, once it had imported, found init if the launcher was killed before that."""
    return ["--stop-with-parent", str(os.getpid())]


def sensor_command(node_id: int, params_file: Path, n_nodes: int, group: int = 1) -> list[str]:
    """Command line of the sensor process of `node_id` (as `ros2 run mstrack_node
    sensor_node`); with `group` > 1 the process runs nodes node_id .. node_id+group-1."""
    # --stop-with-parent: if mstrack run is killed (SIGKILL), a process that has no world
    # (restarted after its world ended, or it missed the end) ends instead of waiting for ever
    cmd = [sys.executable, "-m", "mstrack_node.sensor_node", *stop_with_launcher()]
    if group > 1:
        cmd += ["--group", f"{node_id}:{group}"]
    cmd += ["--ros-args"]
    if group == 1:
        cmd += ["-r", f"__node:={wire.sensor_node_name(node_id)}"]
    cmd += ["--params-file", str(params_file), "-p", f"max_nodes:={n_nodes}"]
    if group == 1:
        cmd += ["-p", f"node_id:={node_id}"]
    return cmd


def world_command(params_file: Path) -> list[str]:
    """Command line of the world process."""
    return [
        sys.executable,
        "-m",
        "mstrack_world.world_node",
        "--ros-args",
        "--params-file",
        str(params_file),
        "-p",
        "use_sim_time:=false",
    ]


def recorder_command(bag_dir: Path) -> list[str]:
    """Command line of the recorder process of `mstrack run --bag`."""
    # --stop-with-parent: if mstrack run is killed (SIGKILL), the recorder closes the bag and
    # ends instead of recording for ever (world and sensor nodes end with the run)
    return [
        *(sys.executable, "-m", "mstrack_world.recorder", "--all", "-o", str(bag_dir)),
        *stop_with_launcher(),
    ]


FOXGLOVE_HOST = "127.0.0.1"  # where the Foxglove bridge listens
BRIDGE_START_TIMEOUT_S = 60.0  # for the bridge to listen, before the other processes start


def foxglove_command(port: int) -> list[str]:
    """Command line of the Foxglove bridge process of `mstrack run --foxglove`."""
    return [
        *(sys.executable, "-m", "mstrack_world.foxglove_bridge", "--port", str(port)),
        *stop_with_launcher(),  # ends with mstrack run, also a killed one
    ]


def port_problem(port: int, host: str = FOXGLOVE_HOST) -> str | None:
    """Why a server could not listen on host:port now (e.g. "Address already in use"), or
    None if it can: a socket is bound there and closed again."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the bridge's server
        try:
            probe.bind((host, port))
        except OSError as exc:
            return exc.strerror or str(exc)
    return None


class ObserverStartError(RuntimeError):
    """An observer process (the bag recorder, the Foxglove bridge) ended, or the bridge did
    not listen in time, before the run started: the world would wait for it in vain."""


# Fast DDS gives each participant of a domain on one host its own unicast ports,
# 7400 + 250 domain + 10 + 2 p (+1), so p (the participant id) ends at 119.
MAX_PARTICIPANTS_PER_HOST = 120
# Above this many processes the shared-memory transport's port locks time out (see README,
# "Many nodes"), so `--transport auto` switches Fast DDS to UDPv4 over loopback.
SHM_PROCESS_LIMIT = 40
TRANSPORTS = ("auto", "shm", "udp")


@dataclass(frozen=True)
class FaultPlan:
    """Processes `mstrack run` kills (SIGKILL) or starts again at given steps.

    `kills` and `rejoins` map a step to node ids; node id -1 is the world."""

    kills: dict[int, list[int]] = field(default_factory=dict)
    rejoins: dict[int, list[int]] = field(default_factory=dict)

    @staticmethod
    def random(nodes: int, steps: int, fraction: float, seed: int) -> FaultPlan:
        """round(fraction * nodes) distinct nodes killed at random steps in [1, steps)."""
        rng = np.random.default_rng(seed)
        count = int(round(fraction * nodes))
        ids = rng.choice(nodes, size=count, replace=False)
        at = rng.integers(1, max(steps, 2), size=count)
        kills: dict[int, list[int]] = {}
        for i, k in zip(ids.tolist(), at.tolist(), strict=True):
            kills.setdefault(int(k), []).append(int(i))
        return FaultPlan(kills=kills)

    def merged(self, other: FaultPlan) -> FaultPlan:
        """Both plans together."""
        out = FaultPlan({k: list(v) for k, v in self.kills.items()}, dict(self.rejoins))
        for k, ids in other.kills.items():
            out.kills.setdefault(k, []).extend(ids)
        for k, ids in other.rejoins.items():
            out.rejoins.setdefault(k, []).extend(ids)
        return out

    def killed_nodes(self) -> list[int]:
        """Ids of the sensor nodes the plan kills."""
        return sorted({i for ids in self.kills.values() for i in ids if i >= 0})


@dataclass
class ProcessGroup:
    """The processes of one run. Observers (recorder, Foxglove bridge) start first and stop
    last, so that they see every message of the run."""

    world: subprocess.Popen | None = None
    sensors: list[subprocess.Popen] = field(default_factory=list)
    # ended sensor processes that --rejoin started again: their exit still counts at the end
    replaced: list[subprocess.Popen] = field(default_factory=list)
    owners: list[int] = field(default_factory=list)  # first node id of each sensor process
    observers: list[subprocess.Popen] = field(default_factory=list)
    logs: list[IO] = field(default_factory=list)
    # sensor processes whose end was already told (or that the fault plan killed)
    reported: set[int] = field(default_factory=set)
    observers_told: set[int] = field(default_factory=set)  # pids of those told of already
    forced: list[subprocess.Popen] = field(default_factory=list)  # SIGKILLed by stop()
    log_paths: dict[int, Path] = field(default_factory=dict)  # by pid, of every process
    world_ended_late: bool = False  # exited non-zero after writing its complete record
    port_files: set[str] = field(default_factory=set)  # /dev/shm names the processes mapped

    @property
    def killed(self) -> bool:
        return bool(self.forced)

    def all(self) -> list[subprocess.Popen]:
        return ([self.world] if self.world else []) + self.sensors

    def ended_uncleanly(self) -> list[subprocess.Popen]:
        """`exited_uncleanly` of every process the run started: also the sensor processes
        that --rejoin replaced, whose participants a kill from outside may have left in
        /dev/shm, and the observers."""
        return exited_uncleanly(self.all() + self.replaced + self.observers)

    def note_port_files(self) -> None:
        """Add the Fast DDS port files the live processes of the run map to `port_files`
        (before they are killed, for `clean_shared_memory` once they have all ended)."""
        live = [p.pid for p in self.all() + self.observers if p.poll() is None]
        mapped = mapped_shm_names(live)
        self.port_files |= {name for name in mapped if port_file_base(name)}

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """SIGINT to every live process, SIGKILL to any still alive after `grace_s`;
        the observers after the others."""
        for group in (self.all(), self.observers):
            self._stop(group, grace_s)
        for f in self.logs:
            f.close()
        if self.world is not None and self.world.stdin is not None:
            with contextlib.suppress(OSError):  # a world that has ended
                self.world.stdin.close()

    def tell_world_absent(self, node_ids: range) -> None:
        """Tell the world that these nodes' process has ended (world node parameter
        `absences_on_stdin`): one that has not started yet starts without them, and at the
        end of the run it does not wait for them to acknowledge the end."""
        self._tell_world("absent", node_ids)

    def tell_world_rejoin(self, node_ids: range) -> None:
        """Tell the world that these nodes' process has been started again: in lockstep it
        holds its next step until they are connected (up to startup_timeout_s)."""
        self._tell_world("rejoin", node_ids)

    def _tell_world(self, word: str, node_ids: range) -> None:
        """Write '`word` ID' lines for `node_ids` to the world's stdin."""
        if self.world is None or self.world.stdin is None:
            return
        try:
            self.world.stdin.write("".join(f"{word} {i}\n" for i in node_ids))
            self.world.stdin.flush()
        except OSError:  # the world has ended: _watch reports that
            pass

    def _stop(self, processes: list[subprocess.Popen], grace_s: float) -> None:
        for p in processes:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace_s
        for p in processes:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                self.forced.append(p)


def clean_shared_memory(ended_port_files: Iterable[str] = ()) -> None:
    """Remove Fast DDS shared-memory segments left by killed processes: `fastdds shm clean`
    for the data segments, then the port files it keeps (`orphan_port_files`), whatever
    their age those of `ended_port_files` (ones that processes which have all ended used)."""
    tool = Path(sys.executable).parent / "fastdds"
    if tool.exists():
        subprocess.run([str(tool), "shm", "clean"], capture_output=True, timeout=60, check=False)
    for path in orphan_port_files(ended=ended_port_files):
        path.unlink(missing_ok=True)


def mapped_shm_names(pids: Iterable[int] | None = None) -> set[str]:
    """Names of the /dev/shm files the processes `pids` (default: every live process) map
    (from /proc/<pid>/maps)."""
    mapped: set[str] = set()
    entries = (
        [Path(f"/proc/{pid}") for pid in pids] if pids is not None else Path("/proc").iterdir()
    )
    for entry in entries:
        if not entry.name.isdigit():
            continue
        try:
            maps = (entry / "maps").read_text()
        except OSError:
            continue
        for line in maps.splitlines():
            if "/dev/shm/" in line:
                mapped.add(line.rsplit("/", 1)[-1].split()[0])
    return mapped


def port_file_base(name: str) -> str | None:
    """`fastrtps_port<N>` of a Fast DDS port file's name (the port file itself, its `_el`
    file or its `sem.…_mutex`); None for any other name."""
    base = name.removeprefix("sem.").removesuffix("_mutex").removesuffix("_el")
    digits = base.removeprefix("fastrtps_port")
    return base if digits != base and digits.isdigit() else None


def orphan_port_files(
    shm: Path = Path("/dev/shm"), min_age_s: float = 10.0, ended: Iterable[str] = ()
) -> list[Path]:
    """Fast DDS port files (`fastrtps_port<N>`, its `_el` and `sem.fastrtps_port<N>_mutex`)
    that no live process maps and that are older than `min_age_s` or belong to a port of
    `ended` (port files that processes which have all ended mapped: a run's, after it; a
    younger unmapped one may be another process's that is just being opened). A SIGKILLed
    participant leaves them behind and `fastdds shm clean` (2.14) does not count them as
    zombies; hundreds of them slowed a 10-process run from about 60 to about 40 steps/s
    (measured)."""
    files = [*shm.glob("fastrtps_port*"), *shm.glob("sem.fastrtps_port*")]
    if not files:
        return []
    ended_bases = {port_file_base(name) for name in ended} - {None}
    mapped = mapped_shm_names()
    now = time.time()
    orphans = []
    for path in files:
        try:
            old = now - path.stat().st_mtime > min_age_s
        except OSError:
            continue
        if (old or port_file_base(path.name) in ended_bases) and path.name not in mapped:
            orphans.append(path)
    return orphans


class InterruptedRunError(Exception):
    pass


class LaunchError(ValueError):
    """A process layout `mstrack run` cannot start; the message says what is allowed."""


def plan_processes(nodes: int, nodes_per_process: int | None, transport: str) -> tuple[int, str]:
    """(nodes per sensor process, transport) for a run: one process per node while that fits
    in the participant limit, UDPv4 when there are too many processes for shared memory.
    LaunchError when an explicit choice cannot work."""
    if transport not in TRANSPORTS:
        raise LaunchError(f"--transport {transport!r}; allowed: {', '.join(TRANSPORTS)}")
    limit = MAX_PARTICIPANTS_PER_HOST - 10  # head room for a discovery tool or a rogue
    if nodes_per_process is None:
        per = max(1, -(-nodes // (limit - 1)))
    elif nodes_per_process < 1:
        raise LaunchError(f"--nodes-per-process {nodes_per_process}; allowed: an integer >= 1")
    else:
        per = nodes_per_process
    processes = 1 + -(-nodes // per)
    if processes > limit:
        raise LaunchError(
            f"--nodes-per-process {per} makes {processes} processes; allowed: at most {limit} "
            f"DDS participants on one host (use --nodes-per-process {-(-nodes // (limit - 1))})"
        )
    if transport == "auto":
        transport = "udp" if processes > SHM_PROCESS_LIMIT else "shm"
    elif transport == "shm" and processes > SHM_PROCESS_LIMIT:
        raise LaunchError(
            f"--transport shm with {processes} processes; allowed: at most {SHM_PROCESS_LIMIT} "
            "(Fast DDS shared-memory port locks time out beyond); use --transport udp or auto"
        )
    return per, transport


def fastdds_udp_profile(interfaces: list[str], peers: list[str]) -> str:
    """A Fast DDS XML profile (the default participant profile): UDPv4 only, bound to
    `interfaces`, discovery by unicast to `peers` for every participant id of a host (no
    multicast, no shared memory)."""
    whitelist = "".join(f"<address>{a}</address>" for a in interfaces)
    peer_list = "".join(f"<locator><udpv4><address>{a}</address></udpv4></locator>" for a in peers)
    own = "".join(f"<locator><udpv4><address>{a}</address></udpv4></locator>" for a in interfaces)
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- written by mstrack run: UDPv4 only, no shared memory, unicast discovery -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>mstrack_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>{whitelist}</interfaceWhiteList>
      <maxInitialPeersRange>{MAX_PARTICIPANTS_PER_HOST}</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="mstrack_udp" is_default_profile="true">
    <rtps>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports><transport_id>mstrack_udp</transport_id></userTransports>
      <builtin>
        <initialPeersList>{peer_list}</initialPeersList>
        <metatrafficUnicastLocatorList>{own}</metatrafficUnicastLocatorList>
      </builtin>
      <defaultUnicastLocatorList>{own}</defaultUnicastLocatorList>
    </rtps>
  </participant>
</profiles>
"""


def transport_environment(env: dict[str, str], transport: str, out_dir: Path) -> dict[str, str]:
    """`udp`: a Fast DDS profile (DIR/fastdds_udp.xml) with UDPv4 over loopback only, and
    ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT so that rmw_fastrtps uses it (with
    LOCALHOST it replaces the transports by shared memory + UDPv4). `shm`: rmw_fastrtps's
    LOCALHOST set-up (shared memory and UDPv4). A user's own profile file is left alone."""
    if transport == "udp" and not any(
        k in env for k in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
    ):
        profile = out_dir / FASTDDS_PROFILE_FILE
        profile.write_text(fastdds_udp_profile(["127.0.0.1"], ["127.0.0.1"]))
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile.resolve())
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
    return env


OBSERVER_LINGER_S = 0.5  # after the world ends, for its last messages to reach the observers
CLEAN_EXIT_SETTLE_S = 0.2  # for the world's line of its last step, when a sensor exits with 0
WORLD_EOF_WAIT_S = 2.0  # for the last lines of a world the fault plan killed


def launch(
    scenario: Scenario, out_dir: Path, quiet: bool = False, options: RunOptions | None = None
) -> int:
    """Run the scenario as separate processes; returns the exit code for `mstrack run`.
    With `options.bag`, DIR/bag must not exist yet (the caller checks). A run DIR already
    holds is replaced only with `options.overwrite` (else ExistingRunError, before anything).

    The launcher watches every process: a sensor process that ends before the last step,
    whatever its exit code, is reported (the world goes on without it); a world that dies
    ends the run with exit code 1 and a message.
    `options.faults` kills processes with SIGKILL, or starts them again, at given steps."""
    options = options or RunOptions()
    n = scenario.world["nodes"]
    steps = scenario.world["steps"]
    per, transport = plan_processes(n, options.nodes_per_process, options.transport)
    faults = options.faults or FaultPlan()
    check_run_dir(out_dir, options.overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_earlier_run_files(out_dir)  # a run held there: with options.overwrite
    logs = out_dir / LOGS_FOLDER
    logs.mkdir(exist_ok=True)
    params_file = out_dir / PARAMETERS_FILE
    write_parameter_file(scenario, params_file, out_dir, options)
    env = transport_environment(ros_environment(), transport, out_dir)
    group = ProcessGroup()
    say = (lambda text: None) if quiet else (lambda text: print(f"\r{text}", file=sys.stderr))

    def on_signal(signum, frame):  # noqa: ARG001
        for s in old:  # from now on a stop is under way
            signal.signal(s, while_stopping)
        raise InterruptedRunError

    def while_stopping(signum, frame):  # noqa: ARG001
        # a second Ctrl-C (or a SIGTERM) used to cut the stop short: no SIGKILL for a
        # process that hangs, no clean-up, no summary line
        print(
            f"\rmstrack run: already stopping every process (SIGKILL after {STOP_GRACE_S:g} s)",
            file=sys.stderr,
        )

    def start_sensor(first: int, count: int, attempt: int) -> subprocess.Popen:
        suffix = f".{attempt}" if attempt else ""
        name = f"sensor_{first}" if count == 1 else f"sensors_{first}-{first + count - 1}"
        path = logs / f"{name}{suffix}.log"
        log = open(path, "w")  # noqa: SIM115
        group.logs.append(log)
        proc = subprocess.Popen(
            sensor_command(first, params_file, n, count),
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        group.log_paths[proc.pid] = path
        return proc

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        _start_observers(group, options, out_dir, logs, env, quiet)
        world_log = open(logs / "world.log", "w")  # noqa: SIM115
        group.logs.append(world_log)
        group.world = subprocess.Popen(
            world_command(params_file),
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=world_log,
            text=True,
            start_new_session=True,
        )
        group.log_paths[group.world.pid] = logs / "world.log"
        for first in range(0, n, per):
            group.owners.append(first)
            group.sensors.append(start_sensor(first, min(per, n - first), 0))
        if not quiet:
            print(
                f"mstrack run: world and {len(group.sensors)} sensor processes "
                f"({per} node{'s' if per > 1 else ''} each), transport {transport}, "
                f"domain {env['ROS_DOMAIN_ID']} (to look at it from another shell: export "
                f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}), logs in {logs}",
                file=sys.stderr,
            )
        code = _watch(group, steps, quiet, faults, per, n, start_sensor, say, logs)
        if group.observers:
            time.sleep(OBSERVER_LINGER_S)
    except InterruptedRunError:
        print("\nmstrack run: interrupted, stopping all processes", file=sys.stderr)
        code = 130
    except ObserverStartError as exc:
        print(f"mstrack run: {exc}", file=sys.stderr)
        code = 1
    finally:
        for s in old:
            signal.signal(s, while_stopping)
        try:
            group.note_port_files()
            group.stop()  # every process of the run has ended after it
            unclean = group.ended_uncleanly()
            if group.killed or faults.kills or unclean:
                clean_shared_memory(group.port_files)
            for line in late_exits(group, per, n):
                print(f"mstrack run: {line}", file=sys.stderr)
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)
    return code


def exited_uncleanly(processes: list[subprocess.Popen]) -> list[subprocess.Popen]:
    """The ended processes whose exit code is not 0: they may have left Fast DDS shared
    memory behind (a sensor node whose teardown outlived TEARDOWN_LIMIT_S exits with 1
    without destroying its participant; seen in CI, README "One node by hand")."""
    return [p for p in processes if p.poll() not in (0, None)]


def late_exits(group: ProcessGroup, per: int, n: int) -> list[str]:
    """What `mstrack run` says about the processes whose end went wrong after the run had
    been followed (their run's record is complete): each sensor process not yet told of
    that exited with a code other than 0, and every process `group.stop` had to SIGKILL."""
    lines = []
    for p, proc in enumerate(group.sensors):
        rc = proc.poll()
        if p in group.reported or rc in (0, None):
            continue
        group.reported.add(p)
        if proc in group.forced:
            how = f"did not stop within {STOP_GRACE_S:g} s of SIGINT and was killed"
        else:
            how = _describe_exit(rc)
            if rc == 1:
                how += " (as a node's teardown watchdog ends it; its log has the stacks then)"
        lines.append(
            f"after the run, the sensor process of {_node_ids(group.owners[p], per, n)} "
            f"(pid {proc.pid}) {how}; shared memory cleaned; log: {group.log_paths[proc.pid]}"
        )
    if group.world_ended_late and group.world is not None:
        rc = group.world.returncode
        how = _describe_exit(rc) + (" (as its teardown watchdog ends it)" if rc == 1 else "")
        lines.append(
            f"after writing its complete record, the world process (pid {group.world.pid}) "
            f"{how}; shared memory cleaned; log: {group.log_paths[group.world.pid]}"
        )
    others = [("world", group.world)] if group.world else []
    others += [
        (f"observer (pid {o.pid})", o) for o in group.observers if o.pid not in group.observers_told
    ]
    for name, proc in others:
        if proc in group.forced:
            lines.append(
                f"after the run, the {name} did not stop within {STOP_GRACE_S:g} s of SIGINT "
                "and was killed; shared memory cleaned"
            )
        elif proc is not group.world and proc.poll() not in (0, None):
            lines.append(
                f"after the run, the {name} {_describe_exit(proc.returncode)}; shared memory "
                f"cleaned; log: {group.log_paths[proc.pid]}"
            )
    return lines


def run_recorded(out_dir: Path) -> bool:
    """The world wrote this run's complete record (`mstrack run --overwrite` removes an old
    summary.json before it starts the world; without it there is none)."""
    try:
        return json.loads((out_dir / "summary.json").read_text()).get("complete") is True
    except (OSError, ValueError, AttributeError):
        return False


def _process_nodes(first: int, per: int, n: int) -> range:
    """Node ids of the sensor process whose first node is `first`."""
    return range(first, min(first + per, n))


def _node_ids(first: int, per: int, n: int) -> str:
    """`node 3`, or `nodes 2-3`: the ids of the sensor process whose first node is `first`."""
    last = _process_nodes(first, per, n)[-1]
    return f"node {first}" if last == first else f"nodes {first}-{last}"


def _start_observers(
    group: ProcessGroup,
    options: RunOptions,
    out_dir: Path,
    logs: Path,
    env: dict[str, str],
    quiet: bool,
) -> None:
    commands = []
    if options.bag:
        commands.append(("recorder", recorder_command(out_dir / "bag")))
    if options.foxglove_port is not None:
        commands.append(("foxglove", foxglove_command(options.foxglove_port)))
    for name, command in commands:
        log = open(logs / f"{name}.log", "w")  # noqa: SIM115
        group.logs.append(log)
        observer = subprocess.Popen(
            command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        group.observers.append(observer)
        group.log_paths[observer.pid] = logs / f"{name}.log"
    if options.foxglove_port is not None:
        bridge = group.observers[-1]
        try:
            address = _bridge_address(bridge, logs / "foxglove.log")
        except ObserverStartError:
            group.observers_told.add(bridge.pid)
            raise
        if not quiet:
            print(
                f"mstrack run: Foxglove server on {address} (log {logs / 'foxglove.log'})",
                file=sys.stderr,
            )


def _check_observers(group: ProcessGroup, step: int) -> None:
    """Tell of an observer process that has ended: before the first step (the world waits
    for its subscriptions until startup_timeout_s) as ObserverStartError, which ends the
    launch; later once, as the run goes on without it."""
    for observer in group.observers:
        if observer.poll() is None or observer.pid in group.observers_told:
            continue
        group.observers_told.add(observer.pid)
        log = group.log_paths[observer.pid]
        what = f"the {log.stem} process (pid {observer.pid}) {_describe_exit(observer.returncode)}"
        if step == 0:
            raise ObserverStartError(
                f"{what} before the first step; the run is stopped (log: {log})"
            )
        print(
            f"\rmstrack run: {what} at step {step}; the run goes on (log: {log})", file=sys.stderr
        )


def _bridge_address(bridge: subprocess.Popen, log: Path) -> str:
    """The ws:// address the Foxglove bridge serves, once its log says it listens;
    ObserverStartError if it ends before, or has not listened within BRIDGE_START_TIMEOUT_S."""
    deadline = time.monotonic() + BRIDGE_START_TIMEOUT_S
    while True:
        said = log.read_text(errors="replace").splitlines() if log.exists() else []
        for line in said:
            if line.startswith("foxglove ws://"):
                return line.split()[1]
        if bridge.poll() is not None:
            last = f": {said[-1].strip()}" if said else ""
            raise ObserverStartError(
                f"the Foxglove bridge (pid {bridge.pid}) {_describe_exit(bridge.returncode)} "
                f"before it listened{last}; no other process was started (log: {log})"
            )
        if time.monotonic() > deadline:
            raise ObserverStartError(
                f"the Foxglove bridge (pid {bridge.pid}) did not listen within "
                f"{BRIDGE_START_TIMEOUT_S:g} s; no other process was started (log: {log})"
            )
        time.sleep(0.05)


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


def _watch(group, steps, quiet, faults, per, n, start_sensor, say, logs) -> int:
    """Follow the world's progress, carry out the fault plan, report every process that
    ends before the run does."""
    assert group.world is not None and group.world.stdout is not None
    lines: queue.Queue[str | None] = queue.Queue()

    def reader() -> None:
        for line in group.world.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=reader, daemon=True).start()
    step, start, eof = 0, None, False
    done_kills: set[int] = set()
    done_rejoins: set[int] = set()
    reported = group.reported
    attempts: dict[int, int] = {}

    def take_lines(timeout_s: float) -> None:
        """Every line the world has printed so far, waiting up to `timeout_s` for one."""
        nonlocal step, start, eof
        try:
            line = lines.get(timeout=timeout_s) if timeout_s > 0 else lines.get_nowait()
            while True:
                parts = [] if line is None else line.split()
                eof = eof or line is None
                if len(parts) == 3 and parts[0] == "progress":
                    step = int(parts[1])
                    if not quiet:
                        start = start if start is not None else time.monotonic()
                        _show_progress(step, steps, start)
                line = lines.get_nowait()
        except queue.Empty:
            pass

    def planned(at: int) -> str:
        return "" if step == at else f" (planned for step {at})"

    while True:
        take_lines(0.1)
        _check_observers(group, step)
        for at in sorted(k for k in faults.kills if k <= step and k not in done_kills):
            done_kills.add(at)
            for i in faults.kills[at]:
                if i < 0:
                    _kill(group, group.world)
                    # told once the lines it printed before the signal landed are read, with
                    # the step it died in: the step seen before the kill was told, and the
                    # world's end one or more steps later ("at step 10", then "at step 13")
                    end = time.monotonic() + WORLD_EOF_WAIT_S
                    while not eof and time.monotonic() < end:
                        take_lines(0.1)
                    say(f"mstrack run: killed the world (SIGKILL) at step {step}{planned(at)}")
                    continue
                p = i // per
                if group.sensors[p].poll() is None:
                    _kill(group, group.sensors[p])
                    ids = _node_ids(group.owners[p], per, n)
                    say(
                        f"mstrack run: killed the sensor process of {ids} (SIGKILL) at step "
                        f"{step}{planned(at)}"
                    )
                    reported.add(p)
                    group.tell_world_absent(_process_nodes(group.owners[p], per, n))
        for at in sorted(k for k in faults.rejoins if k <= step and k not in done_rejoins):
            done_rejoins.add(at)
            for i in faults.rejoins[at]:
                p = i // per
                ids = _node_ids(group.owners[p], per, n)
                if group.sensors[p].poll() is not None:
                    attempts[p] = attempts.get(p, 0) + 1
                    first = group.owners[p]
                    say(f"mstrack run: starting the process of {ids} again at step {step}")
                    group.replaced.append(group.sensors[p])
                    group.sensors[p] = start_sensor(first, min(per, n - first), attempts[p])
                    group.tell_world_rejoin(_process_nodes(first, per, n))
                    reported.discard(p)
                else:  # the plan did not do what it says: told even with --quiet
                    print(
                        f"\rmstrack run: --rejoin {i}@{at}: the process of {ids} is running "
                        f"at step {step}; nothing to start again",
                        file=sys.stderr,
                    )
        for p, proc in enumerate(group.sensors):
            rc = proc.poll()
            if rc is None or p in reported:
                continue
            if rc == 0 and step < steps:
                # a clean exit is the normal end once the last step is done: give the
                # world's line of that step the time to arrive before telling of it
                time.sleep(CLEAN_EXIT_SETTLE_S)
                take_lines(0)
            if rc == 0 and step >= steps:
                continue
            reported.add(p)
            first = group.owners[p]
            group.tell_world_absent(_process_nodes(first, per, n))
            if step:
                then = f"at step {step}; the world goes on without it"
            else:
                then = (
                    "before the first step; the world is told to start without it (one "
                    "that has started already waits for it one deadline)"
                )
            ids = _node_ids(first, per, n)
            print(
                f"\rmstrack run: the sensor process of {ids} (pid {proc.pid}) "
                f"{_describe_exit(rc)} {then} (log: {group.log_paths[proc.pid]})",
                file=sys.stderr,
            )
        world_rc = group.world.poll()
        if world_rc is not None and (eof or world_rc != 0):
            if not quiet:
                print(file=sys.stderr)
            if world_rc != 0 and run_recorded(logs.parent):
                group.world_ended_late = True  # told after the run, by late_exits
            elif world_rc != 0:
                print(
                    f"mstrack run: the world process (pid {group.world.pid}) "
                    f"{_describe_exit(world_rc)} at step {step} of {steps}; the sensor nodes "
                    f"hold still without it and are stopped; see {logs / 'world.log'}",
                    file=sys.stderr,
                )
                return 1
            _wait_sensors(group, timeout_s=5.0)
            return 0
        if eof and world_rc is None:
            try:
                group.world.wait(timeout=0.1)
            except subprocess.TimeoutExpired:
                pass
        if all(p.poll() is not None for p in group.sensors) and world_rc is None and step == 0:
            print(
                f"\nmstrack run: every sensor process ended before the run started; see {logs}",
                file=sys.stderr,
            )
            return 1


def _kill(group: ProcessGroup, proc: subprocess.Popen) -> None:
    """SIGKILL `proc` for the fault plan: stopped (SIGSTOP) first, so that it is killed in the
    step it is in while the shared memory it maps is noted for the clean-up."""
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGSTOP)
    group.note_port_files()
    proc.kill()
    proc.wait()


def _show_progress(k: int, steps: int, start: float) -> None:
    """A live bar on a terminal, a line every 10 % otherwise."""
    rate = (k - 1) / max(time.monotonic() - start, 1e-9)
    if sys.stderr.isatty():
        bar = "#" * int(30 * k / max(steps, 1))
        print(f"\r[{bar:<30}] step {k}/{steps}  {rate:6.1f} steps/s", end="", file=sys.stderr)
    elif k == steps or k % max(1, steps // 10) == 0:
        print(f"step {k}/{steps}  {rate:6.1f} steps/s", file=sys.stderr)


def _wait_sensors(group: ProcessGroup, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for p in group.sensors:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            return
