"""Integration: a topic with publishers of two types. `mstrack echo` and `hz` (through
`wait_for_topics`) refuse it, naming both types, instead of picking one."""

from __future__ import annotations

import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Float64MultiArray, String

from mstrack_world.graph import GraphError, wait_for_topics

pytestmark = pytest.mark.integration

TOPIC = "/mstrack_test/two_types"


def test_a_topic_of_two_types_is_refused_naming_both():
    # one DDS participant cannot publish two types on one topic: two contexts
    context, other = Context(), Context()
    rclpy.init(context=context)
    rclpy.init(context=other)
    try:
        a = rclpy.create_node("two_types_a", context=context)
        b = rclpy.create_node("two_types_b", context=other)
        a.create_publisher(String, TOPIC, 10)
        b.create_publisher(Float64MultiArray, TOPIC, 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(a)
        guard = time.monotonic() + 10.0  # until this node has discovered the other's type
        while len(dict(a.get_topic_names_and_types()).get(TOPIC, ())) < 2:
            assert time.monotonic() < guard, "the second type was never discovered"
            executor.spin_once(timeout_sec=0.05)
        with pytest.raises(GraphError, match="more than one type") as exc:
            wait_for_topics(a, executor, [TOPIC], 5.0)
        assert "std_msgs/msg/String" in str(exc.value)
        assert "std_msgs/msg/Float64MultiArray" in str(exc.value)
        for n in (a, b):
            n.destroy_node()
        executor.shutdown()
    finally:
        rclpy.shutdown(context=context)
        rclpy.shutdown(context=other)
