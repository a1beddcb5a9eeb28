"""`ros2 topic/node`-style introspection in pip land, on rclpy's graph API: `topics`,
`nodes`, `echo`, `hz`. Each runs one short-lived node in the same environment as
`mstrack run` (localhost discovery and the run's domain id)."""

from __future__ import annotations

import array
import faulthandler
import math
import os
import sys
import time
from collections import deque
from contextlib import ExitStack
from typing import Any

import numpy as np
import yaml
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from mstrack_node.sensor_node import TEARDOWN_LIMIT_S, make_executor
from mstrack_node.stop_signal import rclpy_stopped_by_signals
from mstrack_world.cli_tools import GRAPH_SETTLE_S
from mstrack_world.graph import (
    DISCOVERY_PERIOD_S,
    DISCOVERY_TIMEOUT_S,
    GraphError,
    message_class,
    subscription_qos,
    wait_for_topics,
)

EXIT_BAD_INPUT = 2
# rmw_fastrtps's name of an endpoint whose node's graph message has not arrived yet
UNKNOWN_NODE_NAME = "_NODE_NAME_UNKNOWN_"


def message_to_plain(msg: Any) -> Any:
    """A ROS message as plain dicts, lists and numbers (field order kept)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {
            name: message_to_plain(getattr(msg, name)) for name in msg.get_fields_and_field_types()
        }
    if isinstance(msg, (list, tuple, array.array)):
        return [message_to_plain(v) for v in msg]
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, bytes):
        return list(msg)
    if isinstance(msg, np.generic):
        return msg.item()
    return msg


def message_to_yaml(msg: Any) -> str:
    """A ROS message as YAML, in the manner of `ros2 topic echo`."""
    return yaml.safe_dump(message_to_plain(msg), sort_keys=False, default_flow_style=False)


class ToolSession:
    """For a command-line tool (these, and `mstrack bag play`): rclpy initialised, one node
    on an executor, Ctrl-C/SIGTERM as a stop request; closed on exit."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._rclpy = ExitStack()

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while self.stop.running() and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.1, max(0.0, end - time.monotonic())))

    def __enter__(self) -> ToolSession:
        self.stop = self._rclpy.enter_context(rclpy_stopped_by_signals())
        self.executor = make_executor()
        self.node = Node(self.name, start_parameter_services=False)
        self.executor.add_node(self.node)
        return self

    def __exit__(self, *exc: object) -> None:
        # a teardown caught in Fast DDS's deadlock (README "One node by hand") ends the
        # process with code 1 and the stacks after TEARDOWN_LIMIT_S instead of hanging
        faulthandler.dump_traceback_later(TEARDOWN_LIMIT_S, exit=True)
        try:
            self.node.destroy_node()
            self._rclpy.close()
        finally:
            faulthandler.cancel_dump_traceback_later()


def topics(wait_s: float = GRAPH_SETTLE_S, show_types: bool = True) -> int:
    """Print every topic with its type and publisher/subscriber counts."""
    with ToolSession("mstrack_topics") as s:
        s.spin_for(wait_s)
        names = s.node.get_topic_names_and_types()
        width = max((len(n) for n, _ in names), default=0)
        for name, types in names:
            pubs, subs = s.node.count_publishers(name), s.node.count_subscribers(name)
            kind = f"  [{', '.join(types)}]" if show_types else ""
            print(f"{name:<{width}}{kind}  publishers: {pubs}  subscribers: {subs}")
    return 0


def endpoints_of_unnamed_nodes(node: Node) -> int:
    """How many publishers and subscriptions in the graph belong to a node whose name has
    not arrived (82 ms after the endpoint in one trace on localhost)."""
    count = 0
    for topic, _ in node.get_topic_names_and_types():
        for info in (
            *node.get_publishers_info_by_topic(topic),
            *node.get_subscriptions_info_by_topic(topic),
        ):
            count += info.node_name == UNKNOWN_NODE_NAME
    return count


