"""StopRequest: SIGINT/SIGTERM become a flag (and optionally KeyboardInterrupt), and the
previous handlers come back afterwards."""

import os
import signal
import time

import pytest

from mstrack_node.stop_signal import STOP_SIGNALS, StopRequest, followed_parent, parent_alive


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


class _ConversionFailure:
    """An executor whose slice fails as rclpy 7.1.6's EventsExecutor does when a signal
    lands while it converts an event."""

    def spin_until_future_complete(self, future, timeout_sec=None):
        raise RuntimeError("Unable to convert call argument '0' to Python object")


@pytest.fixture
def live_context():
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    yield context
    rclpy.shutdown(context=context)


def test_a_stop_signal_hidden_in_a_conversion_error_still_stops_the_spin(live_context):
    from rclpy.task import Future

    from mstrack_node.sensor_node import spin_until

    with StopRequest(interrupt=False) as stop:
        stop.requested = True  # the signal arrived; pybind11 turned its interrupt into the error
        with pytest.raises(KeyboardInterrupt):
            spin_until(_ConversionFailure(), Future(), context=live_context, stop=stop)


def test_a_conversion_error_without_a_stop_signal_is_an_error(live_context):
    from rclpy.task import Future

    from mstrack_node.sensor_node import spin_until

    with StopRequest(interrupt=False) as stop:
        with pytest.raises(RuntimeError, match="Unable to convert"):
            spin_until(_ConversionFailure(), Future(), context=live_context, stop=stop)
        with pytest.raises(RuntimeError, match="Unable to convert"):
            spin_until(_ConversionFailure(), Future(), context=live_context)


def test_refused_ros_arguments_are_named_without_rcl_source_locations():
    from mstrack_node.stop_signal import ros_arguments_problem

    rcl = (
        "failed to initialize rcl: Couldn't parse params file: '--params-file x.yaml'. Error: "
        "Error opening YAML file, at /project/src/parser.c:271, at /project/src/rcl/arguments.c:415"
    )
    text = ros_arguments_problem(rcl)
    assert text.startswith(
        "cannot read the ROS arguments: Couldn't parse params file: '--params-file x.yaml'. "
        "Error: Error opening YAML file; allowed: --ros-args"
    ), text
    assert "/project" not in text


def test_the_launcher_names_itself_as_the_parent_its_processes_end_with(tmp_path):
    """mstrack run passes its own pid with --stop-with-parent: a recorder, bridge or sensor
    process that took os.getppid() once it had imported found init there if the launcher
    had been killed in between, and never ended (seen: a recorder left recording for ever)."""
    from mstrack_world.launcher import foxglove_command, recorder_command, sensor_command

    for command in (
        recorder_command(tmp_path / "bag"),
        foxglove_command(0),
        sensor_command(0, tmp_path / "params.yaml", 4),
    ):
        at = command.index("--stop-with-parent")
        assert command[at + 1] == str(os.getpid()), command
    assert followed_parent(12345) == 12345  # the pid given
    assert followed_parent(0) == os.getppid()  # the flag alone: this process's parent
    assert followed_parent(None) is None
    assert not parent_alive(12345) and parent_alive(os.getppid()) and parent_alive(None)
