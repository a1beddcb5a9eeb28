"""The recorder node in one process: raw messages written as they came, with the type hash
and QoS the publisher advertises."""

import pytest
import rclpy
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from mstrack_node.sensor_node import make_executor
from mstrack_world.bag import BagWriter, bag_info, read_messages
from mstrack_world.recorder import RecorderNode

pytestmark = pytest.mark.integration


def _spin(executor, condition, timeout_s=10.0):
    import time

    end = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    return condition()


def test_recorder_writes_serialized_messages(tmp_path):
    rclpy.init()
    try:
        executor = make_executor()
        talker = Node("itest_talker")
        pub = talker.create_publisher(Float64MultiArray, "/itest/data", 10)
        bag = BagWriter(tmp_path / "bag")
        recorder = RecorderNode(bag, ["/itest/data"])
        executor.add_node(talker)
        executor.add_node(recorder)
        assert _spin(executor, lambda: pub.get_subscription_count() > 0)
        advertised = str(talker.get_publishers_info_by_topic("/itest/data")[0].topic_type_hash)
        for k in range(20):
            pub.publish(Float64MultiArray(data=[float(k)]))
        assert _spin(executor, lambda: recorder.received >= 20)
        recorder.destroy_node()
        talker.destroy_node()
        bag.close()
    finally:
        rclpy.shutdown()
    info = bag_info(tmp_path / "bag")
    (topic,) = info.topics
    assert topic.name == "/itest/data" and topic.count == 20
    assert topic.type_description_hash == advertised
    assert topic.offered_qos[0].reliability.name == "RELIABLE"
    values = [m.data[0] for _, _, m in read_messages(tmp_path / "bag")]
    assert values == [float(k) for k in range(20)]