def nodes(wait_s: float = GRAPH_SETTLE_S) -> int:
    """Print every node of the graph (except this one). After `wait_s`, up to
    DISCOVERY_TIMEOUT_S more while an endpoint's node name has not arrived (a plain DDS
    program's endpoints never get one, so it costs the whole extra wait)."""
    with ToolSession("mstrack_nodes") as s:
        s.spin_for(wait_s)
        end = time.monotonic() + DISCOVERY_TIMEOUT_S
        while s.stop.running() and endpoints_of_unnamed_nodes(s.node) and time.monotonic() < end:
            s.spin_for(DISCOVERY_PERIOD_S)
        own = s.node.get_name()
        found = [(n, ns) for n, ns in sorted(s.node.get_node_names_and_namespaces()) if n != own]
        for name, ns in found:
            print(f"{ns.rstrip('/')}/{name}")
        if not found:
            domain = os.environ.get("ROS_DOMAIN_ID", "0")
            print(
                f"mstrack nodes: no node found within {wait_s:g} s on ROS_DOMAIN_ID {domain} "
                "(a larger --wait, or the domain the run printed, may find them)",
                file=sys.stderr,
            )
    return 0


def echo(
    topic: str, once: bool = False, count: int = 0, timeout_s: float = DISCOVERY_TIMEOUT_S
) -> int:
    """Print the messages of `topic` as YAML documents separated by `---`."""
    with ToolSession("mstrack_echo") as s:
        try:
            msgtype = wait_for_topics(s.node, s.executor, [topic], timeout_s)[topic]
            cls = message_class(msgtype)
        except GraphError as exc:
            print(f"mstrack echo: error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        limit = 1 if once else count
        printed = 0
        # printed here, not in the callback: a pipe closed early (`| head`) raised its
        # BrokenPipeError inside it, which rclpy logged as a fatal exception with a trace
        received: deque[Any] = deque()

        def on_message(msg: Any) -> None:
            received.append(msg)

        s.node.create_subscription(cls, topic, on_message, subscription_qos(s.node, topic))
        try:
            while s.stop.running() and not (limit and printed >= limit):
                s.executor.spin_once(timeout_sec=0.1)
                while received and not (limit and printed >= limit):
                    sys.stdout.write(message_to_yaml(received.popleft()) + "---\n")
                    sys.stdout.flush()
                    printed += 1
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
    return 0


def rate_statistics(stamps: list[float]) -> tuple[float, float, float, float]:
    """(average rate in Hz, min, max and standard deviation of the intervals in s)."""
    gaps = np.diff(np.asarray(stamps, float))
    if gaps.size == 0 or gaps.mean() <= 0:
        return math.nan, math.nan, math.nan, math.nan
    return 1.0 / gaps.mean(), gaps.min(), gaps.max(), gaps.std()


def rate_report(stamps: list[float], new_messages: int) -> str:
    """What `hz` prints once a second: the rate over the window of receive `stamps`, or,
    as `ros2 topic hz` does, "no new messages" when none came since the last report (the
    window still holds the old ones, whose rate would read as if the topic went on)."""
    rate, lo, hi, sd = rate_statistics(stamps)
    if new_messages == 0 or math.isnan(rate):
        return "no new messages"
    return (
        f"average rate: {rate:.3f}\n\tmin: {lo:.3f}s max: {hi:.3f}s "
        f"std dev: {sd:.5f}s window: {len(stamps) - 1}"
    )


def hz(
    topic: str,
    window: int = 100,
    duration_s: float = 0.0,
    timeout_s: float = DISCOVERY_TIMEOUT_S,
) -> int:
    """Print the receive rate of `topic` every second, like `ros2 topic hz`, until Ctrl-C
    or for `duration_s` seconds."""
    with ToolSession("mstrack_hz") as s:
        try:
            msgtype = wait_for_topics(s.node, s.executor, [topic], timeout_s)[topic]
            cls = message_class(msgtype)
        except GraphError as exc:
            print(f"mstrack hz: error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        stamps: deque[float] = deque(maxlen=window + 1)
        received = [0]  # messages so far

        def on_message(_data: bytes) -> None:
            stamps.append(time.monotonic())
            received[0] += 1

        s.node.create_subscription(
            cls, topic, on_message, subscription_qos(s.node, topic), raw=True
        )
        end = time.monotonic() + duration_s if duration_s > 0 else math.inf
        next_report = time.monotonic() + 1.0
        reported = 0  # messages received by the last report
        try:
            while s.stop.running() and time.monotonic() < end:
                s.executor.spin_once(timeout_sec=0.1)
                if time.monotonic() >= next_report:
                    next_report += 1.0
                    print(rate_report(list(stamps), received[0] - reported), flush=True)
                    reported = received[0]
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
    return 0
