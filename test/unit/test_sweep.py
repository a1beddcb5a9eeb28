"""`mstrack sweep`: the statistics, the sweep values, reproducibility over worker counts,
and bad input."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers_processes import (
    child_pids,
    interrupt_after_progress,
    processes_mentioning,
    terminate_after_progress,
)

import mstrack_world.sweep as sweep_module
from mstrack_node.core.tracker import POLICIES
from mstrack_world.cli import main
from mstrack_world.core.world import disc_graph_connected
from mstrack_world.run_record import PARTIAL_FILE, SWEEP_FILES, read_partial
from mstrack_world.scenario import ScenarioError, load_scenario
from mstrack_world.sweep import (
    SWEEPS,
    Task,
    aggregate,
    execute,
    mean_ci,
    plan_tasks,
    sweep,
)

CONFIG = str(Path(__file__).resolve().parents[2] / "config" / "point_target.yaml")


def test_mean_ci_is_the_student_t_interval():
    """For 1, 2, 3, 4, 5: mean 3, s = sqrt(2.5), t_{0.975,4} = 2.7764451."""
    m, lo, hi, n = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    half = 2.7764451051977987 * np.sqrt(2.5) / np.sqrt(5)
    assert (m, n) == (3.0, 5)
    assert lo == pytest.approx(3 - half, rel=1e-12) and hi == pytest.approx(3 + half, rel=1e-12)
    m, lo, hi, n = mean_ci([2.0, float("nan"), None])
    assert (m, n) == (2.0, 1) and np.isnan(lo) and np.isnan(hi)
    assert np.isnan(mean_ci([])[0])


def test_mean_ci_covers_the_true_mean_about_95_percent_of_the_time():
    """Coverage of the interval for normal samples of size 8."""
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(2000):
        _, lo, hi, _ = mean_ci(rng.normal(1.0, 2.0, 8))
        hits += lo <= 1.0 <= hi
    assert hits / 2000 == pytest.approx(0.95, abs=0.015)


def test_sweep_values_cover_the_papers_ranges_and_stay_valid():
    """noise 0.01..1, speed ratio 0.1..10 at node speed 3, density grids connected on the
    same field with growing node counts."""
    base = load_scenario(CONFIG)
    noise = SWEEPS["noise"][1](base)
    assert noise[0].x == 0.01 and noise[-1].x == 1.0
    speed = SWEEPS["speed"][1](base)
    assert speed[0].x == 0.1 and speed[-1].x == 10.0
    assert speed[-1].overrides["target_speed"] == pytest.approx(30.0)
    density = SWEEPS["density"][1](base)
    xs = [v.x for v in density]
    assert xs == sorted(xs) and len(set(xs)) == len(xs)
    for v in density:
        s = load_scenario(CONFIG, v.overrides)
        pos = s.initial_positions()
        assert disc_graph_connected(pos, s.shared["comm_radius"])
        assert v.x == pytest.approx(len(pos) / 120.0**2)


@pytest.mark.parametrize("field", [[0.0, 0.0, 240.0, 120.0], [0.0, 0.0, 120.0, 200.0]])
def test_a_density_grid_covers_the_whole_of_a_field_that_is_not_square(field):
    """The grid reaches every border of the field, within 3/4 of its spacing, at the one
    spacing of both axes (before: c x c nodes over the square of the shorter side, the
    rest of the field empty, and the density counted over the whole field)."""
    base = load_scenario(CONFIG, {"field": field})
    for v in SWEEPS["density"][1](base):
        s = load_scenario(CONFIG, {"field": field, **v.overrides})
        pos = s.initial_positions()
        spacing = v.overrides["layout_spacing"]
        lo, hi = np.array(field[:2]), np.array(field[2:])
        assert np.all(pos.min(axis=0) - lo <= 0.75 * spacing + 1e-9), (v.x, pos.min(axis=0))
        assert np.all(hi - pos.max(axis=0) <= 0.75 * spacing + 1e-9), (v.x, pos.max(axis=0))
        assert np.all(pos.min(axis=0) - lo >= 0.25 * spacing - 1e-9)
        assert np.all(hi - pos.max(axis=0) >= 0.25 * spacing - 1e-9)
        assert disc_graph_connected(pos, s.shared["comm_radius"])
        assert v.x == pytest.approx(len(pos) / ((hi - lo).prod()))


def test_same_seeds_give_the_same_numbers_on_any_number_of_workers():
    """A short sweep run on 1 and on 2 workers gives identical aggregate rows."""
    values, tasks = plan_tasks("noise", CONFIG, 2, ["paper", "greedy"], {"steps": 6})
    one = aggregate(values, tasks, execute(tasks, 1, progress=False))
    two = aggregate(values, tasks, execute(tasks, 2, progress=False))
    assert len(one) == 10
    for a, b in zip(one, two, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == b[k] or (np.isnan(a[k]) and np.isnan(b[k])), k


def test_plan_rejects_a_bad_kind_and_a_bad_policy():
    with pytest.raises(ScenarioError, match="noise, speed, density"):
        plan_tasks("wind", CONFIG, 2, ["paper"])
    with pytest.raises(ScenarioError, match="policy"):
        plan_tasks("noise", CONFIG, 2, ["teleport"])


def test_a_sweep_value_that_makes_the_scenario_invalid_is_named():
    """The density sweep's 4 x 4 grid puts a node inside an obstacle of point_obstacles.yaml:
    the error says which value and what it sets, not only the scenario's complaint."""
    obstacles = str(Path(CONFIG).parent / "point_obstacles.yaml")
    with pytest.raises(ScenarioError) as err:
        plan_tasks("density", obstacles, 1, ["paper"])
    text = str(err.value)
    assert text.startswith("density sweep, value ") and "nodes=16" in text
    assert "inside an obstacle" in text


