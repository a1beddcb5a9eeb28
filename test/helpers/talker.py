"""A test publisher: Float64MultiArray [k] on a topic at a fixed rate, until SIGINT/SIGTERM.

python talker.py TOPIC RATE_HZ
"""

import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray


def main() -> None:
    topic, rate = sys.argv[1], float(sys.argv[2])
    rclpy.init()
    node = Node("test_talker")
    pub = node.create_publisher(Float64MultiArray, topic, 10)
    count = [0]

    def tick() -> None:
        count[0] += 1
        pub.publish(Float64MultiArray(data=[float(count[0])]))

    node.create_timer(1.0 / rate, tick)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
