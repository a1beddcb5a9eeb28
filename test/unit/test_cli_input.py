"""Bad `mstrack run`, `sim` and `sweep` input found before anything starts: exit code 2 and
one line naming the bad item and what would be right."""

from __future__ import annotations

import csv
import json
import socket
from pathlib import Path

import pytest

from mstrack_world.cli import _fault_plan, build_parser, main
from mstrack_world.launcher import FaultPlan, RunOptions, launch, ros_environment
from mstrack_world.run_record import ExistingRunError
from mstrack_world.scenario import load_scenario

CONFIG = "config/point_target.yaml"


@pytest.fixture(autouse=True)
def no_processes(monkeypatch):
    """Input these tests expect refused never gets to start a run's processes (`launch` as
    `mstrack run` calls it; the one imported above is the real one)."""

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
        (["--kill", "3@10", "--rejoin", "3@5"], "killed at step 10 (--kill 3@10)"),
        (["--kill", "3@5", "--rejoin", "3@5"], "not before step 5"),
        (["--kill", "3@5", "--rejoin", "3@9", "--rejoin", "3@12"], "runs again since"),
    ],
)
def test_a_rejoin_that_does_not_follow_a_kill_of_its_node_exits_2(faults, named, tmp_path, capsys):
    """--rejoin of a node the plan kills at or before its kill, or twice after one kill:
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


def test_a_rejoin_of_a_node_the_plan_never_kills_is_accepted():
    """It starts the node's process again if that has died by itself (the launcher says so
    when the process is still running at that step)."""
    plan = _fault_plan(build_parser().parse_args(["run", CONFIG, "--rejoin", "3@5"]), 25, 200)
    assert plan.rejoins == {5: [3]} and not plan.kills


@pytest.mark.parametrize(
    ("fault", "allowed"),
    [
        ("--rejoin=-1@5", "ID in [0, 24] and STEP"),
        ("--kill=-1@5", "ID in [0, 24] or world and STEP"),
    ],
)
def test_a_negative_node_id_exits_2(fault, allowed, tmp_path, capsys):
    """-1 is no node: `--rejoin=-1@5` restarted the last sensor process (a list index) or
    said "the process of node -1 is running", and `--kill=-1@5` killed the world."""
    out = tmp_path / "out"
    assert main(["run", CONFIG, "--nodes", "25", fault, "--out", str(out), "--quiet"]) == 2
    line = _error_line(capsys)
    option = fault.partition("=")[0]
    assert line.startswith(f"mstrack run: error: {option} '-1@5'; allowed: "), line
    assert allowed in line, line


def _a_recorded_run(out) -> dict[str, bytes]:
    """Put a recorded run's files into `out`; returns their contents."""
    out.mkdir(parents=True, exist_ok=True)
    held = {"summary.json": b'{"rmse_m": 1.5}\n', "run.npz": b"an old run"}
    for name, data in held.items():
        (out / name).write_bytes(data)
    return held


@pytest.mark.parametrize("command", ["run", "sim"])
def test_an_output_folder_holding_a_run_is_refused_without_overwrite(command, tmp_path, capsys):
    """Nothing recorded is lost: exit 2 naming the folder, its files and the way out; the
    old run's files are left as they were."""
    out = tmp_path / "out"
    held = _a_recorded_run(out)
    code = main([command, CONFIG, "--nodes", "4", "--steps", "3", "--out", str(out), "--quiet"])
    assert code == 2
    assert _error_line(capsys) == (
        f"mstrack {command}: error: {out} already holds a run (summary.json, run.npz); "
        "choose another --out or pass --overwrite"
    )
    assert {name: (out / name).read_bytes() for name in held} == held
    assert not (out / "logs").exists()


