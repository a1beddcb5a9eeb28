"""StopRequest: SIGINT/SIGTERM become a flag (and optionally KeyboardInterrupt), and the
previous handlers come back afterwards."""

import os
import signal
import time

import pytest

from mstrack_node.stop_signal import STOP_SIGNALS, StopRequest


def _deliver(sig: int) -> None:
    os.kill(os.getpid(), sig)
    time.sleep(0.05)  # the Python-level handler runs at the next bytecode boundary


@pytest.mark.parametrize("sig", STOP_SIGNALS)
def test_signal_without_interrupt_only_sets_the_flag(sig):
    with StopRequest(interrupt=False) as stop:
        assert not stop.requested
        _deliver(sig)
        assert stop.requested
        assert not stop.running()


@pytest.mark.parametrize("sig", STOP_SIGNALS)
def test_signal_with_interrupt_raises_keyboard_interrupt(sig):
    with StopRequest(interrupt=True) as stop:
        with pytest.raises(KeyboardInterrupt):
            _deliver(sig)
        assert stop.requested


def test_previous_handlers_are_restored():
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    with StopRequest() as stop:
        assert all(signal.getsignal(s) == stop._on_signal for s in STOP_SIGNALS)
    assert {s: signal.getsignal(s) for s in STOP_SIGNALS} == before
