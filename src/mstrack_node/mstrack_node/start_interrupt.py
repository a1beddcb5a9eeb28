"""A Ctrl-C while a program is still starting (importing numpy, scipy and rclpy takes a
second, several on a busy machine, before its own signal handling is in place) ends it with
one line on stderr and a chosen exit code, instead of a traceback through the imports.

Kept free of heavy imports itself, so that it is in place before they begin."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

_open_guards = 0  # guards whose block is running: a program's modules import each other's
_interrupted = False  # a SIGINT came while the outermost guard's block ran


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    """Python's own SIGINT behaviour (KeyboardInterrupt), remembered: compiled import code
    can turn the KeyboardInterrupt into another error (numpy's C extension, interrupted
    while it imports datetime: ImportError "PyCapsule_Import could not import module")."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


@contextmanager
def quiet_interrupt_while_starting(program: str, code: int) -> Iterator[None]:
    """Turn a KeyboardInterrupt inside the block, or any error after a SIGINT came in it,
    into `program: interrupted while starting` and SystemExit(code). Only the outermost
    guard does: the world node imports the sensor node's module, whose own guard would
    otherwise name the wrong program."""
    global _open_guards, _interrupted
    _open_guards += 1
    outermost = _open_guards == 1
    previous = None
    if outermost and threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, _on_sigint)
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
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
