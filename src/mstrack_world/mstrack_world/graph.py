"""What the recorder, the Foxglove bridge and the introspection commands share: the ROS
graph seen through rclpy's graph API, message classes by type name, and subscriptions whose
QoS suits every publisher of a topic (as `ros2 bag record` adapts its QoS)."""

from __future__ import annotations

import importlib
import math
import time
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidTopicNameException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.validate_full_topic_name import validate_full_topic_name

DISCOVERY_TIMEOUT_S = 5.0
DISCOVERY_PERIOD_S = 0.1
SUBSCRIPTION_DEPTH = 1000


class GraphError(Exception):
    """A topic or type that the running system does not have; the message says which."""


def message_class(msgtype: str) -> type:
    """The rclpy message class of a type name such as geometry_msgs/msg/TwistStamped."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise GraphError(f"type {msgtype!r} is not of the form pkg/msg/Type")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError):
        raise GraphError(
            f"message type {msgtype!r} is not installed in this Python environment"
        ) from None


def is_hidden(topic: str) -> bool:
    """Hidden topics (a name part starting with '_') are not recorded with --all."""
    return any(part.startswith("_") for part in topic.split("/") if part)


def subscription_qos(node: Node, topic: str) -> QoSProfile:
    """QoS that receives from every current publisher of `topic`: reliable and transient
    local only where all publishers offer it, a deep keep-last history so nothing is lost."""
    infos = node.get_publishers_info_by_topic(topic)
    reliable = bool(infos) and all(
        i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos
    )
    latched = bool(infos) and all(
        i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=SUBSCRIPTION_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def published_topics(node: Node) -> dict[str, str]:
    """{topic: type} of every topic that has at least one publisher now."""
    return {
        name: types[0]
        for name, types in node.get_topic_names_and_types()
        if types and node.count_publishers(name) > 0
    }


def check_topic_name(topic: str) -> None:
    """GraphError unless `topic` is a valid full topic name, saying what is wrong with it."""
    try:
        validate_full_topic_name(topic)
    except InvalidTopicNameException as exc:
        why = str(exc).splitlines()[0].removeprefix("Invalid topic name: ").rstrip(":")
        hint = f", e.g. /{topic}" if not topic.startswith("/") and topic.strip() else ""
        raise GraphError(
            f"{topic!r} is not a topic name ({why}); allowed: a full name{hint or ', e.g. /clock'}"
        ) from None


def wait_for_topics(
    node: Node, executor: Any, topics: list[str], timeout_s: float = DISCOVERY_TIMEOUT_S
) -> dict[str, str]:
    """{topic: type} of `topics` once each has a publisher; GraphError naming those that
    have none after `timeout_s` (and the topics that do exist); GraphError for a timeout
    that is not a finite number >= 0 (nan would wait forever)."""
    if not (math.isfinite(timeout_s) and timeout_s >= 0):
        raise GraphError(f"discovery timeout {timeout_s} s: allowed: a finite number >= 0")
    for topic in topics:  # else an invalid name was waited for and said "does not exist"
        check_topic_name(topic)
    deadline = time.monotonic() + timeout_s
    while True:
        found = published_topics(node)
        missing = [t for t in topics if t not in found]
        if not missing:
            types = dict(node.get_topic_names_and_types())
            for t in topics:
                if len(types.get(t, ())) > 1:
                    raise GraphError(
                        f"topic {t} has publishers of more than one type ({', '.join(types[t])}): "
                        "allowed: a topic of one type"
                    )
            return {t: found[t] for t in topics}
        if time.monotonic() > deadline:
            have = ", ".join(sorted(found)) or "none"
            raise GraphError(
                f"topic{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                f"{'do' if len(missing) > 1 else 'does'} not exist (no publisher within "
                f"{timeout_s:g} s); existing topics: {have}"
            )
        executor.spin_once(timeout_sec=0.1)


class RawTopicFollower(Node):
    """A node that subscribes to serialized messages of the named topics or, with `topics`
    None, of every non-hidden topic, picking up new topics as they appear (the graph is
    polled every DISCOVERY_PERIOD_S). Subclasses say what to do with a new topic
    (`accept_topic`) and with each message (`on_message`)."""

    def __init__(self, name: str, topics: list[str] | None) -> None:
        super().__init__(name)
        self.wanted = None if topics is None else set(topics)
        self.received = 0
        self.skipped: dict[str, str] = {}
        self._followed: dict[str, object] = {}
        self.discover()
        self.create_timer(
            DISCOVERY_PERIOD_S, self.discover, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    @property
    def followed(self) -> list[str]:
        """Topics subscribed so far."""
        return list(self._followed)

    def accept_topic(self, name: str, msgtype: str, publishers: list[Any]) -> None:
        """Prepare for a new topic; raise GraphError (or another ValueError) to skip it."""

    def on_message(self, topic: str, data: bytes) -> None:
        """One serialized message of a followed topic."""

    def discover(self) -> None:
        """Subscribe to every wanted topic that has publishers and is not followed yet."""
        try:
            self._discover()
        except KeyboardInterrupt:
            return  # shutting down: the spin loop ends with the context

    def _discover(self) -> None:
        if not self.context.ok():
            return
        for name, types in self.get_topic_names_and_types():
            if name in self._followed or name in self.skipped or not types:
                continue
            if self.wanted is not None and name not in self.wanted:
                continue
            if self.wanted is None and is_hidden(name):
                continue
            publishers = self.get_publishers_info_by_topic(name)
            if not publishers:
                continue
            if len(types) > 1:
                self.get_logger().warn(
                    f"{name} has publishers of more than one type ({', '.join(types)}): "
                    f"following {types[0]} only"
                )
            try:
                cls = message_class(types[0])
                self.accept_topic(name, types[0], publishers)
            except Exception as exc:  # noqa: BLE001 - any reason to skip is reported
                self.skipped[name] = str(exc)
                self.get_logger().warn(f"not following {name}: {exc}")
                continue
            self._followed[name] = self.create_subscription(
                cls,
                name,
                lambda data, topic=name: self._on_raw(topic, data),
                subscription_qos(self, name),
                raw=True,
            )
            self.get_logger().info(f"following {name} ({types[0]})")

    def _on_raw(self, topic: str, data: bytes) -> None:
        self.received += 1
        self.on_message(topic, data)
