"""Serve a running system live over the Foxglove WebSocket protocol (foxglove-sdk), so that
Foxglove or Lichtblick shows it without a ROS install.

A node follows every non-hidden topic with serialized subscriptions and forwards each
message unchanged: channels use message encoding `cdr` and `ros2msg` schemas (the type's
definition with its dependencies), which Foxglove decodes natively. Bound to 127.0.0.1.

As a process: `python -m mstrack_world.foxglove_bridge [--port 8765]`; it prints
`foxglove ws://127.0.0.1:PORT` on stdout once the server listens.
"""

from __future__ import annotations

from mstrack_node.start_interrupt import quiet_interrupt_while_starting

with quiet_interrupt_while_starting("foxglove_bridge", 0):
    import argparse
    import sys
    import time

    import foxglove
    from rclpy.executors import ExternalShutdownException

    from mstrack_node.sensor_node import make_executor
    from mstrack_node.stop_signal import (
        add_stop_with_parent_argument,
        followed_parent,
        parent_alive,
        rclpy_stopped_by_signals,
    )
    from mstrack_world.bag import message_definition
    from mstrack_world.graph import RawTopicFollower
    from mstrack_world.launcher import FOXGLOVE_HOST as HOST

DEFAULT_PORT = 8765


class FoxgloveBridge(RawTopicFollower):
    """Forwards every followed topic to a Foxglove WebSocket server."""

    def __init__(self, name: str = "mstrack_foxglove_bridge") -> None:
        self.channels: dict[str, foxglove.Channel] = {}
        super().__init__(name, None)

    def accept_topic(self, name: str, msgtype: str, publishers: list) -> None:
        schema = foxglove.Schema(
            name=msgtype, encoding="ros2msg", data=message_definition(msgtype).encode()
        )
        self.channels[name] = foxglove.Channel(name, schema=schema, message_encoding="cdr")

    def on_message(self, topic: str, data: bytes) -> None:
        self.channels[topic].log(bytes(data), log_time=time.time_ns())


def serve(port: int = DEFAULT_PORT, parent_pid: int | None = None) -> int:
    """Serve until SIGINT/SIGTERM, with `parent_pid` also until that process ends (mstrack
    run killed); returns an exit code."""
    try:
        server = foxglove.start_server(name="mstrack", host=HOST, port=port)
    except Exception as exc:  # the SDK raises its own error types for bind failures
        print(f"foxglove bridge: error: cannot listen on {HOST}:{port}: {exc}", file=sys.stderr)
        return 2
    print(f"foxglove ws://{HOST}:{server.port}", flush=True)
    with rclpy_stopped_by_signals(interrupt=False) as stop:
        executor = make_executor()
        node = FoxgloveBridge()
        executor.add_node(node)
        try:
            while stop.running() and parent_alive(parent_pid):
                executor.spin_once(timeout_sec=0.2)
        except ExternalShutdownException:
            pass
        finally:
            node.destroy_node()
            server.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the bridge process."""
    p = argparse.ArgumentParser(prog="mstrack_world.foxglove_bridge")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port (0: any free one)")
    add_stop_with_parent_argument(p)
    args = p.parse_args(argv)
    return serve(args.port, followed_parent(args.stop_with_parent))


if __name__ == "__main__":
    sys.exit(main())
