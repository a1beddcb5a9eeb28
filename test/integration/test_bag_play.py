"""Integration: `mstrack bag play` in this process, on a bag with a topic whose type this
environment does not have (tf2_msgs is not among the pip-installed interfaces)."""

from __future__ import annotations

import importlib.util
import time

import pytest
from helpers_bags import CLOCK, STORE, clock_bytes, offered_qos

from mstrack_world.bag import BagWriter, TopicSpec
from mstrack_world.player import play

pytestmark = pytest.mark.integration

TF = "tf2_msgs/msg/TFMessage"


@pytest.fixture
def bag_with_a_missing_type(tmp_path):
    if importlib.util.find_spec("tf2_msgs") is not None:
        pytest.skip("tf2_msgs is installed here (a full ROS 2 install): no missing type")
    bag = BagWriter(tmp_path / "bag")
    bag.add_topic(TopicSpec("/clock", CLOCK, "", (offered_qos(),)))
    bag.add_topic(TopicSpec("/tf", TF, "", (offered_qos(),)))
    tf = bytes(STORE.serialize_cdr(STORE.types[TF](transforms=[]), TF))
    for k in range(3):
        bag.write("/clock", 1_000_000 * k, clock_bytes(k))
        bag.write("/tf", 1_000_000 * k, tf)
    bag.close()
    return tmp_path / "bag"


def test_a_topic_of_a_missing_type_is_left_out_when_playing_all(bag_with_a_missing_type, capfd):
    assert play(bag_with_a_missing_type, None, rate=10.0, delay_s=0.0) == 0
    out, err = capfd.readouterr()
    assert "not playing /tf: message type 'tf2_msgs/msg/TFMessage' is not installed" in err
    assert "played 3 messages of 1 topic from" in out, out


def test_a_named_topic_of_a_missing_type_is_an_error(bag_with_a_missing_type, capfd):
    assert play(bag_with_a_missing_type, ["/tf"], rate=10.0, delay_s=0.0) == 2
    _, err = capfd.readouterr()
    assert "error: message type 'tf2_msgs/msg/TFMessage' is not installed" in err, err


def test_clock_ticks_from_the_bags_timeline_and_is_refused_for_a_bag_with_its_own(tmp_path, capfd):
    """`--clock 50` on a bag of 0.6 s without /clock: /clock ticks at about 50 Hz from the
    bag's first timestamp on, its times rising; a bag with its own /clock is exit 2."""
    import threading

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock

    string = "std_msgs/msg/String"
    first_ns = 1_700_000_000_000_000_000
    bag = BagWriter(tmp_path / "bag")
    bag.add_topic(TopicSpec("/text", string, "", (offered_qos(),)))
    data = bytes(STORE.serialize_cdr(STORE.types[string](data="x"), string))
    for k in range(7):
        bag.write("/text", first_ns + 100_000_000 * k, data)
    bag.close()
    context = Context()
    rclpy.init(context=context)
    ticks: list[int] = []
    try:
        node = rclpy.create_node("clock_listener", context=context)
        node.create_subscription(
            Clock, "/clock", lambda m: ticks.append(m.clock.sec * 10**9 + m.clock.nanosec), 10
        )
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        done = threading.Event()

        def listen() -> None:
            while not done.is_set():
                executor.spin_once(timeout_sec=0.02)

        spin = threading.Thread(target=listen)
        spin.start()
        try:
            # the listener's participant discovers the player's within about 3 s (Fast
            # DDS's announcement period), and ticks begin only after the delay
            assert play(tmp_path / "bag", None, rate=1.0, delay_s=5.0, clock_hz=50.0) == 0
            time.sleep(0.2)
        finally:
            done.set()
            spin.join()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    assert len(ticks) >= 15, ticks  # 0.6 s at 50 Hz is 30; a loaded machine drops some
    assert ticks == sorted(ticks) and first_ns <= ticks[0] < first_ns + 200_000_000
    assert ticks[-1] <= first_ns + 700_000_000
    capfd.readouterr()
    own = tmp_path / "own"
    writer = BagWriter(own)
    writer.add_topic(TopicSpec("/clock", CLOCK, "", (offered_qos(),)))
    writer.write("/clock", 1, clock_bytes(0))
    writer.close()
    assert play(own, None, rate=1.0, delay_s=0.0, clock_hz=40.0) == 2
    assert "records /clock itself" in capfd.readouterr().err


def test_a_bag_whose_pass_reads_fewer_messages_than_its_index_is_said_to_be_damaged(
    tmp_path, capfd
):
    """4 KiB zeroed inside a chunk: the reader skips the damaged messages without a word, and
    the play said "1 whole pass" and exited 0 having played fewer than the bag holds."""
    string = "std_msgs/msg/String"
    bag = BagWriter(tmp_path / "bag")
    bag.add_topic(TopicSpec("/text", string, "", (offered_qos(),)))
    data = bytes(STORE.serialize_cdr(STORE.types[string](data="x" * 2000), string))
    for k in range(3000):
        bag.write("/text", 1_000_000 * k, data)
    bag.close()
    capfd.readouterr()
    assert play(tmp_path / "bag", None, rate=100.0, delay_s=0.0) == 0  # whole: fine
    assert "error" not in capfd.readouterr().err
    mcap = next((tmp_path / "bag").glob("*.mcap"))
    damaged = bytearray(mcap.read_bytes())
    damaged[len(damaged) // 3 : len(damaged) // 3 + 4096] = bytes(4096)
    mcap.write_bytes(bytes(damaged))
    assert play(tmp_path / "bag", None, rate=100.0, delay_s=0.0) == 1
    out, err = capfd.readouterr()
    assert "played " in out
    assert "of the 3000 messages its index counts for these topics: the bag is damaged" in err
    assert "mstrack bag reindex" in err