def test_sim_with_overwrite_replaces_the_run(tmp_path, capsys):
    out = tmp_path / "out"
    _a_recorded_run(out)
    assert main(["sim", CONFIG, "--steps", "3", "--out", str(out), "--overwrite", "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())["steps"] == 3


def test_run_puts_its_processes_on_the_domain_given_else_the_callers_else_a_free_one(
    tmp_path, monkeypatch
):
    """`mstrack run --domain-id N`: every process of the run gets ROS_DOMAIN_ID=N; without
    it the caller's ROS_DOMAIN_ID, and without that one chosen; discovery stays local."""
    seen = []
    monkeypatch.setattr(
        "mstrack_world.launcher.launch",
        lambda scenario, out_dir, quiet, options: seen.append(ros_environment()) or 0,
    )
    args = ["run", CONFIG, "--nodes", "4", "--quiet"]
    monkeypatch.setenv("ROS_DOMAIN_ID", "17")  # restored after the test, as are the others
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE")
    assert main([*args, "--domain-id", "123", "--out", str(tmp_path / "given")]) == 0
    monkeypatch.setenv("ROS_DOMAIN_ID", "17")
    assert main([*args, "--out", str(tmp_path / "callers")]) == 0
    monkeypatch.delenv("ROS_DOMAIN_ID")
    assert main([*args, "--out", str(tmp_path / "chosen")]) == 0
    domains = [env["ROS_DOMAIN_ID"] for env in seen]
    assert domains[:2] == ["123", "17"], domains
    assert 0 <= int(domains[2]) <= 232, domains
    assert {env["ROS_AUTOMATIC_DISCOVERY_RANGE"] for env in seen} == {"LOCALHOST"}


def test_run_with_overwrite_hands_the_leave_to_the_launcher(tmp_path, monkeypatch):
    """`mstrack run --overwrite` passes the check and tells `launch`, which removes the old
    run's files before it starts; without the leave `launch` refuses before anything."""
    out = tmp_path / "out"
    _a_recorded_run(out)
    given = []
    monkeypatch.setattr(
        "mstrack_world.launcher.launch",
        lambda scenario, out_dir, quiet, options: given.append(options) or 0,
    )
    args = ["run", CONFIG, "--nodes", "4", "--out", str(out), "--overwrite", "--quiet"]
    assert main(args) == 0 and given[0].overwrite is True

    def no_process(*args, **kwargs):
        raise AssertionError("launch started a process")

    monkeypatch.setattr("mstrack_world.launcher.subprocess.Popen", no_process)
    with pytest.raises(ExistingRunError, match="already holds a run"):
        launch(load_scenario(CONFIG, {"nodes": 4}), out, quiet=True, options=RunOptions())
    assert (out / "summary.json").exists() and not (out / "logs").exists()


def test_a_foxglove_port_in_use_exits_2_before_anything_starts(tmp_path, capsys):
    """--foxglove-port P with P taken: exit 2 naming the port and why, no process started,
    and no --out folder made (it was, before the port was refused)."""
    out = tmp_path / "out"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        args = ["run", CONFIG, "--nodes", "4", "--steps", "5", "--foxglove"]
        code = main([*args, "--foxglove-port", str(port), "--out", str(out), "--quiet"])
    assert code == 2
    line = _error_line(capsys)
    assert f"--foxglove-port {port}: cannot listen on 127.0.0.1:{port}" in line, line
    assert "in use" in line and "allowed" in line, line
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "usage", "error"),
    [
        (
            ["sim", CONFIG, "--nodse", "5"],
            "usage: mstrack sim ",
            "mstrack sim: error: unrecognized arguments: --nodse 5; --nodse: did you mean --nodes?",
        ),
        (
            ["bag", "play", "runs/demo/bag", "--lopp"],
            "usage: mstrack bag play ",
            "mstrack bag play: error: unrecognized arguments: --lopp; --lopp: did you mean --loop?",
        ),
    ],
)
def test_a_misspelt_option_shows_the_subcommands_usage_and_its_nearest_option(
    argv, usage, error, capsys
):
    """The usage of the subcommand given the option (not the top-level one) and the
    subcommand's option nearest to it; exit code 2."""
    with pytest.raises(SystemExit) as ended:
        main(argv)
    assert ended.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(usage), err
    assert err.strip().splitlines()[-1] == error


