"""A Ctrl-C while a program is still starting (importing numpy, scipy and rclpy takes a
second, several on a busy machine, before its own signal handling is in place) ends it with
one line on stderr and a chosen exit code, instead of a traceback through the imports.

Kept free of heavy imports itself, so that it is in place before they begin."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager

_open_guards = 0  # guards whose block is running: a program's modules import each other's


@contextmanager
def quiet_interrupt_while_starting(program: str, code: int) -> Iterator[None]:
    """Turn a KeyboardInterrupt inside the block into `program: interrupted while starting`
    and SystemExit(code). Only the outermost guard does: the world node imports the sensor
    node's module, whose own guard would otherwise name the wrong program."""
    global _open_guards
    _open_guards += 1
    try:
        yield
    except KeyboardInterrupt:
        if _open_guards > 1:
            raise
        print(f"{program}: interrupted while starting", file=sys.stderr)
        raise SystemExit(code) from None
    finally:
        _open_guards -= 1
