"""`mstrack bag play`'s schedule and publisher QoS, without ROS traffic."""

from __future__ import annotations

import pytest
from helpers_bags import BEST_EFFORT, RELIABLE, TRANSIENT_LOCAL, VOLATILE, offered_qos
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from mstrack_world import player
from mstrack_world.player import (
    ALLOW_LIVE_OPTION,
    LIVE_PUBLISHERS_WAIT_S,
    SHARED_TOPICS,
    due_s,
    live_publishers,
    live_publishers_problem,
    playback_qos,
)


def test_messages_are_due_at_their_recorded_offset_divided_by_the_rate():
    assert due_s(3_500_000_000, 1_000_000_000, 1.0) == pytest.approx(2.5)
    assert due_s(3_500_000_000, 1_000_000_000, 2.0) == pytest.approx(1.25)
    assert due_s(3_500_000_000, 1_000_000_000, 0.5) == pytest.approx(5.0)
    assert due_s(900_000_000, 1_000_000_000, 1.0) == 0.0  # never before the start


def test_playback_qos_follows_what_every_recorded_publisher_offered():
    latched = playback_qos(
        [offered_qos(RELIABLE, TRANSIENT_LOCAL, 1), offered_qos(RELIABLE, TRANSIENT_LOCAL, 50)]
    )
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert latched.reliability == ReliabilityPolicy.RELIABLE and latched.depth == 50
    mixed = playback_qos(
        [offered_qos(RELIABLE, TRANSIENT_LOCAL), offered_qos(BEST_EFFORT, VOLATILE)]
    )
    assert mixed.durability == DurabilityPolicy.VOLATILE  # not every publisher latched it
    assert mixed.reliability == ReliabilityPolicy.RELIABLE  # matches best-effort readers too
    unknown = playback_qos([])  # a bag without offered profiles
    assert unknown.reliability == ReliabilityPolicy.RELIABLE
    assert unknown.durability == DurabilityPolicy.VOLATILE and unknown.depth == 10


class _Endpoint:
    def __init__(self, node_name: str, node_namespace: str = "/", gid: bytes = b"") -> None:
        self.node_name, self.node_namespace = node_name, node_namespace
        self.endpoint_gid = list(gid)


class _Graph:
    """The part of rclpy's Node that `live_publishers` asks: publishers by topic."""

    def __init__(self, publishers: dict[str, list[_Endpoint]]) -> None:
        self.publishers = publishers

    def get_publishers_info_by_topic(self, topic: str) -> list[_Endpoint]:
        return self.publishers.get(topic, [])


def test_live_publishers_are_the_played_topics_that_others_publish_but_rosout():
    graph = _Graph(
        {
            "/mstrack/sensor_0/observation": [_Endpoint("world")],
            "/clock": [_Endpoint("world"), _Endpoint("other", "/ns", b"\x02")],
            "/rosout": [_Endpoint("world"), _Endpoint("rviz")],  # every node publishes it
            "/mstrack/markers": [_Endpoint("world")],  # not played
            "/mstrack/target": [_Endpoint("_NODE_NAME_UNKNOWN_", "_NODE_NAMESPACE_UNKNOWN_")],
        }
    )
    played = ["/mstrack/sensor_0/observation", "/clock", "/mstrack/estimate", "/mstrack/target"]
    assert live_publishers(graph, [*played, *SHARED_TOPICS]) == {
        "/mstrack/sensor_0/observation": ["/world"],
        "/clock": ["/ns/other", "/world"],
        "/mstrack/target": ["a node whose name has not arrived"],
    }
    # the player's own publishers, by endpoint gid, while it plays
    assert live_publishers(graph, ["/clock"], own_gids=frozenset({b"\x02"})) == {
        "/clock": ["/world"]
    }


class _DiscoveringSession:
    """A tool session on a fake clock whose graph learns each publisher at its own second."""

    class _Running:
        def running(self) -> bool:
            return True

    def __init__(self, appears_at_s: dict[str, tuple[float, str]]) -> None:
        self.now_s, self.appears_at_s, self.stop = 0.0, appears_at_s, self._Running()
        self.node = self

    def monotonic(self) -> float:
        return self.now_s

    def spin_for(self, seconds: float) -> None:
        self.now_s += max(seconds, 1e-3)

    def get_publishers_info_by_topic(self, topic: str) -> list[_Endpoint]:
        at_s, node = self.appears_at_s.get(topic, (float("inf"), ""))
        return [_Endpoint(node)] if self.now_s >= at_s else []


def test_a_sighting_does_not_cut_short_the_wait_for_the_rest_of_a_live_system(monkeypatch):
    """A live sensor node discovered at 0.2 s and its world at 2.5 s (Fast DDS took up to
    3.1 s to show a running process to a new one): both are named. The wait ended 1 s
    after the first sighting, and the refusal named the sensor's topics only."""
    session = _DiscoveringSession(
        {"/mstrack/sensor_0/cmd_vel": (0.2, "sensor_0"), "/clock": (2.5, "world")}
    )
    monkeypatch.setattr(player.time, "monotonic", session.monotonic)
    topics = ["/clock", "/mstrack/sensor_0/cmd_vel", "/mstrack/estimate"]
    live = player._wait_for_live_publishers(session, topics, LIVE_PUBLISHERS_WAIT_S)
    assert live == {"/mstrack/sensor_0/cmd_vel": ["/sensor_0"], "/clock": ["/world"]}
    assert session.now_s == pytest.approx(LIVE_PUBLISHERS_WAIT_S, abs=0.2)
    late = _DiscoveringSession({"/clock": (3.9, "world")})  # first seen near the wait's end
    monkeypatch.setattr(player.time, "monotonic", late.monotonic)
    assert player._wait_for_live_publishers(late, topics, LIVE_PUBLISHERS_WAIT_S) == {
        "/clock": ["/world"]
    }
    assert late.now_s >= 3.9 + player.SIGHTED_SETTLE_S - 0.01  # its own system's settle time


def test_the_refusal_names_the_topics_their_nodes_and_the_way_round():
    live = {f"/mstrack/sensor_{i}/observation": ["/world"] for i in range(5)}
    live["/clock"] = ["/world"]
    text = live_publishers_problem(live, "42")
    assert text.startswith(
        "/clock, /mstrack/sensor_0/observation, /mstrack/sensor_1/observation and 3 more "
        "already have a live publisher on ROS domain 42 (/world): "
    ), text
    assert "a running sensor node takes the bag's end of run" in text
    assert text.endswith(
        f"allowed: another --domain-id, --topics without them, or {ALLOW_LIVE_OPTION} to play "
        "onto them anyway"
    ), text
    one = live_publishers_problem({"/clock": ["/world"]}, "3")
    assert one.startswith("/clock already has a live publisher on ROS domain 3 (/world)")
    assert one.endswith(f"--topics without it, or {ALLOW_LIVE_OPTION} to play onto it anyway")
