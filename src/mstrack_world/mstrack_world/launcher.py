"""`mstrack run`: the world and one OS process per sensor node, started, watched and stopped.

The launcher writes the resolved scenario as a ROS 2 parameter file, starts the processes
with the same environment (domain id, localhost discovery), shows the world's progress,
and stops everything cleanly at the end, on Ctrl-C or on SIGTERM.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import yaml

from mstrack_msgs_py import wire
from mstrack_world.scenario import Scenario

STOP_GRACE_S = 10.0


def ros_environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment every process of a run gets: localhost discovery and one domain id."""
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@dataclass(frozen=True)
class RunOptions:
    """What `mstrack run` adds to a scenario: recording, viewer topics, a Foxglove server."""

    bag: bool = False
    visualization: bool = True
    foxglove_port: int | None = None  # None: no Foxglove server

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
    for section in doc.values():  # rcl's YAML parser rejects empty sequences
        params = section["ros__parameters"]
        for key in [k for k, v in params.items() if v == []]:
            del params[key]
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


def sensor_command(node_id: int, params_file: Path) -> list[str]:
    """Command line of sensor process `node_id` (as `ros2 run mstrack_node sensor_node`)."""
    return [
        sys.executable,
        "-m",
        "mstrack_node.sensor_node",
        "--ros-args",
        "-r",
        f"__node:={wire.sensor_node_name(node_id)}",
        "--params-file",
        str(params_file),
        "-p",
        f"node_id:={node_id}",
    ]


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
    return [sys.executable, "-m", "mstrack_world.recorder", "--all", "-o", str(bag_dir)]


def foxglove_command(port: int) -> list[str]:
    """Command line of the Foxglove bridge process of `mstrack run --foxglove`."""
    return [sys.executable, "-m", "mstrack_world.foxglove_bridge", "--port", str(port)]


@dataclass
class ProcessGroup:
    """The processes of one run. Observers (recorder, Foxglove bridge) start first and stop
    last, so that they see every message of the run."""

    world: subprocess.Popen | None = None
    sensors: list[subprocess.Popen] = field(default_factory=list)
    observers: list[subprocess.Popen] = field(default_factory=list)
    logs: list[IO] = field(default_factory=list)
    killed: bool = False

    def all(self) -> list[subprocess.Popen]:
        return ([self.world] if self.world else []) + self.sensors

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """SIGINT to every live process, SIGKILL to any still alive after `grace_s`;
        the observers after the others."""
        for group in (self.all(), self.observers):
            self._stop(group, grace_s)
        for f in self.logs:
            f.close()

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
                self.killed = True


def clean_shared_memory() -> None:
    """Remove Fast DDS shared-memory segments left by killed processes."""
    tool = Path(sys.executable).parent / "fastdds"
    if tool.exists():
        subprocess.run([str(tool), "shm", "clean"], capture_output=True, timeout=60, check=False)


class InterruptedRunError(Exception):
    pass


OBSERVER_LINGER_S = 0.5  # after the world ends, for its last messages to reach the observers


def launch(
    scenario: Scenario, out_dir: Path, quiet: bool = False, options: RunOptions | None = None
) -> int:
    """Run the scenario as separate processes; returns the exit code for `mstrack run`.
    With `options.bag`, DIR/bag must not exist yet (the caller checks)."""
    options = options or RunOptions()
    out_dir.mkdir(parents=True, exist_ok=True)
    logs = out_dir / "logs"
    logs.mkdir(exist_ok=True)
    for stale in ("summary.json", "run.npz"):
        (out_dir / stale).unlink(missing_ok=True)
    params_file = out_dir / "params.yaml"
    write_parameter_file(scenario, params_file, out_dir, options)
    env = ros_environment()
    n = scenario.world["nodes"]
    steps = scenario.world["steps"]
    group = ProcessGroup()

    def on_signal(signum, frame):  # noqa: ARG001
        raise InterruptedRunError

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        _start_observers(group, options, out_dir, logs, env, quiet)
        world_log = open(logs / "world.log", "w")  # noqa: SIM115
        group.logs.append(world_log)
        group.world = subprocess.Popen(
            world_command(params_file),
            env=env,
            stdout=subprocess.PIPE,
            stderr=world_log,
            text=True,
            start_new_session=True,
        )
        for i in range(n):
            log = open(logs / f"sensor_{i}.log", "w")  # noqa: SIM115
            group.logs.append(log)
            group.sensors.append(
                subprocess.Popen(
                    sensor_command(i, params_file),
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
            )
        if not quiet:
            print(
                f"mstrack run: world and {n} sensor processes, "
                f"domain {env['ROS_DOMAIN_ID']}, logs in {logs}",
                file=sys.stderr,
            )
        _follow_progress(group.world, steps, quiet)
        world_code = group.world.wait()
        if world_code != 0:
            print(
                f"mstrack run: the world process exited with code {world_code}; "
                f"see {logs / 'world.log'}",
                file=sys.stderr,
            )
            code = 1
        _wait_sensors(group, timeout_s=5.0)
        if group.observers:
            time.sleep(OBSERVER_LINGER_S)
    except InterruptedRunError:
        print("\nmstrack run: interrupted, stopping all processes", file=sys.stderr)
        code = 130
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        group.stop()
        if group.killed:
            clean_shared_memory()
    dead = [i for i, p in enumerate(group.sensors) if p.returncode not in (0, -signal.SIGINT, None)]
    if dead and not quiet:
        print(
            f"mstrack run: sensor processes {dead} ended abnormally; see their logs",
            file=sys.stderr,
        )
    return code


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
        group.observers.append(
            subprocess.Popen(
                command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        )
    if options.foxglove_port is not None and not quiet:
        print(
            f"mstrack run: Foxglove server on ws://127.0.0.1:{options.foxglove_port} "
            f"(log {logs / 'foxglove.log'})",
            file=sys.stderr,
        )


def _follow_progress(world: subprocess.Popen, steps: int, quiet: bool) -> None:
    """Show the world's 'progress k K' lines: a live bar on a terminal, every 10 % otherwise."""
    assert world.stdout is not None
    tty = sys.stderr.isatty()
    start = None
    for line in world.stdout:
        parts = line.split()
        if len(parts) != 3 or parts[0] != "progress" or quiet:
            continue
        k = int(parts[1])
        start = start if start is not None else time.monotonic()
        rate = (k - 1) / max(time.monotonic() - start, 1e-9)
        if tty:
            bar = "#" * int(30 * k / max(steps, 1))
            print(f"\r[{bar:<30}] step {k}/{steps}  {rate:6.1f} steps/s", end="", file=sys.stderr)
        elif k == steps or k % max(1, steps // 10) == 0:
            print(f"step {k}/{steps}  {rate:6.1f} steps/s", file=sys.stderr)
    if tty and not quiet:
        print(file=sys.stderr)


def _wait_sensors(group: ProcessGroup, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for p in group.sensors:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            return
