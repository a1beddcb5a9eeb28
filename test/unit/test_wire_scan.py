"""The range scan on the wire: what `scan_from_msg` takes back from `scan_msg`, and each way a
forged scan can break the contract (WIRE.md "Range scan")."""

from __future__ import annotations

import numpy as np
import pytest

from mstrack_msgs_py import wire

BEAMS = 360
A0, DA = float(np.float32(-np.pi)), float(np.float32(2 * np.pi / BEAMS))


def _scan(**fields):
    ranges = np.full(BEAMS, np.inf)
    ranges[10:20] = 3.5
    msg = wire.scan_msg(2, 7, 0.5, ranges, A0, DA, 12.0)
    for k, v in fields.items():
        setattr(msg, k, v)
    return msg


def test_a_world_scan_comes_back_as_sent():
    step, ranges, a0, da, rmax = wire.scan_from_msg(_scan(), 2, 0.5)
    assert (step, a0, da, rmax) == (7, A0, DA, 12.0)
    assert np.isinf(ranges[0]) and ranges[15] == np.float32(3.5) and ranges.size == BEAMS
    # the finest scan a scenario allows passes too
    n = wire.MAX_SCAN_BEAMS
    fine = wire.scan_msg(2, 7, 0.5, np.ones(n), A0, float(np.float32(2 * np.pi / n)), 1.0)
    assert wire.scan_from_msg(fine, 2, 0.5)[1].size == n


@pytest.mark.parametrize(
    "fields, complaint",
    [
        ({"angle_min": float("nan")}, "angle_min"),
        ({"angle_min": 1e9}, "angle_min"),
        ({"angle_increment": 0.0}, "angle_increment"),
        ({"angle_increment": -DA}, "angle_increment"),
        ({"angle_increment": float("inf")}, "angle_increment"),
        ({"angle_increment": 2 * DA}, "angle_increment"),  # two turns over the beams
        ({"range_max": float("nan")}, "range_max"),
        ({"range_max": float("inf")}, "range_max"),
        ({"range_max": 0.0}, "range_max"),
        ({"ranges": []}, "ranges"),
        ({"ranges": [1.0] * (wire.MAX_SCAN_BEAMS + 1)}, "ranges"),
        ({"ranges": [1.0, float("nan")]}, "NaN"),
        ({"ranges": [1.0, -1.0]}, "negative"),
    ],
)
def test_a_forged_scan_is_refused_naming_the_field(fields, complaint):
    if "ranges" in fields and len(fields["ranges"]) > 1:  # keep within one turn
        fields = {**fields, "angle_increment": float(np.float32(2 * np.pi / len(fields["ranges"])))}
    with pytest.raises(wire.WireError, match=complaint):
        wire.scan_from_msg(_scan(**fields), 2, 0.5)


def test_a_scan_of_another_node_is_refused():
    with pytest.raises(wire.WireError, match="frame"):
        wire.scan_from_msg(_scan(), 3, 0.5)


def test_the_exits_of_a_node_inside_ride_in_the_intensities():
    """Outside an obstacle `intensities` stay empty (the message is as before); inside they
    carry how far along each beam the node leaves the obstacles (WIRE.md)."""
    assert len(_scan().intensities) == 0
    assert wire.scan_exits_from_msg(_scan(), BEAMS) is None
    exits = np.linspace(0.5, 4.0, BEAMS)
    exits[3] = np.inf
    msg = wire.scan_msg(2, 7, 0.5, np.zeros(BEAMS), A0, DA, 12.0, exits)
    got = wire.scan_exits_from_msg(msg, BEAMS)
    np.testing.assert_array_equal(got, exits.astype(np.float32))


@pytest.mark.parametrize(
    "intensities, complaint",
    [([1.0] * 3, "3 intensities"), ([float("nan")] * BEAMS, "NaN"), ([-1.0] * BEAMS, "negative")],
)
def test_forged_exits_are_refused(intensities, complaint):
    with pytest.raises(wire.WireError, match=complaint):
        wire.scan_exits_from_msg(_scan(intensities=intensities), BEAMS)
