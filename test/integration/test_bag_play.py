"""Integration: `mstrack bag play` in this process, on a bag with a topic whose type this
environment does not have (tf2_msgs is not among the pip-installed interfaces)."""

from __future__ import annotations

import importlib.util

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