def test_output_into_a_closed_pipe_ends_quietly_with_141(tmp_path):
    """`mstrack bag info B | head` closing early: no BrokenPipeError traceback, the SIGPIPE
    code."""
    import subprocess
    import sys

    from helpers_bags import CLOCK, clock_bytes, offered_qos

    from mstrack_world.bag import BagWriter, TopicSpec, type_hash

    bag = BagWriter(tmp_path / "bag")
    bag.add_topic(TopicSpec("/clock", CLOCK, type_hash(CLOCK), (offered_qos(),)))
    bag.write("/clock", 1, clock_bytes(0))
    bag.close()
    child = (
        "import os, sys\n"
        "r, w = os.pipe(); os.close(r); os.dup2(w, 1)\n"
        "from mstrack_world.cli import main\n"
        f"sys.exit(main(['bag', 'info', {str(tmp_path / 'bag')!r}]))\n"
    )
    res = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=60)
    assert res.returncode == 141, res.stderr
    assert "Traceback" not in res.stderr and "BrokenPipe" not in res.stderr, res.stderr
    assert "Exception ignored" not in res.stderr, res.stderr


@pytest.mark.parametrize(
    ("value", "why"), [("9" * 5000, "digits"), ("[" * 5000, "nested too deep")]
)
def test_a_set_value_yaml_cannot_build_exits_2_naming_it_briefly(value, why, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sim", CONFIG, "--set", f"seed={value}", "--out", str(out), "--quiet"]) == 2
    line = _error_line(capsys)
    assert line.startswith("mstrack sim: error: --set 'seed=") and why in line, line
    assert len(line) < 400 and not out.exists()


def test_without_out_a_second_run_goes_to_the_next_free_default_folder(tmp_path, monkeypatch):
    """The README's commands one after the other (`sim`, then `sim --static`, into the same
    default folder): the second goes to runs/<scenario>-sim-2, the first is kept; with
    --overwrite the default folder itself is replaced."""
    config = str(Path(CONFIG).resolve())
    monkeypatch.chdir(tmp_path)
    first = tmp_path / "runs" / "point_target-sim"
    assert main(["sim", config, "--steps", "3", "--quiet"]) == 0
    held = (first / "summary.json").read_bytes()
    assert main(["sim", config, "--steps", "4", "--static", "--quiet"]) == 0
    assert (first / "summary.json").read_bytes() == held
    second = json.loads((tmp_path / "runs" / "point_target-sim-2" / "summary.json").read_text())
    assert second["steps"] == 4 and second["policy"] == "static"
    assert main(["sim", config, "--steps", "5", "--quiet", "--overwrite"]) == 0
    assert json.loads((first / "summary.json").read_text())["steps"] == 5
    assert not (tmp_path / "runs" / "point_target-sim-3").exists()


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["sim", CONFIG, "--set", "steps=3.5", "--steps", "3"], "--set steps=3.5 and --steps 3"),
        (["sim", CONFIG, "--set", "seed=-4", "--seed", "2"], "--set seed=-4 and --seed 2"),
        (
            ["sim", CONFIG, "--set", "policy=greedy", "--static"],
            "--set policy='greedy' and --static",
        ),
        (["sim", CONFIG, "--set", "drop_probability=2", "--drop", "0.1"], "--drop 0.1"),
        (["sweep", "noise", CONFIG, "--set", "steps=abc", "--steps", "2"], "--steps 2"),
    ],
)
def test_a_set_and_an_option_of_the_same_key_exit_2(args, named, tmp_path, capsys):
    """The option used to win silently, so a --set value out of range or of the wrong type
    (steps=3.5, seed=-4) was never refused, and one of the two was dropped unsaid."""
    assert main([*args, "--out", str(tmp_path / "out"), "--quiet"]) == 2
    line = _error_line(capsys)
    assert named in line and "give one of them" in line
    assert not (tmp_path / "out").exists()


