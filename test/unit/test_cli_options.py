"""Numeric options of the `mstrack` tools: refused by the parser (exit 2, one message naming
the option and the allowed range) unless finite and in range, so none can hang a tool."""

import pytest

from mstrack_world.cli import build_parser
from mstrack_world.graph import GraphError, wait_for_topics

CONFIG = "config/point_target.yaml"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["hz", "/x", "--timeout", "nan"], "--timeout nan: allowed: a finite number >= 0"),
        (["echo", "/x", "--timeout", "nan"], "--timeout nan: allowed: a finite number >= 0"),
        (["echo", "/x", "--timeout", "inf"], "--timeout inf: allowed: a finite number >= 0"),
        (["hz", "/x", "--timeout", "-1"], "--timeout -1.0: allowed: a number >= 0"),
        (["hz", "/x", "--duration", "nan"], "--duration nan: allowed: a finite number >= 0"),
        (["hz", "/x", "--window", "0"], "--window 0: allowed: an integer in [1, 1000000]"),
        (
            ["hz", "/x", "--window", "1" + "0" * 400],
            "--window 1" + "0" * 400 + ": allowed: an integer in",
        ),
        (["echo", "/x", "--count", "-1"], "--count -1: allowed: an integer >= 0"),
        (["topics", "--wait", "-1"], "--wait -1.0: allowed: a number >= 0"),
        (["nodes", "--wait", "inf"], "--wait inf: allowed: a finite number >= 0"),
        (["topics", "--domain-id", "999"], "--domain-id 999: allowed: an integer in [0, 232]"),
        (["bag", "play", "b", "--rate", "0"], "--rate 0.0: allowed: a number > 0"),
        (["bag", "play", "b", "--rate", "inf"], "--rate inf: allowed: a finite number > 0"),
        (["bag", "play", "b", "--delay", "-1"], "--delay -1.0: allowed: a number >= 0"),
        (["bag", "play", "b", "--delay", "nan"], "--delay nan: allowed: a finite number >= 0"),
        (["bag", "play", "b", "--clock", "0"], "--clock 0.0: allowed: a number in (0, 1000]"),
        (["run", CONFIG, "--kill-seed", "-1"], "--kill-seed -1: allowed: an integer >= 0"),
        (
            ["record", "--discovery-timeout", "nan"],
            "--discovery-timeout nan: allowed: a finite number >= 0",
        ),
        (
            ["run", CONFIG, "--foxglove-port", "70000"],
            "--foxglove-port 70000: allowed: an integer in",
        ),
    ],
)
def test_a_bad_number_is_refused_naming_the_option_and_range(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2
    assert f"error: {message}" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "dest", "value"),
    [
        (["hz", "/x", "--timeout", "0"], "timeout", 0.0),
        (["hz", "/x", "--window", "1"], "window", 1),
        (["echo", "/x", "--count", "0"], "count", 0),
        (["topics", "--wait", "0.5"], "wait", 0.5),
        (["topics", "--domain-id", "232"], "domain_id", 232),
        (["bag", "play", "b", "--rate", "0.25"], "rate", 0.25),
        (["bag", "play", "b", "--delay", "0"], "delay", 0.0),
        (["hz", "/x"], "timeout", 5.0),
    ],
)
def test_a_number_in_range_is_kept(argv, dest, value):
    assert getattr(build_parser().parse_args(argv), dest) == value


@pytest.mark.parametrize("timeout", [float("nan"), float("inf"), -1.0])
def test_waiting_for_topics_refuses_a_timeout_that_would_hang_or_make_no_sense(timeout):
    """`mstrack record --discovery-timeout nan` waited forever: the wait refuses it at once."""
    with pytest.raises(GraphError, match=r"timeout .* s: allowed: a finite number >= 0"):
        wait_for_topics(None, None, ["/x"], timeout)