@pytest.mark.parametrize(
    ("kind", "setting", "swept"),
    [
        ("noise", "noise_var=0.5", "sets noise_var itself"),
        ("speed", "target_speed=6", "sets target_speed itself"),
        (
            "density",
            "nodes=9",
            "sets layout, layout_columns, layout_origin, layout_spacing, nodes, positions",
        ),
        ("density", "layout_spacing=20", "sets layout, layout_columns"),
        ("noise", "seed=4", "--seeds N"),
        ("noise", "policy=static", "--policy P"),
    ],
)
def test_a_set_of_what_the_sweep_sets_itself_exits_2_naming_it(
    kind, setting, swept, tmp_path, capsys
):
    """--set of the swept parameter (or the seed, the policy) would be overridden by the
    sweep's own values without a word: refused before anything runs, naming it."""
    args = ["--seeds", "1", "--set", setting, "--out", str(tmp_path / "sw"), "--quiet"]
    assert main(["sweep", kind, CONFIG, *args]) == 2
    assert not (tmp_path / "sw").exists()
    (line,) = capsys.readouterr().err.strip().splitlines()
    key = setting.partition("=")[0]
    assert line.startswith(f"mstrack sweep: error: --set {key}: ") and swept in line, line
    assert "allowed" in line, line


@pytest.mark.parametrize(
    "args",
    [
        ["sweep", "wind", CONFIG],
        ["sweep", "noise", CONFIG, "--policy", "teleport"],
        ["sweep", "noise", CONFIG, "--jobs", "0"],
        ["sim", CONFIG, "--policy", "teleport"],
        ["sim", CONFIG, "--static", "--policy", "greedy"],
    ],
)
def test_cli_bad_input_exits_2(args, capsys):
    assert main(args) == 2
    assert "error" in capsys.readouterr().err


