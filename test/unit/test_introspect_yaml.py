"""Messages as YAML, in the manner of ros2 topic echo."""

import re

import pytest
import yaml
from geometry_msgs.msg import TwistStamped
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from mstrack_world.introspect import message_to_yaml, rate_report, rate_statistics


def test_nested_message_and_arrays():
    msg = Float64MultiArray(data=[1.0, 2.5])
    msg.layout.dim = [MultiArrayDimension(label="rows", size=1, stride=2)]
    doc = yaml.safe_load(message_to_yaml(msg))
    assert doc == {
        "layout": {"dim": [{"label": "rows", "size": 1, "stride": 2}], "data_offset": 0},
        "data": [1.0, 2.5],
    }
    text = message_to_yaml(TwistStamped())
    assert text.index("header") < text.index("twist")  # field order kept


def test_rate_statistics():
    rate, lo, hi, sd = rate_statistics([0.0, 0.1, 0.2, 0.3])
    assert abs(rate - 10.0) < 1e-9 and abs(lo - 0.1) < 1e-9 and sd < 1e-9


def test_rate_report_says_no_new_messages_once_the_topic_stops():
    """The window keeps the last stamps after the publisher has gone: its rate (10 Hz here)
    must not be printed as if the topic went on (it was, every second, for ever)."""
    stamps = [0.0, 0.1, 0.2, 0.3]
    assert rate_report(stamps, new_messages=3).startswith("average rate: 10.000")
    assert "window: 3" in rate_report(stamps, new_messages=3)
    assert rate_report(stamps, new_messages=0) == "no new messages"
    assert rate_report([0.0], new_messages=1) == "no new messages"


def test_endpoints_of_unnamed_nodes_counts_publishers_and_subscriptions_not_yet_named():
    """`mstrack nodes` goes on waiting while the graph has an endpoint whose node's name has
    not arrived (rmw_fastrtps names it _NODE_NAME_UNKNOWN_ in the meantime)."""
    from types import SimpleNamespace

    from mstrack_world.introspect import UNKNOWN_NODE_NAME, endpoints_of_unnamed_nodes

    def info(name):
        return SimpleNamespace(node_name=name)

    graph = {
        "/a": ([info("talker"), info(UNKNOWN_NODE_NAME)], [info(UNKNOWN_NODE_NAME)]),
        "/b": ([], [info("listener")]),
    }
    node = SimpleNamespace(
        get_topic_names_and_types=lambda: [(t, ["std_msgs/msg/String"]) for t in graph],
        get_publishers_info_by_topic=lambda t: graph[t][0],
        get_subscriptions_info_by_topic=lambda t: graph[t][1],
    )
    assert endpoints_of_unnamed_nodes(node) == 2
    graph["/a"] = ([info("talker")], [info("listener")])
    assert endpoints_of_unnamed_nodes(node) == 0


@pytest.mark.parametrize(
    ("name", "said"),
    [
        ("/bad topic", "must not contain characters other than alphanumerics"),
        ("clock", "must be absolute, it must lead with a '/'); allowed: a full name, e.g. /clock"),
        ("/a//b", "repeated '/'"),
        ("", "must not be empty"),
    ],
)
def test_a_topic_name_that_is_not_one_is_refused_saying_why(name, said):
    """`mstrack echo "/bad topic"` waited its timeout and said the topic "does not exist"."""
    from mstrack_world.graph import GraphError, check_topic_name

    with pytest.raises(GraphError, match=re.escape(said)):
        check_topic_name(name)
    check_topic_name("/mstrack/sensor_0/observation")
