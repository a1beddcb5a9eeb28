"""Integration: `mstrack bag play` in this process, on a bag with a topic whose type this
environment does not have (tf2_msgs is not among the pip-installed interfaces), and into a
domain where a run is live."""

from __future__ import annotations

import importlib.util
import os
import signal
import time

import pytest
from helpers_bags import CLOCK, STORE, clock_bytes, offered_qos
from helpers_processes import (
    kill_leftovers,
    mstrack,
    node_process,
    start_endless_run,
    wait_for_text,
)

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


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_bag_is_not_played_onto_the_topics_of_a_live_run(tmp_path, capfd):
    """A complete bag of a run played into the domain of another, live, run: the live
    sensor nodes took the bag's end-of-run observation and ended (and would have taken its
    other observations). The play is refused (exit 2) naming topics that the live world
    publishes, and the live run goes on; --allow-live-publishers plays anyway."""
    recorded = tmp_path / "recorded"
    r = mstrack("run", "config/point_target.yaml", "--nodes", "4", "--steps", "20", "--bag",
                "--out", str(recorded), "--quiet")  # fmt: skip
    assert r.returncode == 0, r.stderr
    live = tmp_path / "live"
    run = start_endless_run(live, "--quiet")
    try:
        assert wait_for_text(live / "logs" / "world.log", "starting", timeout_s=120)
        sensors = [node_process(live, i) for i in range(4)]
        capfd.readouterr()
        assert play(recorded / "bag", None, rate=10.0, delay_s=0.0) == 2
        err = capfd.readouterr().err
        assert err.startswith("mstrack bag play: error: /clock, "), err  # the world's clock
        assert "more already have a live publisher on ROS domain" in err, err
        assert "--allow-live-publishers to play onto them anyway" in err, err
        time.sleep(2.0)  # an end of run would have ended the sensor processes by now
        assert all(_alive(pid) for pid in sensors), "a live sensor process ended"
        # a topic the live world publishes too, harmless to its nodes
        assert play(recorded / "bag", ["/mstrack/target"], rate=10.0, delay_s=0.0) == 2
        assert "/mstrack/target already has a live publisher" in capfd.readouterr().err
        played = play(
            recorded / "bag", ["/mstrack/target"], rate=10.0, delay_s=0.0,
            allow_live_publishers=True,
        )  # fmt: skip
        assert played == 0
        assert "played 20 messages of 1 topic" in capfd.readouterr().out
        run.send_signal(signal.SIGINT)
        _, run_err = run.communicate(timeout=60)
    finally:
        kill_leftovers(str(tmp_path))
    assert run.returncode == 130, run_err
    assert "the sensor process" not in run_err, run_err  # none ended before the stop


def test_a_live_publisher_that_appears_while_a_loop_plays_stops_it(tmp_path, capfd):
    """A bag played with --loop into an empty domain, and then a node there starts to publish
    one of its topics: the player had looked for live publishers once, at the start, and
    played on beside it, forever. It stops (exit 2, naming the topic and the new node), its
    own publishers not counted in the seconds before."""
    import threading

    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import String

    string = "std_msgs/msg/String"
    bag = BagWriter(tmp_path / "bag")
    for topic in ("/text", "/other"):
        bag.add_topic(TopicSpec(topic, string, "", (offered_qos(),)))
    data = bytes(STORE.serialize_cdr(STORE.types[string](data="x"), string))
    for k in range(20):  # 1 s a pass
        bag.write("/text" if k % 2 else "/other", 50_000_000 * k, data)
    bag.close()
    context = Context()
    rclpy.init(context=context)
    done = threading.Event()
    seen_player = threading.Event()

    def intrude() -> None:
        """Once the player publishes (its look at the start is over), wait 2 s more, then
        publish /text; SIGINT this process if the player has not stopped 20 s later."""
        node = rclpy.create_node("intruder", context=context)
        try:
            while not done.is_set() and not node.get_publishers_info_by_topic("/text"):
                done.wait(0.05)
            seen_player.set()
            if done.wait(2.0):
                return
            node.create_publisher(String, "/text", 10)
            if not done.wait(20.0):
                os.kill(os.getpid(), signal.SIGINT)  # the old player: stop its endless loop
        finally:
            node.destroy_node()

    thread = threading.Thread(target=intrude)
    thread.start()
    try:
        code = play(tmp_path / "bag", None, rate=1.0, loop=True, delay_s=0.0)
    finally:
        done.set()
        thread.join()
        rclpy.shutdown(context=context)
    out, err = capfd.readouterr()
    assert seen_player.is_set()
    assert code == 2, (out, err)
    assert "then stopped" in out, out
    assert err.startswith("mstrack bag play: error: /text already has a live publisher"), err
    assert "(/intruder)" in err, err
    assert "--allow-live-publishers to play onto it anyway" in err, err
