"""An argparse action for number options: finite and within a range, or exit 2 naming the
option (used by the command-line tools and the recorder, which runs as its own process)."""

from __future__ import annotations

import argparse
import math
from typing import Any


class InRange(argparse.Action):
    """A number option (type int or float) stored if finite and in [low, high] (low excluded
    with `above`); otherwise an argparse error (exit 2) naming the option and the range."""

    def __init__(
        self,
        option_strings: list[str],
        dest: str,
        low: float = 0,
        high: float | None = None,
        above: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(option_strings, dest, **kwargs)
        self.low, self.high, self.above = low, high, above

    def allowed(self, finite: bool = True) -> str:
        """The allowed values in words, e.g. 'a number >= 0'."""
        kind = "an integer" if self.type is int else "a number" if finite else "a finite number"
        if self.high is not None:
            lo, hi = (str(v) if isinstance(v, int) else f"{v:g}" for v in (self.low, self.high))
            return f"{kind} in {'(' if self.above else '['}{lo}, {hi}]"
        return f"{kind} {'>' if self.above else '>='} {self.low}"

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        value: Any,
        option_string: str | None = None,
    ) -> None:
        finite = isinstance(value, int) or math.isfinite(value)  # an int may exceed floats
        above_low = value > self.low if self.above else value >= self.low
        if not (finite and above_low and (self.high is None or value <= self.high)):
            parser.error(f"{option_string} {value}: allowed: {self.allowed(finite)}")
        setattr(namespace, self.dest, value)
