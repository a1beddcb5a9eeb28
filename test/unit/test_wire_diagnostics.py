"""Unit: a node's diagnostics on the wire and what the world refuses of them."""

from __future__ import annotations

import pytest
from diagnostic_msgs.msg import KeyValue

from mstrack_msgs_py import wire


def test_a_nodes_drop_counts_go_over_the_wire_and_back():
    msg = wire.diagnostics_msg(3, {"stale observation": 2}, 1, "sensor_3", final=True)
    assert wire.diagnostics_from_msg(msg, 4) == [
        (3, {"stale observation": 2, wire.RADIO_LOST_KEY: 1, wire.FINAL_KEY: 1})
    ]


def test_a_key_too_long_for_the_summary_is_refused():
    """The keys reach summary.json (`sensor_dropped_messages`): only their number was
    bounded, so one status could carry a 64 x 1 MB summary."""
    msg = wire.diagnostics_msg(0, {"x" * wire.MAX_DIAGNOSTIC_KEY_CHARS: 1}, 0, "sensor_0")
    assert wire.diagnostics_from_msg(msg, 1)[0][0] == 0
    msg.status[0].values.append(KeyValue(key="y" * (wire.MAX_DIAGNOSTIC_KEY_CHARS + 1), value="1"))
    with pytest.raises(wire.WireError, match="a key of over 100 characters"):
        wire.diagnostics_from_msg(msg, 1)
