"""Shared by the bag tests: offered QoS profiles and serialized messages, as a recorder
would store them."""

from __future__ import annotations

from rosbags import interfaces as ri
from rosbags.typesys import Stores, get_typestore

STORE = get_typestore(Stores.ROS2_JAZZY)
NEVER = ri.QosTime(9223372036, 854775807)  # rmw's "infinite" duration
CLOCK = "rosgraph_msgs/msg/Clock"
RELIABLE, BEST_EFFORT = ri.QosReliability.RELIABLE, ri.QosReliability.BEST_EFFORT
VOLATILE, TRANSIENT_LOCAL = ri.QosDurability.VOLATILE, ri.QosDurability.TRANSIENT_LOCAL


def offered_qos(
    reliability: ri.QosReliability = RELIABLE,
    durability: ri.QosDurability = VOLATILE,
    depth: int = 0,
    history: ri.QosHistory = ri.QosHistory.UNKNOWN,
) -> ri.Qos:
    """An offered QoS profile as metadata.yaml holds it (infinite deadline and lifespan)."""
    return ri.Qos(history, depth, reliability, durability, NEVER, NEVER,
                  ri.QosLiveliness.AUTOMATIC, NEVER, False)  # fmt: skip


def clock_bytes(sec: int, nanosec: int = 0) -> bytes:
    """A serialized rosgraph_msgs/Clock."""
    time_cls = STORE.types["builtin_interfaces/msg/Time"]
    msg = STORE.types[CLOCK](clock=time_cls(sec=sec, nanosec=nanosec))
    return bytes(STORE.serialize_cdr(msg, CLOCK))
