"""Bad `mstrack run`, `sim` and `sweep` input found before anything starts: exit code 2 and
one line naming the bad item and what would be right."""

from __future__ import annotations

import pytest

from mstrack_world.cli import _fault_plan, build_parser, main
from mstrack_world.launcher import FaultPlan

CONFIG = "config/point_target.yaml"


@pytest.fixture(autouse=True)
def no_processes(monkeypatch):
    """Input these tests expect refused never gets to start a run's processes."""

    def launch(*args, **kwargs):
        raise AssertionError("mstrack run started processes; it should have refused the input")

    monkeypatch.setattr("mstrack_world.launcher.launch", launch)


def _error_line(capsys) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize(
    ("faults", "named"),
    [
        (["--rejoin", "3@5"], "no kill of node 3 is planned"),
        (["--kill", "3@10", "--rejoin", "3@5"], "killed at step 10 (--kill 3@10)"),
        (["--kill", "3@5", "--rejoin", "3@5"], "not before step 5"),
        (["--kill", "3@5", "--rejoin", "3@9", "--rejoin", "3@12"], "runs again since"),
        (["--kill-fraction", "0.1", "--rejoin", "4@100"], "no kill of node 4"),
    ],
)
def test_a_rejoin_that_does_not_follow_a_kill_of_its_node_exits_2(faults, named, tmp_path, capsys):
    """--rejoin without a kill of the node, at or before its kill, or twice after one kill:
    refused before any process starts, naming the --rejoin and what is allowed."""
    out = tmp_path / "out"
    assert main(["run", CONFIG, "--nodes", "25", *faults, "--out", str(out), "--quiet"]) == 2
    line = _error_line(capsys)
    rejoin = f"--rejoin {faults[-1]}"
    assert line.startswith(f"mstrack run: error: {rejoin}: ") and named in line, line
    assert "allowed: a --rejoin of node" in line, line
    assert not (out / "logs").exists()


def test_rejoins_after_the_kill_plan_are_accepted_whichever_option_kills():
    """A rejoin after a --kill, after a --kill-fraction kill, and a second kill and rejoin."""
    random_kills = FaultPlan.random(25, 200, 0.1, 0).kills
    step, (node,) = min(random_kills.items())
    faults = ["--kill-fraction", "0.1", "--rejoin", f"{node}@{step + 1}"]
    faults += ["--kill", "3@5", "--rejoin", "3@9", "--kill", "3@12", "--rejoin", "3@20"]
    plan = _fault_plan(build_parser().parse_args(["run", CONFIG, *faults]), 25, 200)
    assert plan.rejoins == {step + 1: [node], 9: [3], 20: [3]}
