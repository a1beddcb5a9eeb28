"""A Ctrl-C (or a SIGTERM) while a program is still starting (importing numpy, scipy and
rclpy takes a second, several on a busy machine, before its own signal handling is in
place) ends it with one line on stderr and a chosen exit code, instead of a traceback
through the imports (or, for SIGTERM, death by the signal).

Kept free of heavy imports itself, so that it is in place before they begin."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

_open_guards = 0  # guards whose block is running: a program's modules import each other's
_interrupted = False  # a SIGINT or SIGTERM came while the outermost guard's block ran
STARTING_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _on_stop_signal(signum: int, frame: FrameType | None) -> None:
    """Python's own SIGINT behaviour (KeyboardInterrupt), for SIGTERM too, remembered:
    compiled import code can turn the KeyboardInterrupt into another error (numpy's C
    extension, interrupted while it imports datetime: ImportError "PyCapsule_Import could
    not import module")."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def _terminate_as_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


@contextmanager
def started_program() -> Iterator[None]:
    """The block of a program that has started (mstrack's commands, after its own imports):
    a SIGTERM raises KeyboardInterrupt as a Ctrl-C does, until a command's own signal
    handling takes it over, and the guards of modules it imports late (the recorder's, the
    sensor node's) leave a stop signal to the program instead of naming themselves."""
    global _open_guards
    _open_guards += 1
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    try:
        yield
    finally:
        _open_guards -= 1
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


@contextmanager
def quiet_interrupt_while_starting(program: str, code: int) -> Iterator[None]:
    """Turn a KeyboardInterrupt inside the block (a SIGINT, or a SIGTERM: Python's default
    let it kill the program), or any error after one of them came in it, into `program:
    interrupted while starting` and SystemExit(code). Only the outermost guard does: the
    world node imports the sensor node's module, whose own guard would otherwise name the
    wrong program."""
    global _open_guards, _interrupted
    _open_guards += 1
    outermost = _open_guards == 1
    previous = {}
    if outermost and threading.current_thread() is threading.main_thread():
        previous = {s: signal.signal(s, _on_stop_signal) for s in STARTING_STOP_SIGNALS}
    try:
        yield
    except Exception as exc:
        if not (outermost and _interrupted):
            raise
        print(f"{program}: interrupted while starting", file=sys.stderr)
        raise SystemExit(code) from exc
    except KeyboardInterrupt:
        if not outermost:
            raise
        print(f"{program}: interrupted while starting", file=sys.stderr)
        raise SystemExit(code) from None
    finally:
        _open_guards -= 1
        if outermost:
            _interrupted = False
            for s, handler in previous.items():
                signal.signal(s, handler)
