"""`sensor_node --group FIRST:COUNT`: the ids it runs, and what it refuses."""

from __future__ import annotations

import pytest

from mstrack_node.ros_parameters import ParameterError
from mstrack_node.sensor_node import _process_arguments


def test_a_group_names_its_ids_and_none_is_none():
    assert _process_arguments(["--group", "3:4"]) == (range(3, 7), None)
    assert _process_arguments([]) == (None, None)
    assert _process_arguments(["--group", "0:2", "--stop-with-parent", "123"]) == (range(2), 123)


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--group", "0:2", "--group", "3:1"], r"--group given 2 times \(0:2, 3:1\)"),
        (["--group", "2"], "allowed: FIRST:COUNT with FIRST >= 0 and COUNT >= 1"),
        (["--group=-1:2"], "allowed: FIRST:COUNT"),
        (["--group", "1:0"], "allowed: FIRST:COUNT"),
        (["--other"], r"unknown arguments \['--other'\]"),
    ],
)
def test_a_bad_group_is_refused_naming_it(argv, said):
    """Two --group used to run the last one only, silently."""
    with pytest.raises(ParameterError, match=said):
        _process_arguments(argv)