def test_cli_sweep_writes_csv_and_png(tmp_path):
    """The command line writes sweep.csv (a row per value and policy) and sweep.png."""
    out = tmp_path / "sw"
    code = main(
        [
            "sweep",
            "speed",
            CONFIG,
            "--seeds",
            "2",
            "--steps",
            "5",
            "--policy",
            "paper",
            "static",
            "--out",
            str(out),
            "--jobs",
            "1",
            "--quiet",
        ]
    )
    assert code == 0
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert len(rows) == 10 and {r["policy"] for r in rows} == {"paper", "static"}
    assert all(float(r["distance_m_mean"]) == 0.0 for r in rows if r["policy"] == "static")
    assert (out / "sweep.png").stat().st_size > 10_000
    # runs.csv: a row per value, policy and seed, each naming its x as sweep.csv does, and
    # the mean of a value's two seeds is sweep.csv's mean
    runs = list(csv.DictReader(open(out / "runs.csv")))
    assert len(runs) == 20 and {r["kind"] for r in runs} == {"speed"}
    for row in rows:
        mine = [r for r in runs if r["x"] == row["x"] and r["policy"] == row["policy"]]
        assert sorted(int(r["seed"]) for r in mine) == [1, 2]
        rmse = np.mean([float(r["rmse_m"]) for r in mine])
        assert rmse == pytest.approx(float(row["rmse_m_mean"]), rel=1e-12)
    # the same folder again: refused, the sweep it holds kept, unless --overwrite
    held = (out / "sweep.csv").read_bytes()
    again = ["sweep", "speed", CONFIG, "--seeds", "1", "--steps", "3", "--out", str(out)]
    assert main([*again, "--jobs", "1", "--quiet"]) == 2
    assert (out / "sweep.csv").read_bytes() == held
    assert main([*again, "--jobs", "1", "--quiet", "--overwrite"]) == 0
    assert (out / "sweep.csv").read_bytes() != held


def test_a_gas_source_sweep_writes_its_own_figures_and_a_png_without_the_bound(tmp_path):
    """A source scenario sweeps with the same code: its runs have no PCRLB (the bound is of
    amplitude sensors), which used to crash the plot (a log x axis over an empty panel);
    sweep.csv and runs.csv also carry source_error_m and visible."""
    source = str(Path(CONFIG).parent / "source_obstacles.yaml")
    overrides = {"steps": 4, "source_burn_in_steps": 1}
    rows = sweep(
        "noise", source, 1, ["paper"], tmp_path, jobs=1, overrides=overrides, progress=False
    )
    assert len(rows) == 5 and all(r["rmse_over_pcrlb_n"] == 0 for r in rows)
    assert all(r["visible_n"] == 1 for r in rows)
    header = next(csv.reader(open(tmp_path / "runs.csv")))
    assert {"source_error_m", "visible"} <= set(header)
    assert (tmp_path / "sweep.png").stat().st_size > 10_000


