"""`mstrack bag play`'s schedule and publisher QoS, without ROS traffic."""

from __future__ import annotations

import pytest
from helpers_bags import BEST_EFFORT, RELIABLE, TRANSIENT_LOCAL, VOLATILE, offered_qos
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from mstrack_world.player import due_s, playback_qos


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