def test_a_run_that_replaces_another_removes_the_earlier_runs_pictures(tmp_path, capsys):
    """`--overwrite` replaced summary.json and run.npz but left the earlier run's
    snapshot.png, metrics.png and run.gif beside them, pictures of another run."""
    out = tmp_path / "run"
    args = ["sim", CONFIG, "--steps", "2", "--out", str(out), "--quiet"]
    assert main(args) == 0
    for name in ("snapshot.png", "metrics.png", "run.gif"):
        (out / name).write_bytes(b"a picture of the first run")
    (out / "notes.txt").write_text("mine")
    assert main([*args, "--seed", "2", "--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "notes.txt",
        "params.yaml",
        "run.npz",
        "summary.json",
    ]


def _a_run_folder_of_four_nodes(out: Path) -> None:
    """What `mstrack run --nodes 4 --transport udp` and `mstrack report` leave in `out`,
    and a file of the user's in it and in its logs/."""
    _a_recorded_run(out)
    (out / "logs").mkdir()
    for name in ("world", "sensor_0", "sensor_1", "sensor_2", "sensor_3", "sensor_3.1"):
        (out / "logs" / f"{name}.log").write_text("the earlier run's")
    for name in ("params.yaml", "fastdds_udp.xml", "snapshot.png"):
        (out / name).write_text("the earlier run's")
    (out / "notes.txt").write_text("mine")
    (out / "logs" / "notes.txt").write_text("mine")


def test_a_sim_over_a_run_s_folder_leaves_only_its_own_files(tmp_path, capsys):
    """`sim --overwrite` over a folder of `mstrack run` kept its logs/ (and the Fast DDS
    profile) beside the new record, as if they were the sim's; a file of the user's stays."""
    out = tmp_path / "r"
    _a_run_folder_of_four_nodes(out)
    assert main(["sim", CONFIG, "--steps", "2", "--out", str(out), "--overwrite", "--quiet"]) == 0
    names = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    assert names == [
        "logs",
        "logs/notes.txt",
        "notes.txt",
        "params.yaml",
        "run.npz",
        "summary.json",
    ]
    assert "the earlier run's" not in (out / "params.yaml").read_text()
    (out / "logs" / "notes.txt").unlink()
    (out / "logs" / "world.log").write_text("the earlier run's")
    assert main(["sim", CONFIG, "--steps", "2", "--out", str(out), "--overwrite", "--quiet"]) == 0
    assert not (out / "logs").exists()  # emptied of the earlier run's logs, it goes too


def test_a_run_with_fewer_nodes_over_another_leaves_none_of_its_logs(tmp_path, monkeypatch):
    """`run --overwrite --nodes 2` over a run of 4 nodes kept logs/sensor_2.log and
    sensor_3.log (and the profile, the pictures) beside the new run's: the launcher removes
    the earlier run's files before it starts a process, not only summary.json and run.npz."""
    out = tmp_path / "r"
    _a_run_folder_of_four_nodes(out)

    def no_process(*args, **kwargs):
        raise RuntimeError("the test starts no process")

    monkeypatch.setattr("mstrack_world.launcher.subprocess.Popen", no_process)
    options = RunOptions(overwrite=True, transport="shm")
    with pytest.raises(RuntimeError, match="the test starts no process"):
        launch(load_scenario(CONFIG, {"nodes": 2}), out, quiet=True, options=options)
    names = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    # world.log: the new run's, opened for the world process that did not start
    assert names == ["logs", "logs/notes.txt", "logs/world.log", "notes.txt", "params.yaml"]
    assert (out / "logs" / "world.log").read_text() == ""


@pytest.mark.parametrize("command", [["sim", CONFIG], ["sweep", "noise", CONFIG, "--seeds", "1"]])
def test_a_key_given_by_two_sets_exits_2(command, tmp_path, capsys):
    """`--set steps=3.5 --set steps=4` ran 4 steps: the last --set won silently, and the
    first was dropped unsaid, never checked."""
    args = [*command, "--set", "steps=3.5", "--set", " steps=4", "--out", str(tmp_path / "out")]
    assert main([*args, "--quiet"]) == 2
    line = _error_line(capsys)
    assert "--set ' steps=4': steps is set by an earlier --set too; give each key once" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("below", ["", "sub"])
@pytest.mark.parametrize(
    "command", [["sim", CONFIG], ["sweep", "noise", CONFIG, "--seeds", "1", "--policy", "static"]]
)
def test_an_out_that_is_a_file_exits_2_saying_so(command, below, tmp_path, capsys):
    """`--out FILE` said "cannot write there (File exists)", `--out FILE/sub` "(Not a
    directory)": mkdir's words, not what was wrong. The file is left as it was."""
    taken = tmp_path / "notes.txt"
    taken.write_text("mine")
    out = taken / below if below else taken
    assert main([*command, "--steps", "2", "--out", str(out), "--quiet"]) == 2
    what = taken if below else "it"
    assert _error_line(capsys).endswith(
        f"--out {out}: {what} is a file; allowed: a folder (made if new)"
    )
    assert taken.read_text() == "mine"


def test_an_overwrite_that_would_leave_the_replaced_run_s_bag_behind_exits_2(tmp_path, capsys):
    """`sim --overwrite` (or `run` without --bag) over a run recorded with --bag left that
    bag beside the new record, as if it were the new run's; the bag is never deleted."""
    out = tmp_path / "r"
    assert main(["sim", CONFIG, "--steps", "2", "--out", str(out), "--quiet"]) == 0
    (out / "bag").mkdir()
    (out / "bag" / "metadata.yaml").write_text("the earlier run's")
    before = (out / "summary.json").read_bytes()
    assert main(["sim", CONFIG, "--steps", "3", "--out", str(out), "--overwrite", "--quiet"]) == 2
    assert "is the bag of the run it would replace" in _error_line(capsys)
    assert (out / "summary.json").read_bytes() == before
    assert (out / "bag" / "metadata.yaml").read_text() == "the earlier run's"
    (out / "bag" / "metadata.yaml").unlink()
    (out / "bag").rmdir()
    assert main(["sim", CONFIG, "--steps", "3", "--out", str(out), "--overwrite", "--quiet"]) == 0


def test_a_sim_whose_folder_goes_during_the_run_writes_its_record_elsewhere(
    tmp_path, monkeypatch, capsys
):
    """The folder removed (or the disk full) by the end of the run: the record was lost
    with a traceback; it now goes to a new folder, said, with exit code 1."""
    import tempfile

    from mstrack_world import reference_sim

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    out = tmp_path / "r"
    real = reference_sim.simulate

    def simulate_then_take_the_folder(*args, **kwargs):
        result = real(*args, **kwargs)
        out.rmdir()
        out.write_text("in the way")
        return result

    monkeypatch.setattr(reference_sim, "simulate", simulate_then_take_the_folder)
    assert main(["sim", CONFIG, "--steps", "3", "--out", str(out), "--quiet"]) == 1
    (rescue,) = (tmp_path / "tmp").iterdir()
    assert {"summary.json", "run.npz", "params.yaml"} <= {p.name for p in rescue.iterdir()}
    assert f"it is in {rescue} instead" in capsys.readouterr().err
    assert out.read_text() == "in the way"


@pytest.mark.parametrize("command", [["sim", CONFIG], ["sweep", "noise", CONFIG], ["run", CONFIG]])
def test_an_empty_out_exits_2_and_writes_nothing(command, tmp_path, monkeypatch, capsys):
    """`--out ''` (an unset shell variable) was read as the current folder: the run went there."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main([*command, "--steps", "2", "--out", "", "--quiet"])
    assert exc.value.code == 2
    assert "argument --out: '' is an empty folder name" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_a_policy_given_twice_is_refused_by_sim_and_both_are_swept_by_sweep(tmp_path, capsys):
    """`sim --policy greedy --policy fisher` ran fisher, and `sweep --policy paper --policy
    static` swept static alone: the last --policy won silently."""
    base = ["--steps", "2", "--quiet"]
    argv = ["sim", CONFIG, "--policy", "greedy", "--policy", "fisher", *base]
    assert main([*argv, "--out", str(tmp_path / "s")]) == 2
    assert "--policy given 2 times (greedy, fisher); allowed: one" in _error_line(capsys)
    out = tmp_path / "w"
    sweep = ["sweep", "noise", CONFIG, "--seeds", "1", "--policy", "paper", "--policy", "static"]
    assert main([*sweep, *base, "--out", str(out)]) == 0
    with open(out / "sweep.csv") as f:
        assert {row["policy"] for row in csv.DictReader(f)} == {"paper", "static"}


@pytest.mark.parametrize(
    ("faults", "said"),
    [
        (
            ["--kill", "2@5", "--kill", "2@10"],
            "--kill 2@10: node 2 is killed already (--kill 2@5) and not started again before "
            "step 10, so this kill would do nothing; allowed: a --rejoin 2@S in between, or one",
        ),
        (
            ["--kill", "world@3", "--kill", "world@8"],
            "the world is killed already (--kill world@3)",
        ),
    ],
)
def test_a_kill_of_a_node_killed_already_exits_2(faults, said, tmp_path, capsys):
    """The second kill did nothing, silently; with a rejoin between the two it is fine."""
    args = ["run", CONFIG, "--nodes", "4", "--steps", "20", *faults]
    assert main([*args, "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert said in _error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_a_kill_after_a_rejoin_is_planned():
    args = build_parser().parse_args(
        ["run", CONFIG, "--kill", "2@5", "--rejoin", "2@8", "--kill", "2@10"]
    )
    plan = _fault_plan(args, 4, 20)
    assert plan.kills == {5: [2], 10: [2]} and plan.rejoins == {8: [2]}


def test_a_rejoin_the_run_does_not_show_is_named():
    """A --rejoin too close to the end came to nothing, and nothing said so."""
    from mstrack_world.cli import rejoins_not_taken

    args = build_parser().parse_args(
        ["run", CONFIG, "--kill", "1@5", "--rejoin", "1@8", "--kill", "2@5", "--rejoin", "2@19",
         "--rejoin", "3@10"]
    )  # fmt: skip
    plan = _fault_plan(args, 4, 20)
    summary = {"rejoined_nodes": [1], "joined_late": []}
    assert rejoins_not_taken(plan, summary) == [(2, 19)]  # 3 was never killed: not counted
    assert rejoins_not_taken(plan, {"rejoined_nodes": [1, 2]}) == []
    assert rejoins_not_taken(plan, {"rejoined_nodes": [], "joined_late": [1, 2]}) == []


@pytest.mark.parametrize("command", ["run", "sim"])
def test_the_logs_of_a_run_that_recorded_nothing_are_kept_without_overwrite(
    command, tmp_path, capsys, monkeypatch
):
    """A run that failed leaves only its logs, its one account of what went wrong: a new
    run there without --overwrite is refused (they were removed, or overwritten name by
    name), with --overwrite they go; a default folder holding them is passed over."""
    out = tmp_path / "failed"
    (out / "logs").mkdir(parents=True)
    for name in ("world", "sensor_0", "sensor_5"):
        (out / "logs" / f"{name}.log").write_text("why it failed")
    code = main([command, CONFIG, "--nodes", "4", "--steps", "2", "--out", str(out), "--quiet"])
    assert code == 2
    assert _error_line(capsys) == (
        f"mstrack {command}: error: {out} already holds a run (logs/: 3 logs of an earlier "
        "run); choose another --out or pass --overwrite"
    )
    assert sorted(p.name for p in (out / "logs").iterdir()) == [
        "sensor_0.log",
        "sensor_5.log",
        "world.log",
    ]
    config = str(Path(CONFIG).resolve())
    monkeypatch.chdir(tmp_path)
    default = Path("runs") / f"{Path(CONFIG).stem}-{command}"
    (default / "logs").mkdir(parents=True)
    (default / "logs" / "world.log").write_text("why it failed")
    if command == "run":
        monkeypatch.setattr(
            "mstrack_world.launcher.launch",
            lambda scenario, out_dir, quiet, options: seen.append(out_dir) or 0,
        )
    seen = []
    assert main([command, config, "--nodes", "4", "--steps", "2", "--quiet"]) == 0
    chosen = seen[0] if seen else default.with_name(default.name + "-2")
    assert Path(chosen) == default.with_name(default.name + "-2")
    assert (default / "logs" / "world.log").read_text() == "why it failed"
    if command == "sim":
        assert (chosen / "summary.json").exists()
        assert (
            main(["sim", config, "--steps", "2", "--out", str(out), "--overwrite", "--quiet"]) == 0
        )
        assert not (out / "logs").exists()