def test_a_sweep_in_which_nobody_moves_plots_its_distance_on_a_linear_axis(tmp_path):
    """`static` alone: every distance is 0, which a log axis cannot show (a warning)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rows = sweep(
            "speed", CONFIG, 1, ["static"], tmp_path, jobs=1, overrides={"steps": 3}, progress=False
        )
    assert all(r["distance_m_mean"] == 0.0 for r in rows)
    assert (tmp_path / "sweep.png").stat().st_size > 10_000


def test_progress_off_a_terminal_prints_a_line_per_tenth_crossed(capsys):
    """Batches of 3 of 20 runs: a line when a batch crosses a tenth, and at the end."""
    from mstrack_world.sweep import _progress

    done = 0
    for size in (3, 3, 3, 3, 3, 3, 2):
        done += size
        _progress(done, 20, 0.0, done - size)
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(" runs")[0] for line in lines] == [
        "3/20", "6/20", "9/20", "12/20", "15/20", "18/20", "20/20"
    ]  # fmt: skip


def test_progress_off_a_terminal_is_quiet_between_tenths(capsys):
    from mstrack_world.sweep import _progress

    for done in range(1, 21):
        _progress(done, 20, 0.0, done - 1)
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(" runs")[0] for line in lines] == [f"{k}/20" for k in range(2, 21, 2)]


def _sweep_command(out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "mstrack_world.cli",
        "sweep",
        "noise",
        CONFIG,
        "--seeds",
        "2",
        "--steps",
        "40",
        "--policy",
        "paper",
        "greedy",
        "--out",
        str(out),
        *extra,
    ]


def _runs_kept_by_a_stopped_sweep(proc: subprocess.Popen, err: str, out: Path, said: str) -> int:
    """The runs a sweep of 20 stopped midway kept in PARTIAL_FILE, checked: exit code 130, no
    traceback, `said` ('interrupted', ...) in its line, which counts the runs kept."""
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    line = re.search(
        rf"mstrack sweep: {said} after (\d+) of 20 runs; sweep.csv, runs.csv, sweep.png not "
        r"written to .*; the (\d+) runs that ended are kept in .*runs.partial.jsonl: the same "
        "command with --resume",
        err,
    )
    assert line and line[1] == line[2], err
    kept = len(read_partial(out / PARTIAL_FILE))
    assert 2 <= kept == int(line[1]) < 20
    return kept


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_ctrl_c_in_a_sweep_ends_it_with_130_keeps_its_runs_and_resume_finishes_it(jobs, tmp_path):
    """Ctrl-C (SIGINT to the terminal's process group) in the middle of a sweep: exit 130
    with one line saying how far it got, no traceback, the sweep the folder held kept, and
    the runs that ended kept in PARTIAL_FILE (they were lost). With 2 workers the sweep used
    to hang for ever (the workers died of the SIGINT, and the pool waited for their
    batches), and with 1 it ended in a traceback. `--resume` then runs only the others, and
    its files are those of the sweep run in one go."""
    out = tmp_path / "sw"
    out.mkdir()
    held = {name: f"an earlier {name}".encode() for name in SWEEP_FILES}
    for name, content in held.items():
        (out / name).write_bytes(content)
    proc = subprocess.Popen(
        _sweep_command(out, "--jobs", jobs, "--overwrite"),
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    assert proc.stderr.readline().startswith("sweep noise: 20 runs (5 values")  # its size
    err = interrupt_after_progress(proc, "/20 runs ")  # once a tenth of the runs has ended
    _runs_kept_by_a_stopped_sweep(proc, err, out, "interrupted")
    assert "(the sweep.csv, runs.csv, sweep.png it held before unchanged)" in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != PARTIAL_FILE} == held
    assert main(_sweep_command(out, "--jobs", jobs, "--resume", "--quiet")[3:]) == 0
    assert not (out / PARTIAL_FILE).exists()
    whole = tmp_path / "whole"
    assert main(_sweep_command(whole, "--jobs", jobs, "--quiet")[3:]) == 0
    for name in ("sweep.csv", "runs.csv"):
        assert (out / name).read_bytes() == (whole / name).read_bytes(), name


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_sigterm_to_a_sweep_ends_its_workers_and_keeps_its_runs(jobs, tmp_path):
    """SIGTERM to the sweep's own process (`kill PID`) in the middle of a sweep: it ends as
    on Ctrl-C (exit 130, the line naming the signal, the runs that ended kept for --resume),
    and its worker processes end with it. It used to die by the signal and leave its workers
    behind, waiting for ever for a parent that was gone."""
    out = tmp_path / "sw"
    proc = subprocess.Popen(
        _sweep_command(out, "--jobs", jobs),
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    workers: list[int] = []
    try:
        assert proc.stderr.readline().startswith("sweep noise: 20 runs (5 values")
        err = terminate_after_progress(
            proc, "/20 runs ", on_progress=lambda: workers.extend(child_pids(proc.pid))
        )
        if jobs == "2":
            assert len(workers) == 2, workers
        _runs_kept_by_a_stopped_sweep(proc, err, out, "stopped by SIGTERM")
        left = [pid for pid in workers if pid in processes_mentioning("mstrack_world.cli sweep")]
        assert not left, f"worker processes {left} outlived their sweep"
    finally:
        for pid in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _wait_for_ever() -> None:
    signal.pause()


def _ended(worker) -> bool:
    """The worker process is gone. `is_alive()` alone can say True of an ended worker: the
    pool's manager thread reaps it too, and the Process object that lost that race finds
    no child to wait for (seen 9 times in 200 under load)."""
    if not worker.is_alive():
        return True
    try:
        os.kill(worker.pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_a_second_ctrl_c_while_the_workers_are_ended_ends_them_all(monkeypatch):
    """A second Ctrl-C lands while a stopping sweep terminates its workers, right after the
    first: it used to cut that loop with a KeyboardInterrupt and leave the second worker
    waiting for ever. Now it is ignored there, and every worker ends."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    pool = ProcessPoolExecutor(2, mp_context=get_context("fork"))
    for _ in range(2):
        pool.submit(_wait_for_ever)
    workers = list(pool._processes.values())
    terminate = type(workers[0]).terminate

    def terminate_and_ctrl_c(process) -> None:
        terminate(process)
        signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(type(workers[0]), "terminate", terminate_and_ctrl_c)
    try:
        try:
            sweep_module._end_workers(pool)
        except KeyboardInterrupt:
            pytest.fail("the second Ctrl-C cut the ending of the workers")
        for worker in workers:
            worker.join(timeout=10)
        assert all(_ended(worker) for worker in workers)
    finally:
        monkeypatch.undo()
        for worker in workers:
            if worker.is_alive():
                worker.kill()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # given back


def test_signals_are_ignored_inside_in_the_main_thread_and_left_alone_in_another():
    """signal.signal works only in the main thread: a sweep called from another thread
    (where no signal is delivered) must not fail on the guard, and must not change the
    main thread's handlers."""
    with sweep_module.stop_signals_ignored():
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    seen: list[object] = []

    def in_a_thread() -> None:
        try:
            with sweep_module.stop_signals_ignored():
                seen.append(signal.getsignal(signal.SIGINT))
        except ValueError as exc:  # "signal only works in main thread"
            seen.append(exc)

    thread = threading.Thread(target=in_a_thread)
    thread.start()
    thread.join(timeout=10)
    assert seen == [signal.default_int_handler]


def test_a_resumed_sweep_runs_only_the_runs_not_kept_and_skips_a_cut_line(tmp_path, monkeypatch):
    """The kept runs of this scenario file, overrides, policy and seed are not run again; a
    last line cut short by a kill is skipped (and dropped from the file, which the next
    line would otherwise extend), and so is a run of another scenario file's content."""
    args = ("noise", CONFIG, 2, ["paper"])
    whole, out = tmp_path / "whole", tmp_path / "sw"
    sweep(*args, whole, 1, {"steps": 5}, progress=False)
    real = sweep_module.run_tasks
    ran: list[int] = []

    def interrupted(batch: list[Task]) -> list:  # Ctrl-C once 6 of the 10 runs have ended
        if len(ran) >= 6:
            raise KeyboardInterrupt
        ran.extend(t.index for t in batch)
        return real(batch)

    monkeypatch.setattr(sweep_module, "run_tasks", interrupted)
    with pytest.raises(sweep_module.SweepInterruptedError):
        sweep(*args, out, 1, {"steps": 5}, progress=False)
    kept = read_partial(out / PARTIAL_FILE)
    assert len(kept) == len(ran) == 6
    _, tasks = plan_tasks(*args, {"steps": 5})
    foreign = sweep_module.task_key(tasks[9], "0" * 64, sweep_module.code_sha256())  # other file
    with open(out / PARTIAL_FILE, "a") as f:
        f.write(sweep_module.partial_line(foreign, {"rmse_m": 0.0}))
        f.write('{"key": "cut sh')
    ran.clear()

    def counting(batch: list[Task]) -> list:
        ran.extend(t.index for t in batch)
        return real(batch)

    monkeypatch.setattr(sweep_module, "run_tasks", counting)
    sweep(*args, out, 1, {"steps": 5}, progress=False, resume=True)
    assert len(ran) == 4 and not set(ran) & {t.index for t in tasks if _key(t) in kept}
    for name in ("sweep.csv", "runs.csv"):
        assert (out / name).read_bytes() == (whole / name).read_bytes(), name
    assert not (out / PARTIAL_FILE).exists()


def _key(task: Task) -> str:
    config = sweep_module.file_sha256(CONFIG)
    return sweep_module.task_key(task, config, sweep_module.code_sha256())


def test_the_code_fingerprint_changes_with_any_source_file(tmp_path, monkeypatch):
    """A resumed sweep takes no run of other code: the fingerprint covers every source."""
    import mstrack_world

    before = sweep_module.code_sha256()
    assert before == sweep_module.code_sha256() and len(before) == 64
    copy = tmp_path / "mstrack_world"
    copy.mkdir()
    for path in Path(mstrack_world.__file__).parent.glob("*.py"):
        (copy / path.name).write_bytes(path.read_bytes())
    monkeypatch.setattr(mstrack_world, "__file__", str(copy / "__init__.py"))
    assert sweep_module.code_sha256() != before  # the subpackages are not in the copy
    (copy / "sweep.py").write_text((copy / "sweep.py").read_text() + "\n# a change\n")
    changed = sweep_module.code_sha256()
    (copy / "sweep.py").write_bytes(Path(sweep_module.__file__).read_bytes())
    assert changed != sweep_module.code_sha256()


def test_resume_and_a_folder_with_an_interrupted_sweep_s_runs_are_checked(
    tmp_path, capsys, monkeypatch
):
    """--resume needs --out, a folder holding PARTIAL_FILE and no --overwrite; a folder
    that holds one is refused without --resume or --overwrite, and is not a free default."""
    out = tmp_path / "sw"
    out.mkdir()
    base = ["sweep", "noise", CONFIG, "--seeds", "1", "--steps", "2", "--quiet"]
    cases = [
        ([], "--resume: name the folder of the interrupted sweep with --out DIR"),
        (["--out", str(out)], f"--resume: {out} holds no interrupted sweep"),
        (["--out", str(out), "--overwrite"], "--resume keeps the runs that ended and"),
    ]
    for extra, said in cases:
        assert main([*base, "--resume", *extra]) == 2
        assert said in capsys.readouterr().err
    (out / PARTIAL_FILE).write_text("")
    assert main([*base, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{out} holds the runs of an interrupted sweep (runs.partial.jsonl, 0 runs)" in err
    assert main([*base, "--out", str(out), "--overwrite"]) == 0
    assert not (out / PARTIAL_FILE).exists() and (out / "sweep.csv").exists()
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "sweep-noise").mkdir(parents=True)
    (tmp_path / "runs" / "sweep-noise" / PARTIAL_FILE).write_text("")
    assert main(base) == 0
    assert "runs/sweep-noise-2/sweep.csv" in capsys.readouterr().out


def test_a_ctrl_c_while_the_files_are_written_leaves_the_earlier_sweep_whole(tmp_path, monkeypatch):
    """The three files are renamed into place together once all are made: a Ctrl-C while the
    plot is drawn used to leave this sweep's csv files next to the earlier sweep's png."""
    held = {name: f"an earlier {name}".encode() for name in SWEEP_FILES}
    for name, content in held.items():
        (tmp_path / name).write_bytes(content)

    def interrupted_plot(*_args: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep_module, "plot", interrupted_plot)
    with pytest.raises(KeyboardInterrupt):
        sweep("noise", CONFIG, 1, ["static"], tmp_path, 1, {"steps": 2}, progress=False)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.name != PARTIAL_FILE} == held
    assert len(read_partial(tmp_path / PARTIAL_FILE)) == 5  # every run ended: kept


def test_a_policy_given_twice_is_refused(tmp_path, capsys):
    """`--policy paper paper` ran every seed twice and aggregated both copies as seeds:
    `seeds` 2 in sweep.csv for one seed, and an interval over the copies (0 wide)."""
    args = ["sweep", "noise", CONFIG, "--seeds", "1", "--policy", "paper", "static", "paper"]
    out = ["--out", str(tmp_path / "sw")]
    assert main([*args, *out, "--steps", "2", "--jobs", "1", "--quiet"]) == 2
    assert "paper given more than once; allowed: each policy once" in capsys.readouterr().err


def test_a_lossy_radio_sweep_seeds_each_run_s_drops_as_mstrack_sim_does(tmp_path):
    """With `--set drop_probability=P` the sweep's run of seed S is `mstrack sim --seed S
    --drop P`: the radio seeded by the run's seed. Every seed of a sweep used to share the
    drops of drop_seed 0 (the same lost reports in each), unlike any `mstrack sim`."""
    overrides = {"noise_var": 0.1, "drop_probability": 0.3, "steps": 6}
    tasks = [Task(i, CONFIG, overrides, 0, "paper", seed) for i, seed in enumerate((1, 2))]
    swept = dict(sweep_module.run_tasks(tasks))
    for task in tasks:
        out = tmp_path / f"seed{task.seed}"
        args = ["sim", CONFIG, "--seed", str(task.seed), "--drop", "0.3", "--steps", "6"]
        assert main([*args, "--out", str(out), "--quiet"]) == 0
        alone = json.loads((out / "summary.json").read_text())
        assert swept[task.index] == {k: alone[k] for k in swept[task.index]}
    assert swept[0] != swept[1]


def test_a_sweep_of_immobile_nodes_under_a_moving_policy_is_refused(tmp_path, capsys):
    """With mobile false every run is static: sweep.csv labelled them paper and greedy."""
    args = ["sweep", "noise", CONFIG, "--seeds", "1", "--steps", "2", "--jobs", "1", "--quiet"]
    out = ["--out", str(tmp_path / "sw")]
    assert main([*args, *out, "--set", "mobile=false", "--policy", "paper", "greedy"]) == 2
    assert "would be static runs under another name" in capsys.readouterr().err
    assert main([*args, *out, "--set", "mobile=false", "--policy", "static"]) == 0


def test_a_quiet_sweep_says_where_it_wrote(tmp_path, monkeypatch, capsys):
    """`--quiet` printed nothing at all, and without --out the folder is the first free one
    of runs/sweep-<kind>, -2, ...: the files could not be found but by looking."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "sweep-noise").mkdir(parents=True)
    (tmp_path / "runs" / "sweep-noise" / "sweep.csv").write_text("an earlier sweep")
    args = ["sweep", "noise", CONFIG, "--seeds", "1", "--steps", "2"]
    assert main([*args, "--policy", "static", "--jobs", "1", "--quiet"]) == 0
    out = Path("runs") / "sweep-noise-2"
    expected = ", ".join(str(out / name) for name in SWEEP_FILES)
    assert capsys.readouterr().out.splitlines() == [f"wrote {expected}"]
    assert all((out / name).exists() for name in SWEEP_FILES)


KILLED_WORKER = """
import os, signal, sys
from mstrack_world.sweep import Task, execute

def run(batch):
    if batch[0].seed == 2:  # the out-of-memory killer's SIGKILL
        os.kill(os.getpid(), signal.SIGKILL)
    return [(t.index, {"seed": t.seed}) for t in batch]

tasks = [Task(i, sys.argv[1], {"steps": 2}, 0, "paper", s) for i, s in enumerate(range(1, 5))]
try:
    execute(tasks, 2, progress=False, run=run)
except Exception as exc:
    print(type(exc).__name__, exc)
"""


def test_a_worker_that_dies_ends_the_sweep_with_an_error():
    """A worker killed in the middle of its batch (the out-of-memory killer) left the pool
    waiting for ever for that batch; Ctrl-C then printed "nothing written" and still hung
    at exit, on the lock the dead worker held. Now the sweep ends at once and says why."""
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_WORKER, CONFIG],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:  # it hung: end it and its workers
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err
    expected = r"SweepWorkerError a worker process died \(killed, e\.g\. out of memory\) "
    assert re.fullmatch(expected + r"after \d of 4 runs\n", out), out


def test_a_sweep_among_obstacles_writes_whether_its_nodes_kept_out_of_them(tmp_path):
    """sweep.csv and runs.csv of config/point_obstacles.yaml carry collisions and
    min_clearance_m (they had no column saying whether a node entered an obstacle); a sweep
    without obstacles keeps its columns."""
    obstacles = str(Path(CONFIG).parent / "point_obstacles.yaml")
    rows = sweep(
        "speed", obstacles, 1, ["paper"], tmp_path, jobs=1, overrides={"steps": 5}, progress=False
    )
    assert all(r["collisions_mean"] == 0 and r["min_clearance_m_mean"] >= 0.5 for r in rows)
    header = next(csv.reader(open(tmp_path / "runs.csv")))
    assert {"collisions", "min_clearance_m"} <= set(header)
    sweep(
        "speed",
        CONFIG,
        1,
        ["paper"],
        tmp_path / "free",
        jobs=1,
        overrides={"steps": 3},
        progress=False,
    )
    header = next(csv.reader(open(tmp_path / "free" / "runs.csv")))
    assert not {"collisions", "min_clearance_m"} & set(header)


class _FewTasks(Task):
    """Task, refusing to be made more than 10,000 times: a sweep that plans the tasks of a
    seed count it should have refused fails at once instead of filling the memory."""

    made = 0

    def __post_init__(self) -> None:
        type(self).made += 1
        if type(self).made > 10_000:
            raise AssertionError("the sweep planned its tasks before checking --seeds")


@pytest.mark.parametrize(
    ("seeds", "free", "said"),
    [
        # seeds 1..N: beyond 2**31 - 1 no run could take its seed
        ("3000000000", None, "--seeds 3000000000: its runs' seeds would go up to 3000000000, "),
        ("2147483648", None, "beyond the largest seed a run takes, 2147483647 (world.seed)"),
        # 5 values x 2 policies x 1000 seeds at 2 KiB a run need 20,480,000 bytes
        ("1000", 20_000_000, "--seeds 1000: 10000 runs (5 values x 2 policies x 1000 seeds) "),
        ("1000", 20_000_000, "more than the 0.0186 GiB available now; allowed: at most 976 here"),
    ],
)
def test_a_seed_count_beyond_the_seeds_or_the_memory_exits_2_before_planning(
    seeds, free, said, tmp_path, monkeypatch, capsys
):
    """`--seeds 3000000000` planned its 15e9 tasks before the first run and said nothing
    (under a 3 GB limit: a MemoryError traceback after 104 s; without one, the machine's
    memory filled); now a count the seed range or the memory cannot hold is refused."""
    monkeypatch.setattr(sweep_module, "Task", _FewTasks)
    monkeypatch.setattr(sweep_module, "available_memory", lambda: free)
    args = ["--seeds", seeds, "--policy", "paper", "static", "--out", str(tmp_path / "sw")]
    assert main(["sweep", "noise", CONFIG, *args]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("mstrack sweep: error: --seeds ") and said in line, line
    assert not (tmp_path / "sw").exists()
    # what it says fits does (`make results` sweeps 240 seeds of 5 policies)
    sweep_module.plan_values("noise", CONFIG, 976, ["paper", "static"])
    monkeypatch.setattr(sweep_module, "available_memory", lambda: None)  # unknown: not refused
    sweep_module.plan_values("noise", CONFIG, 240, list(POLICIES))


def test_a_sweep_says_how_many_runs_it_makes_before_it_plans_them(tmp_path, capsys):
    """A long sweep was silent until its first batch ended (1e6 seeds: minutes of
    planning); it now says its size first."""
    sweep("noise", CONFIG, 1, ["paper"], tmp_path, jobs=1, overrides={"steps": 2})
    first = capsys.readouterr().err.splitlines()[0]
    assert first == "sweep noise: 5 runs (5 values x 1 policy x 1 seed) on 1 worker", first
