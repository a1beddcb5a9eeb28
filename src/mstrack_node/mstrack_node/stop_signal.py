"""SIGINT and SIGTERM as a stop request that the processes' spin loops check.

rclpy's own signal handlers shut the context down from a separate thread. That shutdown can
land between a context check and the next spin, graph query or `shutdown()` in the main
thread, and the process then ends with an exception (exit code 1) instead of closing its
bag cleanly. The processes (sensor and world nodes, recorder, Foxglove bridge,
introspection) therefore run inside `rclpy_stopped_by_signals`: rclpy without those
handlers, these instead, and rclpy shut down only by the main thread.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.signals import SignalHandlerOptions

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# longest teardown (nodes destroyed, rclpy shut down, interpreter exit) once the process
# stops; past it the process prints every thread's stack to stderr and exits with code 1
# rather than hang (one CI run saw a group of sensor nodes in a network namespace not exit
# within 30 s of the end of its run; Fast DDS 2.14 can deadlock at teardown, README "One node
# by hand"); the sensor and world nodes, the recorder and the introspection tools use it, and
# mstrack run waits longer than this before it SIGKILLs a process (launcher.STOP_GRACE_S)
TEARDOWN_LIMIT_S = 15.0


class RosArgumentsError(ValueError):
    """The ROS arguments (`--ros-args ...`) cannot be read: rcl refused them."""


def ros_arguments_problem(rcl_message: str) -> str:
    """rcl's message on arguments it refused, without its source locations, and what it takes."""
    what = re.sub(r",? at /\S+:\d+", "", rcl_message).replace("failed to initialize rcl: ", "")
    return (
        f"cannot read the ROS arguments: {' '.join(what.split())}; allowed: --ros-args with "
        "-p NAME:=VALUE (a YAML value) and --params-file FILE (a readable YAML parameter file)"
    )


class StopRequest:
    """While entered, SIGINT/SIGTERM set `requested`; with `interrupt` set they also raise
    KeyboardInterrupt, to leave a blocking wait (turn it off around work that must not be
    cut, like writing a bag)."""

    def __init__(self, interrupt: bool = True) -> None:
        self.requested = False
        self.interrupt = interrupt
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopRequest:
        self._previous = {s: signal.signal(s, self._on_signal) for s in STOP_SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True
        if self.interrupt:
            raise KeyboardInterrupt

    def running(self) -> bool:
        """Neither a stop signal nor an rclpy shutdown so far."""
        return not self.requested and rclpy.ok()


def add_stop_with_parent_argument(parser: argparse.ArgumentParser) -> None:
    """`--stop-with-parent [PID]` (hidden; mstrack run's): end once process PID, by default
    this one's parent, has ended. `followed_parent` turns the value into that pid."""
    parser.add_argument(
        "--stop-with-parent", nargs="?", type=int, const=0, default=None, help=argparse.SUPPRESS
    )


def followed_parent(stop_with_parent: int | None) -> int | None:
    """The pid `--stop-with-parent [PID]` names: PID, without one this process's parent,
    None without the option. mstrack run passes its own pid: killed while the process was
    still importing, it left it an orphan whose parent (init) never ends, so os.getppid()
    taken then named a parent that is alive for ever."""
    if stop_with_parent is None:
        return None
    return stop_with_parent or os.getppid()


def parent_alive(parent_pid: int | None) -> bool:
    """False once the process whose pid was `parent_pid` (this one's parent when it started)
    is no longer this process's parent: it has ended (the orphan is re-parented). Always
    True for None."""
    return parent_pid is None or os.getppid() == parent_pid


@contextmanager
def rclpy_stopped_by_signals(
    args: list[str] | None = None, interrupt: bool = True
) -> Iterator[StopRequest]:
    """rclpy initialised (with the command line `args`) without its signal handlers,
    SIGINT/SIGTERM a StopRequest while inside, and rclpy shut down at the end by this, the
    main, thread."""
    with StopRequest(interrupt) as stop:
        if not rclpy.ok():
            try:
                rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
            except RCLError as exc:
                raise RosArgumentsError(ros_arguments_problem(str(exc))) from None
        try:
            yield stop
        finally:
            if rclpy.ok():
                rclpy.shutdown()


def run_stopped_by_signals(
    prog: str,
    args: list[str] | None,
    serve: Callable[[StopRequest], int],
    interrupt: bool = True,
) -> int:
    """The exit code of `serve` run inside `rclpy_stopped_by_signals(args, interrupt)`, or
    2 with `prog: <what is wrong>` on stderr if rcl refuses the ROS arguments."""
    try:
        with rclpy_stopped_by_signals(args, interrupt) as stop:
            return serve(stop)
    except RosArgumentsError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
